"""``trainer evaluate``: the paper's table for a checkpoint on a data set, or for a predictions file."""

from __future__ import annotations

import sys
from pathlib import Path

from .common import (
    CliError,
    add_parser,
    add_transport_args,
    audit_verdict,
    check_transport,
    open_pool,
    scoring_objects,
)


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
    objects = p.add_mutually_exclusive_group()
    objects.add_argument("--ycb-root", metavar="DIR",
                         help="the YCB models to score against, DIR/models/<name>/textured_simple.obj "
                              "(default: the checkpoint's data.ycb_root)")
    objects.add_argument("--procedural-objects", action="store_true",
                         help="score real-data predictions (DexYCB, HO3D) against the procedural look-alike "
                              "objects instead of the real YCB models")
    p.add_argument("--device", default="auto",
                   help="where the checkpoint's networks run: auto, cpu, cuda, cuda:N or mps (any device trained on)")
    add_transport_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    check_transport(args)
    try:
        if args.checkpoint:
            import dataclasses

            from ..training.config import REAL_DATA_KINDS
            from ..data import open_dataset
            from ..training.factory import load_trained

            tr = load_trained(Path(args.checkpoint), args.device)
            kind = tr.cfg.data.kind
            ycb_root = scoring_objects(kind in REAL_DATA_KINDS, kind, args.ycb_root or tr.cfg.data.ycb_root,
                                       args.procedural_objects, args.checkpoint)
            # The data set must be there before any worker starts (a missing one is a quick usage error).
            data_cfg = dataclasses.replace(tr.cfg.data, root=args.data or tr.cfg.data.root)
            open_dataset(data_cfg, args.split or data_cfg.test_split)
        else:
            from ..evaluation.predictions import check_objects, data_kind, is_real_data, load_predictions

            pred = load_predictions(args.predictions)
            check_objects(pred, args.predictions)
            kind = data_kind(pred)
            ycb_root = scoring_objects(is_real_data(kind, pred["obj_name"]), kind, args.ycb_root,
                                       args.procedural_objects, args.predictions)
    except (FileNotFoundError, ValueError, KeyError) as exc:
        raise CliError(str(exc)) from None
    from ..evaluation import evaluate as ev  # torch: after the checks, so that a usage error is quick
    with open_pool(args) as pool:
        try:
            if args.checkpoint:
                metrics, _ = ev.evaluate_checkpoint(tr, pool, args.data, args.split, args.save_predictions,
                                                    ycb_root=ycb_root, procedural_objects=ycb_root is None)
                name = args.name or Path(args.checkpoint).parent.name
                out = args.json or str(Path(args.checkpoint).with_name("metrics.json"))
            else:
                metrics = ev.evaluate_predictions(pred, pool, ycb_root=ycb_root)
                name = args.name or Path(args.predictions).stem
                out = args.json
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise CliError(str(exc)) from None
        code = audit_verdict(pool)
    print(ev.format_table({name: metrics}))
    if out:
        ev.write_json(out, {name: metrics})
        print(f"wrote {out}", file=sys.stderr)
    return code
