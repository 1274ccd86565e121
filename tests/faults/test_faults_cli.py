"""The CLI boundary: a decode failure that escapes a reader still ends in one line (exit 1); bugs still raise."""

from __future__ import annotations

import json

import pytest

from pointworld.cli import main
from pointworld.data import commands as data_commands


def _raiser(exc):
    def handler(args):
        raise exc
    return handler


@pytest.mark.parametrize("exc", [json.JSONDecodeError("Expecting value", "x", 0),
                                 UnicodeDecodeError("utf-8", b"\xff", 0, 1, "invalid start byte")])
def test_an_unwrapped_decode_error_is_one_line(monkeypatch, capsys, tmp_path, exc):
    monkeypatch.setattr(data_commands, "_info", _raiser(exc))
    assert main(["data", "info", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"pointworld data info: error: a file could not be decoded ({type(exc).__name__}")
    assert main(["data", "info", str(tmp_path), "--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err


def test_a_bug_still_raises(monkeypatch, tmp_path):
    monkeypatch.setattr(data_commands, "_info", _raiser(ZeroDivisionError("a bug")))
    with pytest.raises(ZeroDivisionError):
        main(["data", "info", str(tmp_path)])
