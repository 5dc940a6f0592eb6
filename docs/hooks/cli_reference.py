"""mkdocs hook: the CLI reference page is the ``--help`` text of every ``racjax`` command, so it
cannot drift from the code."""

from __future__ import annotations

import argparse


def _help_texts() -> list[tuple[str, str]]:
    from racjax.cli.main import build_parser

    parser = build_parser()
    pages = [("racjax", parser.format_help())]
    for action in parser._actions:  # argparse exposes sub-parsers only here
        if isinstance(action, argparse._SubParsersAction):
            pages += [(f"racjax {name}", sub.format_help()) for name, sub in action.choices.items()]
    return pages


def on_page_markdown(markdown: str, page, config, files) -> str:
    if page.file.src_uri != "cli.md":
        return markdown
    sections = [f"## `{name}`\n\n```text\n{text.rstrip()}\n```\n" for name, text in _help_texts()]
    return markdown.replace("<!-- cli-reference -->", "\n".join(sections))
