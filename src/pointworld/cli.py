"""The `pointworld` command. Thin: parses arguments and calls into the package.

Each subsystem contributes its subcommands through a `register(subparsers)` function in its own
`commands.py`; a handler takes the parsed namespace and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import traceback

from pointworld.errors import CorruptFileError, undecodable_errors

# Modules with a `register(subparsers)` function, in the order their commands appear in --help.
COMMAND_MODULES: tuple[str, ...] = (
    "pointworld.demo",
    "pointworld.data.commands",
    "pointworld.sim.commands",
    "pointworld.model.commands",
    "pointworld.train.commands",
    "pointworld.eval.commands",
    "pointworld.model.official.commands",
    "pointworld.viz.commands",
    "pointworld.plan.commands",
    "pointworld.annotate.commands",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointworld",
        description="PointWorld: predict how every 3D point of a scene moves under a planned robot motion.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="show the Python traceback of an error (also accepted after the command)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _command_name(argv: list[str]) -> str:
    """'data info' for `pointworld data info DIR --json`: the leading words before any option."""
    words = []
    for token in argv[:2]:
        if token.startswith("-"):
            break
        words.append(token)
    return " ".join(words)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    raw_argv = list(argv)
    debug = "--debug" in argv  # global flag, accepted anywhere on the line
    argv = [a for a in argv if a != "--debug"]
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command = _command_name(argv) or args.command
    args.argv = raw_argv  # the whole command line, for a handler that runs itself again (train --processes)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # here, where a reader that went away is handled, not at the interpreter's exit
        return code
    except CorruptFileError as exc:
        # A damaged file: one line naming it (exit 1, as `data verify` reports corruption).
        return _report(args.command, f"corrupt file: {exc}", 1, debug)
    except undecodable_errors() as exc:
        # A reader that does not name its file yet: still one line, never a traceback for bad bytes (before
        # ValueError: JSONDecodeError and UnicodeDecodeError are ValueErrors).
        problem = f"a file could not be decoded ({type(exc).__name__}: {exc}); rerun with --debug to see where"
        return _report(args.command, problem, 1, debug)
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        # Bad input: one clear line, no traceback. Bugs still raise.
        return _report(args.command, str(exc), 2, debug)
    except KeyboardInterrupt:
        print(f"pointworld {args.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`pointworld ... --json | head`): stop quietly, as a shell tool does, with
        # stdout pointed at /dev/null so the interpreter's final flush does not raise a second time.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE


def _report(command: str, problem: str, code: int, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    print(f"pointworld {command}: error: {problem}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
