"""Test-time search through the simulator at full size: what ``trainer refine`` gains on the refinement
benchmark's noisy held-out inputs, against how many simulations it spends.

    python benchmarks/refine_search.py [--out out/refine_search] [--grasps-from out/refine] [--docs docs]
        [--budgets 16 64 120 256] [--seeds 0 1 2] [--seed-budget 120] [--search-hand] [--quick]

1. The held-out grasps of benchmarks/refine_gain.py (seed 1000, the ground-truth-stable ones; read from
   ``--grasps-from`` when that run made them, else made here) and its calibrated noise (MJE 1.12 cm, SMCE
   1.7 cm); ``--seeds`` are noise draws (2000 + seed), n >= 348 inputs each.
2. Every input searched by :func:`trainer.refine.refine_predictions` (the cross-entropy method over
   the object's 6-D pose, deepsimho-v1-fast driving, deepsimho-v1 scoring the input and the answer): at
   every budget of ``--budgets`` for the first seed, at ``--seed-budget`` for the others.
3. Per run: SR, SD, MJE and SMCE before and after, gained and lost (McNemar's exact test), mm and degrees
   moved, seconds per sample on ``--local-workers`` local workers, the labels per second, and the
   projection for N cores (seconds per sample times workers / N: the pool scales linearly to 8 workers,
   docs/benchmarks.md), and how often the fast and the exact profile disagree on the searched poses.

Writes ``refine_search.json`` and ``refine_search_table.md`` to ``--out`` (and ``--docs``). The label cache
(``--out``/labels.sqlite) makes a rerun cheap.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.evaluation.evaluate import accuracy_metrics  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from benchmarks.refinement import experiment as rx  # noqa: E402
from trainer.refine import SearchOptions, refine_predictions  # noqa: E402

CORES = (8, 32, 128)


def run_one(setup, labels, pred, opts, workers: int, say) -> dict:
    before = accuracy_metrics(pred, setup.table)
    res = refine_predictions(pred, labels, setup.table, opts)
    refined, rep, s = res.predictions, res.report, res.summary
    after = accuracy_metrics(refined, setup.table)
    st = rx.mcnemar(rep["stable_before"], rep["stable_after"])
    sims = float(rep["simulations"].mean())
    row = {"budget": opts.drive, "seed": opts.seed, "n": s["n"], "SR_before_pct": s["SR_before_pct"],
           "SR_after_pct": s["SR_after_pct"], "SR_gain_pts": s["SR_after_pct"] - s["SR_before_pct"],
           "SD_before_cm": s["SD_before_cm"], "SD_after_cm": s["SD_after_cm"], "MJE_before_cm": before["MJE_cm"],
           "MJE_after_cm": after["MJE_cm"], "SMCE_before_cm": before["SMCE_cm"], "SMCE_after_cm": after["SMCE_cm"],
           "gained": st["gained"], "lost": st["lost"], "p_value": st["p_value"], "kept_input": s["kept_input"],
           "obj_moved_mm": s["obj_moved_mm"], "obj_turned_deg": s["obj_turned_deg"],
           "simulations_per_sample": sims, "s_per_sample": s["s_per_sample"], "labels_per_s": sims * s["n"] / s["wall_s"],
           "profiles_disagree_pct": s["profiles_disagree_pct"],
           "profiles_disagree_on_moved_pct": s["profiles_disagree_on_moved_pct"],
           "projected_s_per_sample": {str(c): s["s_per_sample"] * workers / c for c in CORES}}
    say(f"  budget {opts.budget}, noise seed {opts.seed}: SR {row['SR_before_pct']:.1f}% -> {row['SR_after_pct']:.1f}% "
        f"(+{row['SR_gain_pts']:.1f}; gained {st['gained']}, lost {st['lost']}, p = {st['p_value']:.2g}), SMCE "
        f"{row['SMCE_before_cm']:.2f} -> {row['SMCE_after_cm']:.2f} cm, moved {row['obj_moved_mm']:.1f} mm, "
        f"{row['s_per_sample']:.3f} s per sample, profiles disagree on {row['profiles_disagree_pct']:.1f}%")
    return row


def table_md(rows: list[dict]) -> str:
    head = ("| budget | noise seed | n | SR before | SR after | gain (pts) | gained / lost | SD (cm) | MJE (cm) | SMCE (cm) "
            "| moved (mm, deg) | s/sample | 32 cores | fast/exact disagree |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        lines.append(f"| {r['budget']} | {r['seed']} | {r['n']} | {r['SR_before_pct']:.1f} | {r['SR_after_pct']:.1f} | "
                     f"{r['SR_gain_pts']:+.1f} | {r['gained']} / {r['lost']} | {r['SD_before_cm']:.2f} -> "
                     f"{r['SD_after_cm']:.2f} | {r['MJE_before_cm']:.2f} -> {r['MJE_after_cm']:.2f} | "
                     f"{r['SMCE_before_cm']:.2f} -> {r['SMCE_after_cm']:.2f} | {r['obj_moved_mm']:.1f}, "
                     f"{r['obj_turned_deg']:.1f} | {r['s_per_sample']:.3f} | {r['projected_s_per_sample']['32']:.3f} | "
                     f"{r['profiles_disagree_pct']:.1f}% |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine_search")
    ap.add_argument("--grasps-from", default="out/refine", help="a refine_gain.py --out folder whose grasps to reuse")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--budgets", type=int, nargs="+", default=[16, 64, 120, 256])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--seed-budget", type=int, default=120,
                    help="the budget every seed runs (120 driving + 5 scoring: 125 simulations per sample)")
    ap.add_argument("--test-num", type=int, default=600)
    ap.add_argument("--search-hand", action="store_true")
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a tiny run (the test suite's)")
    args = ap.parse_args(argv)
    if args.quick:
        args.budgets, args.seeds, args.seed_budget, args.test_num = [8], [0, 1], 8, 12
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    src = Path(args.grasps_from)
    for name in ("train", "test"):
        n = 2 if args.quick else 1500
        f = f"grasps-{name}-{args.test_num if name == 'test' else n}-seed{0 if name == 'train' else rx.HELDOUT_SEED_OFFSET}.npz"
        if (src / f).is_file() and not (out / f).is_file():
            shutil.copy(src / f, out / f)
    say = lambda m: print(m, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    rows = []
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.wait_for_workers(args.local_workers, 60)
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        setup = rx.prepare(out, labels, 2 if args.quick else 1500, args.test_num, 0,
                           DEFAULT_OBJECTS[:4] if args.quick else DEFAULT_OBJECTS, get_profile("deepsimho-v1-fast"),
                           get_profile("deepsimho-v1"), say, 24 if args.quick else 48)
        say(f"{len(setup.test)} held-out ground-truth-stable grasps; noise {json.dumps(setup.noise.to_dict())}")
        # the budget every seed runs first, then the first seed's other budgets: the main figure comes first
        plan = [(s, args.seed_budget) for s in args.seeds] + [(args.seeds[0], b) for b in args.budgets
                                                              if b != args.seed_budget]
        preds = {}
        for seed, budget in plan:
            if seed not in preds:
                gt, noisy = rx.held_out_inputs(setup.test, setup.hand, setup.noise, rx.NOISE_SEED + seed)
                preds[seed] = rx.predictions_of(setup, noisy, gt)
            # ``budget`` here counts the driving simulations (the table's figures): the input and 4 finalists
            # scored come on top
            opts = SearchOptions(budget=budget + 1 + 4, finalists=4, rounds=2 if budget <= 16 else 4,
                                 moves="object+root" if args.search_hand else "object", seed=seed)
            rows.append(run_one(setup, labels, preds[seed], opts, args.local_workers, say))
            write(args, out, rows, t0)
    write(args, out, rows, t0, final=True)


def write(args, out: Path, rows: list[dict], t0: float, final: bool = False) -> None:
    """The report so far (after every run: a stopped benchmark keeps what it measured)."""
    rows = sorted(rows, key=lambda r: (r["seed"], r["budget"]))
    at = [r for r in rows if r["budget"] == args.seed_budget]
    pooled = {"budget": args.seed_budget, "seeds": [r["seed"] for r in at],
              "SR_gain_pts_mean": float(np.mean([r["SR_gain_pts"] for r in at])),
              "SR_gain_pts_sd": float(np.std([r["SR_gain_pts"] for r in at], ddof=1)) if len(at) > 1 else None,
              "SMCE_worse_pct_mean": float(np.mean([100 * (r["SMCE_after_cm"] / r["SMCE_before_cm"] - 1) for r in at]))}
    report = {"config": vars(args), "runs": rows, "pooled": pooled, "wall_s": time.perf_counter() - t0}
    md = table_md(rows)
    if final:
        print("\n" + md)
        print(f"budget {args.seed_budget} over {len(at)} noise seeds: SR +{pooled['SR_gain_pts_mean']:.1f} points"
              + (f" (sd {pooled['SR_gain_pts_sd']:.1f})" if pooled["SR_gain_pts_sd"] is not None else "")
              + f", SMCE {pooled['SMCE_worse_pct_mean']:+.1f}%; wall {report['wall_s'] / 60:.1f} min")
    for d in [out] + ([Path(args.docs)] if args.docs and final else []):
        d.mkdir(parents=True, exist_ok=True)
        (d / "refine_search.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
        (d / "refine_search_table.md").write_text(md)


if __name__ == "__main__":
    main()
