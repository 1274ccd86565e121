"""`pointworld annotate` and `pointworld sim episode` argument checks (no heavy work)."""

from pointworld.cli import main


def test_annotate_cli_errors(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["annotate", "--episode", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    assert "neither episode.json" in capsys.readouterr().err
    assert main(["annotate", "merge"]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["annotate", "merge", "--out", str(tmp_path)]) == 2
    assert "no episodes/ folder" in capsys.readouterr().err
    assert main(["annotate", "--episode", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main(["annotate", "--episode", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), "--rank", "2",
                 "--world-size", "2"]) == 2
    assert "rank" in capsys.readouterr().err


def test_sim_episode_cli_errors(tmp_path, capsys):
    assert main(["sim", "episode", "--out", str(tmp_path / "e"), "--duration", "0"]) == 2
    assert "--duration: must be positive" in capsys.readouterr().err


def test_annotate_refinement_flags_reach_the_config():
    import argparse

    from pointworld.annotate.commands import _config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())

    def cfg(*flags):
        return _config(parser.parse_args(["annotate", "--episode", "e", *flags]))

    assert cfg().refinement.both_views is False and cfg().stereo.mode == "sgbm_3way"
    assert cfg("--both-views").refinement.both_views is True
    assert cfg("--no-both-views").refinement.both_views is False
    assert cfg("--stereo-mode", "hh").stereo.mode == "hh"
    assert cfg().stereo.edge_fix is False
    assert cfg("--edge-fix").stereo.edge_fix is True and cfg("--no-edge-fix").stereo.edge_fix is False
    assert cfg().droid_width == 640 and cfg().stereo.num_disparities is None
    assert cfg("--droid-width", "320").droid_width == 320 and cfg("--droid-width", "0").droid_width is None
    assert cfg("--num-disparities", "192").stereo.num_disparities == 192


def test_annotate_resolution_flags_are_checked():
    import argparse

    import pytest

    from pointworld.annotate.commands import _config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    for flags, message in ((["--droid-width", "-1"], "--droid-width: must be >= 0"),
                           (["--num-disparities", "100"], "--num-disparities: must be a positive multiple of 16")):
        with pytest.raises(ValueError, match=message):
            _config(parser.parse_args(["annotate", "--episode", "e", *flags]))
