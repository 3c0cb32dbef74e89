"""What every command-line tool of the project shares: its ``ArgumentParser``.

The tools take their ``--help`` text from the docstrings, which are written for the API reference in
reStructuredText: ``ArgumentParser`` prints them as plain text (``plain_text``: the double backticks
of inline code dropped), in the usage, the description, the options' help and the epilog alike. The
subcommands' parsers are of the same class (argparse makes them so), so they print the same way.
Imports nothing of the project, like ``errors``: every layer's command line may use it.
"""

from __future__ import annotations

import argparse


def plain_text(text: str) -> str:
    """``text`` without reST's inline-code markup: ````--out DIR```` reads ``--out DIR``."""
    return text.replace("``", "")


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose help and usage are plain text (``plain_text``)."""

    def format_help(self) -> str:
        return plain_text(super().format_help())

    def format_usage(self) -> str:
        return plain_text(super().format_usage())


__all__ = ["ArgumentParser", "plain_text"]
