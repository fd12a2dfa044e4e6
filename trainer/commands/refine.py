"""``trainer refine PREDICTIONS.npz --out REFINED.npz``: any estimator's predictions made more stable by a
search through the simulator (trainer/refine/search.py, docs/refine.md)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from protocol import profile_names

from .common import (
    EXIT_UNREPAIRED,
    CliError,
    add_parser,
    add_transport_args,
    audit_verdict,
    check_transport,
    open_pool,
    say,
    scoring_objects,
)


def register(sub) -> None:
    from ..refine.options import MOVES, STARTS, SearchOptions

    d = SearchOptions()
    p = add_parser(sub, "refine", "make predictions more stable by searching their poses through the simulator",
                   "For every prediction of PREDICTIONS.npz, a search over the object's pose (with --moves, also the "
                   "hand's root and each finger's curl) that minimises the simulated SD plus a proximity cost; with "
                   "--surrogate, a DeepSim surrogate screens the candidates and only the most promising are "
                   "simulated. The exact profile scores the input and the finalists: no output scores worse than its "
                   "input. Writes a PREDICTIONS file that trainer evaluate scores, and a per-sample report "
                   "(docs/refine.md).")
    p.add_argument("predictions", metavar="PREDICTIONS.npz", help="the predictions (docs/protocol.md)")
    p.add_argument("--out", required=True, metavar="REFINED.npz", help="where the refined predictions go")
    p.add_argument("--report", metavar="FILE.csv", default=None,
                   help="the per-sample report (default: REFINED.csv beside --out); the summary goes to FILE.json")
    add_transport_args(p, required=False)
    p.add_argument("--budget", type=int, default=d.budget, metavar="N",
                   help="simulations per sample in all, both profiles: the input's score, the search's, the finalists'; "
                        "0: DeepSim's descent alone (with --surrogate; no workers needed: with them, the input and the "
                        "answer are scored)")
    p.add_argument("--start", choices=STARTS, default=None,
                   help="where the search starts: the input, or DeepSim's answer (its descent first; with --surrogate) "
                        "(default: deepsim with --surrogate or at --budget 0, else input)")
    p.add_argument("--descent-steps", type=int, default=d.descent_steps, metavar="K",
                   help="DeepSim's descent: gradient steps per sample")
    p.add_argument("--moves", choices=MOVES, default=None,
                   help="what the search may move: the object, the hand's root, each finger's curl (through the hand "
                        f"model) (default: {d.moves})")
    p.add_argument("--search-hand", action="store_true", help="the same as --moves object+root")
    p.add_argument("--surrogate", metavar="FILE|default", default=None,
                   help="a DeepSim surrogate screens the candidates and only the most promising are simulated "
                        "('default': the one that ships, for the procedural hand and deepsimho-v1-fast)")
    p.add_argument("--screen", type=int, default=d.screen, metavar="M",
                   help="with --surrogate: candidates it scores per round, of which the best are simulated")
    p.add_argument("--rounds", type=int, default=None,
                   help="rounds of the cross-entropy method (default: moving the hand, 1 under 48 driving simulations, "
                        "else 2 to 4 of about 30; moving the object alone, 1 under 128, else up to 4)")
    p.add_argument("--elite", type=int, default=None,
                   help="candidates each round's next mean comes from (default: 3/16 of a round's, at least 2)")
    p.add_argument("--finalists", type=int, default=None, metavar="K",
                   help="the driving profile's best candidates that the scoring profile simulates to pick the answer "
                        "(default: 4, 2 under a budget of 16)")
    p.add_argument("--proximity-weight", type=float, default=d.proximity_weight, metavar="W",
                   help="cm of SD that a 1 cm move costs (the cost grows with the move squared)")
    p.add_argument("--finger-weight", type=float, default=d.finger_weight, metavar="W",
                   help="cm of SD that the fingers' moves cost per cm^2 of mean squared keypoint move")
    p.add_argument("--mano-dir", metavar="DIR", default=None,
                   help="the MANO model folder: a MANO mesh's rest pose, wrist and finger moves (predictions "
                        "whose 'hand_model' is mano, or whose mesh is MANO's)")
    p.add_argument("--lever", type=float, default=d.lever_m, metavar="M",
                   help="a turn costs as the arc it sweeps at this radius (m)")
    p.add_argument("--profile", default="auto", choices=["auto", *profile_names()],
                   help=f"the profile driving the search (auto: the surrogate's, else {d.profile}; its rigid parts "
                        "come from 'hand_rest_verts', else the hand model's rest pose where the mesh is one the "
                        "project knows, else the first row)")
    p.add_argument("--score-profile", default=d.score_profile, choices=profile_names(),
                   help="the profile that scores the input and the answer")
    p.add_argument("--seed", type=int, default=d.seed, help="the candidates' seed (each row draws its own)")
    p.add_argument("--shard", metavar="I/N", default=None, type=_shard,
                   help="refine only shard I of N (0 <= I < N): blocks of 128 rows, block b in shard b mod N. N "
                        "clients, on one machine or several, share a set and its workers; each row's answer is bit for "
                        "bit the one it gets in the whole set, and `trainer merge REFINED.npz SHARD...` puts the N "
                        "outputs together")
    p.add_argument("--label-cache", metavar="FILE", default=None,
                   help="answer repeated simulations from this SQLite label cache (and add to it)")
    objects = p.add_mutually_exclusive_group()
    objects.add_argument("--ycb-root", metavar="DIR", help="the real YCB models, DIR/models/<name>/textured_simple.obj")
    objects.add_argument("--procedural-objects", action="store_true",
                         help="search real-data predictions against the procedural look-alike objects")
    p.add_argument("--cache-dir", type=Path, default=None, help="decomposition cache for local workers")
    p.add_argument("--pictures", metavar="DIR", default=None,
                   help="write DIR/refinement.png: before/after renders of the largest gains, one input kept and one "
                        "still unstable, each with its SD before and after and how far it moved")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _moves(args) -> str:
    from ..refine.options import SearchOptions

    if args.search_hand and args.moves not in (None, "object+root"):
        raise CliError(f"--search-hand is --moves object+root; it contradicts --moves {args.moves}")
    return "object+root" if args.search_hand else args.moves or SearchOptions.moves


def _options(args, profile: str):
    from ..refine.options import SearchOptions

    try:
        return SearchOptions(budget=args.budget, moves=_moves(args), rounds=args.rounds, elite=args.elite,
                             finalists=args.finalists, proximity_weight=args.proximity_weight,
                             finger_weight=args.finger_weight, lever_m=args.lever, screen=args.screen, profile=profile,
                             score_profile=args.score_profile, seed=args.seed, start=args.start,
                             descent_steps=args.descent_steps)
    except ValueError as exc:
        raise CliError(str(exc).replace("search: ", "--")) from None


def _surrogate(args):
    """The surrogate (None without --surrogate), loaded before the profile is chosen: ``auto`` drives with
    its profile."""
    if not args.surrogate:
        return None
    from ..deepsim.surrogates import SurrogateError, load_surrogate

    try:
        return load_surrogate(args.surrogate)
    except SurrogateError as exc:
        raise CliError(str(exc).splitlines()[0]) from None


def _driving_profile(args, surrogate) -> str:
    """The profile driving the search, ``auto`` resolved: the surrogate's, else the fast profile (every
    file has a rest pose for its rigid parts once :func:`trainer.evaluation.predictions.with_rest_pose` has run)."""
    from ..refine.options import SearchOptions

    if args.profile != "auto":
        return args.profile
    return surrogate.profile if surrogate is not None else SearchOptions.profile


def _hand_and_screen(args, pred, opts, surrogate):
    """The hand model finger moves go through (None without them), after checking the surrogate against
    the predictions' hand and the driving profile (its template's points found on another mesh), before
    any worker starts."""
    from ..evaluation.predictions import topology
    from ..refine.run import hand_for_fingers
    from ..deepsim.surrogates import SurrogateError

    hand = None
    try:
        if opts.layout.fingers:
            hand = hand_for_fingers(pred, None, args.mano_dir)
        if surrogate is not None:
            topo = topology(pred)
            surrogate.check(topo.faces, topo.parts, opts.profile)
            surrogate.hand_points(topo)
    except (SurrogateError, ValueError, FileNotFoundError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    return hand


def _shard(text: str) -> tuple[int, int]:
    """``I/N`` -> (I, N), 0 <= I < N; argparse turns the ValueError into one line and exit 2."""
    import argparse

    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not I/N (two integers, such as 0/4)") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"{text!r}: needs 0 <= I < N")
    return i, n


def shard_rows(pred: dict, shard: tuple[int, int]) -> tuple[dict, np.ndarray, list[str]]:
    """(the shard's rows of ``pred``, their indices in it, the per-row keys): every array with a row per
    prediction is cut, the shared ones (the hand's faces, parts, rest pose, names of one value) kept."""
    from ..evaluation.predictions import SHARED

    from ..refine.options import ROW_BLOCK

    i, n_shards = shard
    n = len(pred["obj_name"])
    # whole blocks of ROW_BLOCK rows, block b to shard b mod N: every batch of the run is the whole run's
    ids = np.arange(n)[(np.arange(n) // ROW_BLOCK) % n_shards == i]
    per_row = [k for k, v in pred.items() if k not in SHARED and np.ndim(v) > 0 and len(v) == n]
    return {k: (v[ids] if k in per_row else v) for k, v in pred.items()}, ids, per_row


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
    from tqdm import tqdm

    from ..labels.pool import PoolError
    from ..evaluation.predictions import PredictionsError, data_kind, load_predictions, object_table, with_rest_pose
    from ..refine.options import SearchOptions
    from ..refine.run import format_summary, refine_predictions, save_refined

    check_transport(args)
    first = _options(args, SearchOptions.profile)  # the options' own checks first, before reading anything
    pooled = bool(args.connect or args.local_workers)
    if first.budget > 0 and not pooled:
        raise CliError(f"--budget {first.budget} simulates: give --local-workers N or --connect ENDPOINT "
                       "(--budget 0 --surrogate default needs neither)")
    if first.starts_from == "deepsim" and not args.surrogate:
        raise CliError("DeepSim's descent (--budget 0 or --start deepsim) needs --surrogate (default: the one that ships)")
    out, report_csv, report_json = _outputs(args)
    try:
        pred = load_predictions(args.predictions)
        from ..evaluation.predictions import is_real_data

        kind = data_kind(pred)
        ycb_root = scoring_objects(is_real_data(kind, pred["obj_name"]), kind, args.ycb_root, args.procedural_objects,
                                   args.predictions)
        table = object_table(pred, ycb_root, args.predictions)
    except PredictionsError as exc:
        raise CliError(str(exc)) from None
    try:
        # the whole file's rest pose, derived once: the checks below see it, and the run (a shard's too) uses it
        full, rest_from = with_rest_pose(pred, args.mano_dir)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    row_ids, per_row, n_all = None, None, len(pred["obj_name"])
    if args.shard is not None:
        pred, row_ids, per_row = shard_rows(pred, args.shard)
        if not len(row_ids):
            raise CliError(f"--shard {args.shard[0]}/{args.shard[1]}: {args.predictions} has no row in that shard")
    surrogate = _surrogate(args)
    opts = _options(args, _driving_profile(args, surrogate))
    hand = _hand_and_screen(args, full, opts, surrogate)
    n = len(pred["obj_name"])
    t0, cpu0 = time.perf_counter(), time.process_time()

    def refined(labels, sims: int):
        with tqdm(total=n * sims, unit="sim", desc="refine", file=sys.stderr,
                  disable=args.quiet or not sims or None) as bar:
            try:
                return refine_predictions(pred, labels, table, opts, progress=bar.update, surrogate=surrogate,
                                          hand=hand, mano_dir=args.mano_dir, row_ids=row_ids,
                                          rest=(full["hand_rest_verts"], rest_from))
            except PoolError as exc:
                raise CliError(str(exc)) from None

    code = 0
    if not pooled:  # DeepSim alone, nothing simulated
        result = refined(None, 0)
        summary = result.summary
    else:
        with open_pool(args) as pool:
            labels = pool
            if args.label_cache:
                from ..labels.cache import CachedLabeller, LabelCache

                labels = CachedLabeller(pool, LabelCache(args.label_cache))
            if args.local_workers:  # spread the work over all of them, not over the first one up
                pool.wait_for_workers(args.local_workers, 60)
            busy0 = {w["worker_id"]: w.get("busy_s", 0.0) for w in pool.worker_stats()}
            t_run = time.perf_counter()
            result = refined(labels, opts.budget or 2)
            summary = result.summary
            summary["workers"] = pool.stats()["workers"]
            # the workers' seconds simulating for this run (their own stats; a worker new since counts whole)
            busy = sum(w.get("busy_s", 0.0) - busy0.get(w["worker_id"], 0.0) for w in pool.worker_stats())
            summary["workers_busy_s_per_sample"] = busy / n
            wall = time.perf_counter() - t_run
            summary["workers_busy_pct"] = 100 * busy / (wall * summary["workers"]) if summary["workers"] else None
            code = audit_verdict(pool, args.quiet)
            if result.summary.get("unrepaired"):
                code = EXIT_UNREPAIRED
    summary["wall_s"] = time.perf_counter() - t0
    summary["wall_s_per_sample"] = summary["wall_s"] / n
    # this process's CPU seconds: DeepSim's descent and screening, the search's bookkeeping, packing
    summary["client_cpu_s_per_sample"] = (time.process_time() - cpu0) / n
    if row_ids is not None:  # what trainer merge needs to put the shards back in order
        summary["shard"] = f"{args.shard[0]}/{args.shard[1]}"
        result.predictions.update(refine_row=row_ids, refine_rows_total=np.int64(n_all),
                                  refine_row_keys=np.array(per_row))
    save_refined(result, out, report_csv, report_json)
    print(format_summary(summary))
    say(f"wrote {out}, {report_csv} and {report_json}")
    if args.pictures and pooled:
        from ..refine.pictures import refinement_sheet

        sheet = refinement_sheet(pred, result.predictions, result.report, table, Path(args.pictures) / "refinement.png",
                                 opts.score_profile)
        say(f"wrote {sheet}" if sheet else "no pictures: no sample to show")
    elif args.pictures:
        say("no pictures: nothing was simulated (--budget 0 without workers); SD before and after are unknown")
    return code
