"""What the ``trainer`` subcommands share: the one-line error, the transport options, the pool."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from simworker.clihelp import HelpFormatter

EXIT_USAGE = 2
EXIT_UNREPAIRED = 3  # the output is written, but rows of a quarantined worker in it are marked, not labels


class CliError(Exception):
    """One line for the user; the command exits with status 2."""


def add_parser(sub, name: str, help: str, description: str | None = None) -> argparse.ArgumentParser:
    return sub.add_parser(name, help=help, description=description or help, formatter_class=HelpFormatter)


def say(message: str) -> None:
    """A line on stderr that leaves any progress bar intact."""
    from tqdm import tqdm

    tqdm.write(message, file=sys.stderr)


def add_transport_args(p: argparse.ArgumentParser, local: bool = True, required: bool | None = None) -> None:
    """--connect or (with ``local``) --local-workers, one of them ``required`` (default: with ``local``)."""
    g = p.add_mutually_exclusive_group(required=local if required is None else required)
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh router endpoint the workers are connected to, e.g. tcp/10.0.0.5:7447 (repeatable)")
    if local:
        g.add_argument("--local-workers", type=int, metavar="N",
                       help="start N simworker processes on this machine, connected to this process")
        from ..labels.audit import DEFAULT_FRACTION

        p.add_argument("--audit-fraction", type=float, default=DEFAULT_FRACTION, metavar="F",
                       help="share of the labels simulated again on another worker to check the workers "
                            "(docs/operations.md, 'The audit'; 0: off)")
    p.add_argument("--namespace", default="default", help="key namespace: deepsimho/<NS>/...")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (user/password, TLS, ...)")
    p.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="keep trying to reach the router for this long (s)")


def check_transport(args) -> None:
    from protocol.keys import check_name

    try:
        check_name(args.namespace)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise CliError(f"--zenoh-config {args.zenoh_config}: no such file")
    if getattr(args, "local_workers", None) is not None and args.local_workers < 1:
        raise CliError("--local-workers must be at least 1")
    if not 0.0 <= getattr(args, "audit_fraction", 0.0) <= 1.0:
        raise CliError(f"--audit-fraction must be in [0, 1], got {args.audit_fraction:g}")


def pool_options(args, **over):
    from ..labels.pool import PoolOptions

    return PoolOptions(namespace=args.namespace, connect=args.connect or [], zenoh_config=args.zenoh_config,
                       local_workers=args.local_workers or 0, connect_timeout_s=args.connect_timeout,
                       cache_dir=getattr(args, "cache_dir", None),
                       **{"audit_fraction": getattr(args, "audit_fraction", PoolOptions.audit_fraction), **over})


def open_pool(args, **over):
    """A SimPool from the transport options, after checking them."""
    from ..labels.pool import SimPool

    check_transport(args)
    return SimPool(pool_options(args, **over))


def audit_verdict(pool, quiet: bool = False) -> int:
    """The audit's part of a command's summary (stderr): what it repaired in the command's output, whom it
    quarantined, and why it cannot act where it cannot; the exit status: EXIT_UNREPAIRED when rows of a
    quarantined worker could not be simulated again (they are marked error in the output), else 0."""
    from ..labels.repairs import audit_lines

    a = pool.stats()["audit"]
    if not quiet:
        for line in audit_lines(a):
            say(line)
    return EXIT_UNREPAIRED if a.get("outputs", {}).get("unrepaired") else 0


def scoring_objects(real: bool, kind: str | None, ycb_root: str | None, procedural: bool, what: str) -> str | None:
    """The YCB root to score against (None: the procedural objects), after checking the choice."""
    if procedural:
        if real:
            say(f"warning: {what}: the figures are against procedural look-alike objects, not the real YCB meshes")
        return None
    if ycb_root:
        if not Path(ycb_root).is_dir():
            raise CliError(f"YCB root {ycb_root}: no such folder (pass --ycb-root DIR or --procedural-objects)")
        return ycb_root
    if real:
        data = f"{kind} data" if kind else "real data (YCB objects, no data_kind)"
        raise CliError(f"{what}: {data} needs --ycb-root DIR (the real YCB models) or --procedural-objects "
                       "(score against procedural look-alikes)")
    return None
