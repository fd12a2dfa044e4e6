"""A refiner distilled from the search (benchmarks/refinement/distill.py) against the refinement benchmark's
other arms and against test-time search, on the same noisy held-out inputs.

    python benchmarks/refine_distill.py [--out out/refine_distill] [--grasps-from out/refine]
        [--gain-report out/refine/refine_gain.json] [--seeds 0 1 2] [--tts-budget 128] [--docs docs] [--quick]

1. The grasps, the calibrated noise and the held-out inputs of benchmarks/refine_gain.py (its grasps read
   from ``--grasps-from``), the same refiner, steps, batches and seeds.
2. Per seed: w/o DeepSim (the accuracy losses alone) and the distilled refiner (the same, plus the
   distillation term on the buffer of searched poses); McNemar's exact test per seed and pooled, with the
   bootstrap interval that keeps a sample's seeds together.
3. For the first seed: test-time search (``trainer refine``'s, ``--tts-budget`` simulations per sample) on
   the noisy input and on the distilled refiner's output.
4. One table: noisy input, w/o DeepSim, with DeepSim and with FD (read from ``--gain-report``, the main
   pair's run on the same inputs, when given), the distilled refiner, test-time search on the input, and
   the distilled refiner followed by test-time search, with the training labels and the test-time
   simulations and seconds per sample of each.

Every figure is simulated with deepsimho-v1; training and search labels use deepsimho-v1-fast. Writes
``refine_distill.json`` and ``refine_distill_table.md`` to ``--out`` (and ``--docs``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.evaluation.evaluate import accuracy_metrics, evaluate_predictions  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from benchmarks.refinement import experiment as rx  # noqa: E402
from benchmarks.refinement.refiner import RefineConfig, refine  # noqa: E402
from trainer.refine import SearchOptions, refine_predictions  # noqa: E402

BASELINE, DISTILL = "w/o DeepSim", "distilled refiner"
KEYS = ("MJE_cm", "SMCE_cm", "CP_pct", "PD_cm", "SD_cm", "SR_pct")


def tts(setup, labels, cfg, budget: int, seed: int, say, name: str) -> tuple[dict, np.ndarray]:
    """Test-time search from configurations ``cfg``: the row's figures and the per-sample stable flags."""
    pred = rx.predictions_of(setup, cfg, setup.gt_test)
    # ``budget``: driving simulations, the input and 4 finalists scored on top (the table's figures)
    opts = SearchOptions(budget=budget + 1 + 4, finalists=4, rounds=2 if budget <= 16 else 4, seed=seed)
    res = refine_predictions(pred, labels, setup.table, opts)
    refined, rep, s = res.predictions, res.report, res.summary
    m = evaluate_predictions(refined, labels, "deepsimho-v1")  # the exact profile's answers: from the label cache
    m.update(accuracy_metrics(refined, setup.table))
    m.update(tts_simulations=s["simulations_per_sample"], tts_s_per_sample=s["s_per_sample"], n=s["n"])
    say(f"  {name}: SR {s['SR_before_pct']:.1f}% -> {s['SR_after_pct']:.1f}% in {s['wall_s']:.0f} s")
    return m, rep["stable_after"]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine_distill")
    ap.add_argument("--grasps-from", default="out/refine")
    ap.add_argument("--gain-report", default=None, help="refine_gain.json of the main pair on the same inputs")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--joint-steps", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--distill-rows", type=int, default=4)
    ap.add_argument("--distill-budget", type=int, default=32)
    ap.add_argument("--lambda-d", type=float, default=1.0)
    ap.add_argument("--tts-budget", type=int, default=128)
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a tiny run (the test suite's)")
    args = ap.parse_args(argv)
    train_num, test_num = (24, 24) if args.quick else (1500, 600)
    if args.quick:
        args.seeds, args.joint_steps, args.batch_size, args.tts_budget = [0], 6, 6, 8
        args.distill_rows, args.distill_budget = 6, 16
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for f in (f"grasps-train-{train_num}-seed0.npz", f"grasps-test-{test_num}-seed{rx.HELDOUT_SEED_OFFSET}.npz"):
        if (Path(args.grasps_from) / f).is_file() and not (out / f).is_file():
            shutil.copy(Path(args.grasps_from) / f, out / f)
    say = lambda m: print(m, flush=True)  # noqa: E731
    t_start = time.perf_counter()
    hidden = [64, 64, 64, 32, 16, 8] if args.quick else [1024, 1024, 1024, 512, 256, 128]
    # refine_gain.py's refiner and steps (its joint stage starts after the warm-up's step count)
    base = RefineConfig(batch_size=args.batch_size, warmup_steps=4 if args.quick else 400, joint_steps=args.joint_steps,
                        deepsim_hidden=hidden, sdf_resolution=24 if args.quick else 48, probe_every=0,
                        distill_rows=args.distill_rows, distill_budget=args.distill_budget,
                        distill_rounds=2, distill_elite=2 if args.quick else 4, lambda_d=args.lambda_d)
    rows, flags, runs = {}, {BASELINE: {}, DISTILL: {}}, {}
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.wait_for_workers(args.local_workers, 60)
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        setup = rx.prepare(out, labels, train_num, test_num, 0, DEFAULT_OBJECTS[:4] if args.quick else DEFAULT_OBJECTS,
                           get_profile("deepsimho-v1-fast"), get_profile("deepsimho-v1"), say, base.sdf_resolution)
        rows["noisy input"] = rx.evaluate_arm(setup, None, "noisy")
        for seed in args.seeds:
            for name, arm in ((BASELINE, "none"), (DISTILL, "distill")):
                r = rx.run_arm(setup, replace(base, arm=arm, seed=seed), None, say)
                m = rx.evaluate_arm(setup, r, f"{name}-{seed}")
                t0 = time.perf_counter()
                with torch.no_grad():
                    refine(r, setup.noisy_test)
                m.update(labels=r.labels_used, train_s=r.seconds,
                         forward_s_per_sample=(time.perf_counter() - t0) / len(setup.test))
                if arm == "distill":
                    m.update(made_stable=r.distill["made_stable"], searched=r.distill["searched"])
                    say(f"  distill seed {seed}: {r.distill['made_stable']} of {r.distill['searched']} searched "
                        f"predictions made stable, {r.labels_used} labels; SR {m['SR_pct']:.1f}%")
                rows[f"{name}, seed {seed}"] = m
                flags[name][seed] = m["stable"]
                runs[name, seed] = r
        first = args.seeds[0]
        tts_in, _ = tts(setup, labels, setup.noisy_test, args.tts_budget, first, say, "search on the input")
        with torch.no_grad():
            distilled = refine(runs[DISTILL, first], setup.noisy_test).detach()
        tts_d, _ = tts(setup, labels, distilled, args.tts_budget, first, say, "distilled, then search")
    for name in (BASELINE, DISTILL):
        ms = [rows[f"{name}, seed {s}"] for s in args.seeds]
        rows[f"{name}, mean of {len(ms)}"] = {**{k: float(np.mean([m[k] for m in ms])) for k in KEYS},
                                              "labels": float(np.mean([m["labels"] for m in ms])),
                                              "forward_s_per_sample": float(np.mean([m["forward_s_per_sample"] for m in ms])),
                                              "n": ms[0]["n"]}
    a = np.concatenate([flags[BASELINE][s] for s in args.seeds])
    b = np.concatenate([flags[DISTILL][s] for s in args.seeds])
    pooled = {**rx.mcnemar(a, b), "sr_diff_95": rx.paired_cluster_bootstrap(flags[BASELINE], flags[DISTILL])}
    per_seed = {s: {**rx.mcnemar(flags[BASELINE][s], flags[DISTILL][s]),
                    "sr_diff_95": rx.bootstrap_sr_diff(flags[BASELINE][s], flags[DISTILL][s])} for s in args.seeds}
    table = {"noisy input": {**rows["noisy input"], "labels": 0}}
    mean = lambda n: rows[f"{n}, mean of {len(args.seeds)}"]  # noqa: E731
    table[BASELINE] = mean(BASELINE)
    if args.gain_report and Path(args.gain_report).is_file():
        gain = json.loads(Path(args.gain_report).read_text())
        cfg = gain["config"]
        per_step = 3 * cfg["batch_size"]
        for name, arm in gain["arms"].items():
            if name.startswith("with DeepSim") and "mean of" in name:
                table[name.split(", mean")[0]] = {**arm, "labels": per_step * (cfg["warmup_steps"] + cfg["joint_steps"])}
            if name.startswith("with FD"):
                table[name] = {**arm, "labels": per_step * cfg["joint_steps"]}
    table[DISTILL] = mean(DISTILL)
    table[f"test-time search on the input ({args.tts_budget})"] = {**tts_in, "labels": 0}
    table[f"distilled, then test-time search ({args.tts_budget})"] = {**tts_d, "labels": mean(DISTILL)["labels"]}
    md = table_md(table)
    print("\n" + md)
    print(f"{DISTILL} vs {BASELINE}, {len(args.seeds)} seeds pooled ({len(a)} pairs): gained {pooled['gained']}, lost "
          f"{pooled['lost']}, McNemar p = {pooled['p_value']:.3g}, SR difference 95% [{pooled['sr_diff_95'][0]:+.2f}, "
          f"{pooled['sr_diff_95'][1]:+.2f}]")
    wall = time.perf_counter() - t_start
    print(f"wall time {wall / 60:.1f} min on {args.local_workers} local workers")
    clean = lambda m: {k: v for k, v in m.items() if k not in ("stable", "sd_m")}  # noqa: E731
    report = {"config": vars(args), "table": {k: clean(v) for k, v in table.items()},
              "seeds": {k: clean(v) for k, v in rows.items() if ", seed" in k}, "pooled": pooled,
              "per_seed": {str(k): v for k, v in per_seed.items()}, "wall_s": wall}
    for d in [out] + ([Path(args.docs)] if args.docs else []):
        d.mkdir(parents=True, exist_ok=True)
        (d / "refine_distill.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
        (d / "refine_distill_table.md").write_text(md)


def table_md(table: dict) -> str:
    head = ("| arm | MJE (cm) | SMCE (cm) | CP (%) | PD (cm) | SD (cm) | SR (%) | training labels | test-time sims/sample "
            "| test-time s/sample |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name, m in table.items():
        cells = [f"{m[k]:.2f}" if m.get(k) is not None else "-" for k in KEYS]
        sims = m.get("tts_simulations")
        secs = m.get("tts_s_per_sample", m.get("forward_s_per_sample"))
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {int(m.get('labels') or 0):,} | "
                     f"{'-' if sims is None else f'{sims:.0f}'} | {'-' if secs is None else f'{secs:.4f}'} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
