"""``trainer evaluate``: the paper's table for a checkpoint on a data set, or for a predictions file."""

from __future__ import annotations

import sys
from pathlib import Path

from .common import CliError, add_parser, add_transport_args, open_pool


def register(sub) -> None:
    p = add_parser(sub, "evaluate", "print the paper's table for a checkpoint or a predictions file")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="FILE", help="a checkpoint written by trainer train")
    src.add_argument("--predictions", metavar="FILE", help="a PREDICTIONS.npz file (docs/protocol.md)")
    p.add_argument("--data", metavar="DIR", help="the data set (default: the checkpoint's)")
    p.add_argument("--split", default=None, help="the split (default: the configuration's test split)")
    p.add_argument("--json", metavar="FILE", help="write the table as JSON (default: next to the checkpoint)")
    p.add_argument("--save-predictions", metavar="FILE", help="write the predictions as PREDICTIONS.npz")
    p.add_argument("--name", default=None, help="row name in the table (default: the run's folder name)")
    add_transport_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from .. import evaluate as ev

    with open_pool(args) as pool:
        try:
            if args.checkpoint:
                metrics, _ = ev.evaluate_checkpoint(Path(args.checkpoint), pool, args.data, args.split,
                                                    args.save_predictions)
                name = args.name or Path(args.checkpoint).parent.name
                out = args.json or str(Path(args.checkpoint).with_name("metrics.json"))
            else:
                metrics = ev.evaluate_predictions(args.predictions, pool)
                name = args.name or Path(args.predictions).stem
                out = args.json
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise CliError(str(exc)) from None
    print(ev.format_table({name: metrics}))
    if out:
        ev.write_json(out, {name: metrics})
        print(f"wrote {out}", file=sys.stderr)
    return 0
