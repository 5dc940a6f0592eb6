"""The ``racjax`` command line: one module per sub-command (``register`` + ``run``), the parser
and the entry point in :mod:`racjax.cli.main`."""

from .main import CliError, build_parser, main

__all__ = ["CliError", "build_parser", "main"]
