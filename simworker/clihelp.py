"""The help layout both command lines (``simworker`` and ``trainer``) use."""

from __future__ import annotations

import argparse


class HelpFormatter(argparse.HelpFormatter):
    """--help shows each option's default where it has one (not for flags and options that default to
    nothing), and its choices where its metavar hides them."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.choices and action.metavar is not None and "choices" not in text:
            text += " (choices: " + ", ".join(map(str, action.choices)) + ")"
        nothing = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if "default" not in text and not nothing and action.option_strings and action.nargs != 0:
            text += " (default: %(default)s)"
        return text
