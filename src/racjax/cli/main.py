"""The ``racjax`` command line: one sub-command per module of :mod:`racjax.cli`.

Each command module defines ``register(subparsers)`` that adds its parser and sets
``func=run``; ``run(args) -> int`` returns the exit code. Bad input raises :class:`CliError`,
printed as one line ``racjax: error: ...`` with exit code 2. Warnings (e.g. a URDF inertia
that violates the triangle inequality) print as one line ``racjax: warning: ...``, without
Python's source line.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import warnings

#: command modules, in the order ``racjax --help`` lists them
COMMANDS = ("map", "info", "plot", "simulate", "reproduce", "robot")


class CliError(Exception):
    """A user error: printed as one line, exit code 2, nothing lost."""


def link_name(text: str) -> str:
    """argparse type of a URDF link name option (``--tip``): refuses an empty name."""
    if not text:
        raise argparse.ArgumentTypeError("an empty link name (name a link of the robot file)")
    return text


def one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` of the command line: ``racjax: warning: MESSAGE``, one line."""
    text = " ".join(str(message).splitlines())
    (sys.stderr if file is None else file).write(f"racjax: warning: {text}\n")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage too; keep it short)
        sys.stderr.write(f"racjax: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="racjax",
        description="Robust arm configuration (RAC) maps, "
        "redundancy resolution and paper reproduction.",
    )
    from .._version import __version__

    parser.add_argument("--version", action="version", version=f"racjax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"racjax.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"racjax.cli.{name}":
                continue  # command not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    with warnings.catch_warnings():  # restores Python's warning display on return
        warnings.showwarning = one_line_warning
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        sys.stderr.write(f"racjax: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(
            "racjax: interrupted; completed work is saved, run the same command again to resume\n"
        )
        return 130
    except BrokenPipeError:  # e.g. ``racjax info map.h5 | head``: the reader left early
        # no second error when Python flushes stdout at exit
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # as a shell reports SIGPIPE (128 + 13)


if __name__ == "__main__":
    raise SystemExit(main())
