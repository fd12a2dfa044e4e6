"""One module per ``trainer`` subcommand; each has ``register(subparsers)`` and ``run(args) -> int``.
:mod:`trainer.cli` holds the parser and ``main``; :mod:`.common` what the commands share."""

from . import (
    bank,
    demo,
    evaluate,
    fit_surrogate,
    label,
    merge,
    quarantine,
    refine,
    render,
    show,
    show_data,
    status,
    synth,
    train,
)

COMMANDS = (synth, train, evaluate, refine, merge, bank, fit_surrogate, demo, label, status, quarantine, render, show, show_data)
