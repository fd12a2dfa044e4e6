"""The ``trainer`` command line: the parser and ``main``. Each subcommand is a module of
:mod:`trainer.commands`; a usage error in any of them is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .commands import COMMANDS
from .commands.common import EXIT_USAGE, CliError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trainer", description="DeepSimHO trainer: data, training, evaluation and "
                                     "the simulation pool's client.")
    parser.add_argument("--version", action="version", version=f"%(prog)s (deepsimho) {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for command in COMMANDS:
        command.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from simworker.transport import ConnectError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ConnectError, CliError) as exc:
        print(f"trainer: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
