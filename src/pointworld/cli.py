"""The `pointworld` command. Thin: parses arguments and calls into the package.

Each subsystem contributes its subcommands through a `register(subparsers)` function in its own
`commands.py`; a handler takes the parsed namespace and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules with a `register(subparsers)` function, in the order their commands appear in --help.
COMMAND_MODULES: tuple[str, ...] = (
    "pointworld.demo",
    "pointworld.data.commands",
    "pointworld.sim.commands",
    "pointworld.model.commands",
    "pointworld.train.commands",
    "pointworld.eval.commands",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pointworld",
        description="PointWorld: predict how every 3D point of a scene moves under a planned robot motion.",
    )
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
    parser = build_parser()
    args = parser.parse_args(argv)
    args.command = _command_name(argv) or args.command
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError) as exc:
        # Bad input: one clear line, no traceback. Bugs still raise.
        print(f"pointworld {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"pointworld {args.command}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
