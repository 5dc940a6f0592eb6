"""Errors of the model layer that have a command-line counterpart."""

from __future__ import annotations


class OptionError(ValueError):
    """A ValueError about an argument that the CLI takes as an option: ``str()`` words it in
    library terms (``passive={'waist': (3.0e4, 2.0)}``), :attr:`cli` in the CLI's
    (``--passive NAME=KP,KV[,REST]``); ``racjax`` prints the latter
    (:func:`racjax.cli.main.cli_wording`)."""

    def __init__(self, message: str, cli: str):
        super().__init__(message)
        self.cli = cli
