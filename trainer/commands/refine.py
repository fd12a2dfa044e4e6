"""``trainer refine PREDICTIONS.npz --out REFINED.npz``: any estimator's predictions made more stable by a
search through the simulator (trainer/refine/search.py, docs/refine.md)."""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

from protocol import profile_names

from .common import CliError, add_parser, add_transport_args, check_transport, open_pool, say, scoring_objects


def register(sub) -> None:
    from ..refine.search import SearchOptions

    d = SearchOptions()
    p = add_parser(sub, "refine", "make predictions more stable by searching their poses through the simulator",
                   "For every prediction of PREDICTIONS.npz, a cross-entropy search over the object's pose (and, "
                   "with --search-hand, the hand's root and global rotation) that minimises the simulated SD plus a "
                   "proximity cost, keeping the best candidate seen: no output scores worse than its input. Writes "
                   "a PREDICTIONS file that trainer evaluate scores, and a per-sample report (docs/refine.md).")
    p.add_argument("predictions", metavar="PREDICTIONS.npz", help="the predictions (docs/protocol.md)")
    p.add_argument("--out", required=True, metavar="REFINED.npz", help="where the refined predictions go")
    p.add_argument("--report", metavar="FILE.csv", default=None,
                   help="the per-sample report (default: REFINED.csv beside --out); the summary goes to FILE.json")
    add_transport_args(p)
    p.add_argument("--budget", type=int, default=d.budget, metavar="N",
                   help="simulations per sample under the driving profile, the input's own included")
    p.add_argument("--rounds", type=int, default=d.rounds, help="rounds of the cross-entropy method")
    p.add_argument("--elite", type=int, default=None,
                   help="candidates each round's next mean comes from (default: 3/16 of a round's, at least 2)")
    p.add_argument("--finalists", type=int, default=d.finalists, metavar="K",
                   help="the driving profile's best candidates that the scoring profile simulates to pick the answer")
    p.add_argument("--search-hand", action="store_true", help="also move the hand's root and global rotation")
    p.add_argument("--proximity-weight", type=float, default=d.proximity_weight, metavar="W",
                   help="cm of SD that a 1 cm move costs (the cost grows with the move squared)")
    p.add_argument("--lever", type=float, default=d.lever_m, metavar="M",
                   help="a turn costs as the arc it sweeps at this radius (m)")
    p.add_argument("--profile", default="auto", choices=["auto", *profile_names()],
                   help=f"the profile driving the search (auto: {d.profile} when the file has 'hand_rest_verts', "
                        "which its rigid parts are compiled from, else deepsimho-v1)")
    p.add_argument("--score-profile", default=d.score_profile, choices=profile_names(),
                   help="the profile that scores the input and the answer")
    p.add_argument("--seed", type=int, default=d.seed, help="the candidates' seed (each row draws its own)")
    p.add_argument("--label-cache", metavar="FILE", default=None,
                   help="answer repeated simulations from this SQLite label cache (and add to it)")
    objects = p.add_mutually_exclusive_group()
    objects.add_argument("--ycb-root", metavar="DIR", help="the real YCB models, DIR/models/<name>/textured_simple.obj")
    objects.add_argument("--procedural-objects", action="store_true",
                         help="search real-data predictions against the procedural look-alike objects")
    p.add_argument("--cache-dir", type=Path, default=None, help="decomposition cache for local workers")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _options(args, profile: str):
    from ..refine.search import SearchOptions

    try:
        return SearchOptions(budget=args.budget, rounds=args.rounds, elite=args.elite, hand=args.search_hand,
                             proximity_weight=args.proximity_weight, lever_m=args.lever, profile=profile,
                             score_profile=args.score_profile, finalists=args.finalists, seed=args.seed)
    except ValueError as exc:
        raise CliError(str(exc).replace("search: ", "--")) from None


def _driving_profile(args, pred) -> str:
    """The profile driving the search (``auto`` resolved), after checking that the file has the rest pose
    any rigid-part profile of the two needs."""
    from protocol import DEFAULT_PROFILE_NAME

    from ..refine.search import SearchOptions, needs_rest_pose

    has_rest = "hand_rest_verts" in pred
    profile = args.profile
    if profile == "auto":
        profile = SearchOptions.profile if has_rest else DEFAULT_PROFILE_NAME
    for name, flag in ((profile, "--profile"), (args.score_profile, "--score-profile")):
        if needs_rest_pose(name) and not has_rest:
            raise CliError(f"{flag} {name} compiles the hand's rigid parts from its rest pose: {args.predictions} has "
                           "no 'hand_rest_verts' (V, 3); add it, or choose deepsimho-v1")
    return profile


def _outputs(args) -> tuple[Path, Path, Path]:
    out = Path(args.out)
    if out.suffix != ".npz":
        raise CliError(f"--out {out}: the refined predictions are an .npz file")
    if not out.parent.is_dir():
        raise CliError(f"--out {out}: no such folder {out.parent}")
    if out.resolve() == Path(args.predictions).resolve():
        raise CliError(f"--out {out}: the same file as the input")
    report = Path(args.report) if args.report else out.with_suffix(".csv")
    if not report.parent.is_dir():
        raise CliError(f"--report {report}: no such folder {report.parent}")
    return out, report, report.with_suffix(".json")


def run(args) -> int:
    import numpy as np
    from tqdm import tqdm

    from ..pool import PoolError
    from ..predictions import PredictionsError, data_kind, load_predictions, object_table
    from ..refine.search import REPORT_KEYS, SearchOptions, format_summary, refine_predictions

    check_transport(args)
    _options(args, SearchOptions.profile)  # the options' own checks first, before reading anything
    out, report_csv, report_json = _outputs(args)
    try:
        pred = load_predictions(args.predictions)
        from ..predictions import is_real_data

        kind = data_kind(pred)
        ycb_root = scoring_objects(is_real_data(kind, pred["obj_name"]), kind, args.ycb_root, args.procedural_objects,
                                   args.predictions)
        table = object_table(pred, ycb_root, args.predictions)
    except PredictionsError as exc:
        raise CliError(str(exc)) from None
    opts = _options(args, _driving_profile(args, pred))
    n = len(pred["obj_name"])
    t0 = time.perf_counter()
    with open_pool(args) as pool:
        labels = pool
        if args.label_cache:
            from ..label_cache import CachedLabeller, LabelCache

            labels = CachedLabeller(pool, LabelCache(args.label_cache))
        if args.local_workers:  # spread the work over all of them, not over the first one up
            pool.wait_for_workers(args.local_workers, 60)
        total = n * (opts.rounds * opts.per_round + 1 + opts.finalists)
        with tqdm(total=total, unit="sim", desc="refine", file=sys.stderr, disable=args.quiet or None) as bar:
            try:
                refined, report, summary = refine_predictions(pred, labels, table, opts, progress=bar.update)
            except PoolError as exc:
                raise CliError(str(exc)) from None
        summary["workers"] = pool.stats()["workers"]
    np.savez(out, **refined, **{f"refine_{k}": report[k] for k in REPORT_KEYS})
    with open(report_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "obj_name", *REPORT_KEYS])
        for i in range(n):
            w.writerow([i, pred["obj_name"][i], *(_cell(report[k][i]) for k in REPORT_KEYS)])
    summary["wall_s"] = time.perf_counter() - t0
    report_json.write_text(json.dumps(summary, indent=2) + "\n")
    print(format_summary(summary))
    say(f"wrote {out}, {report_csv} and {report_json}")
    return 0


def _cell(v):
    import numpy as np

    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    return f"{float(v):.6g}"
