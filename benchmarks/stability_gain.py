"""Does DeepSim make predictions more stable? The paper's comparison on the synthetic data set.

    python benchmarks/stability_gain.py [--data out/bench/synth] [--num 1000] [--image-size 128] [--views any]
                                        [--base-steps 1500] [--warmup-steps 150] [--joint-steps 150]
                                        [--lambda-s L] [--joint-lr LR] [--ik-steps N]
                                        [--stability-grad-to hand_and_object|object]
                                        [--seed 0] [--refine-seeds 0 1] [--test-num 1000]
                                        [--reuse-runs] [--deepsim-init default|FILE] [--set KEY=VALUE ...]

1. Generate the synthetic data set (if missing) and train the base network once (``--base-steps``,
   accuracy losses only): the shared starting point, as the paper starts both from one pretrained
   base network. A shorter base network already in ``--out/base`` is continued to ``--base-steps``
   (its learning rate is constant, so that equals training it from scratch); one trained with other
   base-stage settings is refused.
2. From that checkpoint, with the same seed and the same number of base-network updates:
   - "w/o DeepSim": ``--joint-steps`` steps of the accuracy losses alone (encoder frozen);
   - "with DeepSim": ``--warmup-steps`` of DeepSim alone, then ``--joint-steps`` of Algorithm 1.
   Both refinements run once per refinement seed (``--refine-seeds``, default two: batch order,
   perturbations, DeepSim's initialisation) from the same base network, and the checks use the means:
   one seed's SR moves by several points from run to run (3.7 points between the two baselines).
3. Evaluate both on the test split (ground-truth-stable grasps only; with ``--test-num``, on a held-out
   set generated with another seed, every ground-truth-stable sample of it) and print the paper's table
   (MJE, MCE, SMCE, CP, PD, SD, SR, and DeepSim's approximation error), the CPU time used, and write
   the table (JSON and Markdown) and a plot of both runs to ``--out``; with several refinement seeds, the
   paired comparison too (McNemar's exact test pooled over the seeds, gained and lost grasps, a bootstrap
   interval of the SR difference: ``pooled`` in the JSON).

``--deepsim-init``: the with-DeepSim arm starts from a bank-trained surrogate (``default``: the one that
ships, trainer/deepsim/surrogates/default.pt, a near-field PointNet fitted on 100,000 labels) instead of
a random MLP+S; its variant is the checkpoint's, and the warm-up and Algorithm 1 train it on as before.

Targets (from the issue): SR up by at least 3 points and SD down with DeepSim, MJE and the object error
no more than 5% worse.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from trainer.training.config import load_config  # noqa: E402
from trainer.data.synth import generate  # noqa: E402
from trainer.evaluation.evaluate import evaluate_checkpoint, format_table, write_json  # noqa: E402
from trainer.hand import load_hand  # noqa: E402
from trainer.pictures.plots import plot_sd_histograms  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.training.train import train  # noqa: E402
from benchmarks.refinement import VARIANT_NAMES  # noqa: E402
from benchmarks.refinement.experiment import pooled_mcnemar  # noqa: E402


BASELINE, DEEPSIM = "w/o DeepSim", "with DeepSim (MLP+S)"
HELDOUT_SEED_OFFSET = 1000  # the held-out test set's seed, from the data set's: other scenes, same generator
# The [train] settings the base stage uses (besides all of [data] and [model]); the rest concern the later stages
BASE_STAGE_KEYS = ("seed", "batch_size", "lr", "jitter", "grad_clip", "lambda_h", "lambda_o1", "lambda_o2",
                   "lambda_d", "lambda_uvd", "lambda_heatmap")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="out/bench/synth")
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--num", type=int, default=1000)
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--views", default="any", help="the synthetic data's object orientations: any or upright "
                                                  "(trainer.data.synth's module docstring)")
    ap.add_argument("--base-steps", type=int, default=1500)
    ap.add_argument("--warmup-steps", type=int, default=150)
    ap.add_argument("--joint-steps", type=int, default=150)
    ap.add_argument("--ik-steps", type=int, default=None, help="IK pretraining steps (default: the config's)")
    ap.add_argument("--lambda-s", type=float, default=None, help="stability loss weight (default: the config's)")
    ap.add_argument("--joint-lr", type=float, default=None, help="joint-stage learning rate (default: the config's)")
    ap.add_argument("--stability-grad-to", choices=("hand_and_object", "object"), default=None,
                    help="where the stability loss's gradient goes (default: the config's)")
    ap.add_argument("--test-num", type=int, default=1000,
                    help="evaluate on a held-out test set of this many samples (seed --seed + "
                         f"{HELDOUT_SEED_OFFSET}, every ground-truth-stable sample a test grasp: 562 of the "
                         "default 1000) instead of the data set's test split (137 grasps at the defaults); "
                         "0: the test split")
    ap.add_argument("--test-data", default=None, help="where the held-out test set goes (default: DATA-heldout)")
    ap.add_argument("--reuse-runs", action="store_true",
                    help="keep a refinement whose checkpoint in --out finished with the same configuration "
                         "(re-evaluate it, on a new test set for example, without training it again)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                    help="a further configuration override for every run (repeatable), e.g. "
                         "train.lambda_contact=100")
    ap.add_argument("--deepsim-init", default=None, metavar="default|FILE",
                    help="start the with-DeepSim arm's DeepSim from this bank-trained surrogate (default: the "
                         "shipped one) instead of a random MLP+S")
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="seed of the data set and the base network")
    ap.add_argument("--refine-seeds", type=int, nargs="+", default=None,
                    help="seeds of the two refinements, compared one by one and on average "
                         "(default: --seed and --seed + 1)")
    args = ap.parse_args()
    global DEEPSIM
    bank = []
    if args.deepsim_init:
        from trainer.deepsim.surrogates import load_surrogate, surrogate_path

        path = surrogate_path(args.deepsim_init)
        if not path.is_file():
            ap.error(f"--deepsim-init: no surrogate {args.deepsim_init}")
        variant = load_surrogate(path).variant
        bank = [f"deepsim.variant={variant}", f"deepsim.init_checkpoint={path}"]
        DEEPSIM = f"with DeepSim ({VARIANT_NAMES.get(variant, variant)}, bank-trained)"
    seeds = args.refine_seeds or [args.seed, args.seed + 1]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    common = [f"data.root={args.data}", f"model.image_size={args.image_size}", f"train.seed={args.seed}",
              f"train.base_steps={args.base_steps}", "train.log_every=100", "train.checkpoint_every=0",
              f"pool.label_cache={out / 'labels.sqlite'}"] \
        + ([f"train.joint_lr={args.joint_lr}"] if args.joint_lr is not None else []) \
        + ([f"train.lambda_s={args.lambda_s}"] if args.lambda_s is not None else []) \
        + ([f"model.ik_steps={args.ik_steps}"] if args.ik_steps else []) \
        + ([f"train.stability_grad_to={args.stability_grad_to}"] if args.stability_grad_to else []) \
        + args.overrides
    log = lambda m: print(m, flush=True)  # noqa: E731
    hand, profile = load_hand(), get_profile("deepsimho-v1")
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        m = generate(Path(args.data), args.num, args.seed, args.image_size, pool, hand, profile, views=args.views)
        log(f"data: {args.num} samples, stable {m['stable_fraction']:.1%}, train {len(m['splits']['train'])}, "
            f"test {len(m['splits']['test'])} ({time.perf_counter() - t0:.0f} s since the start)")
        test_data = None
        if args.test_num:
            test_data = args.test_data or f"{str(args.data).rstrip('/')}-heldout"
            tm = generate(Path(test_data), args.test_num, args.seed + HELDOUT_SEED_OFFSET, args.image_size, pool,
                          hand, profile, test_fraction=1.0, views=args.views)
            log(f"held-out test set {test_data}: {args.test_num} samples, {len(tm['splits']['test'])} "
                f"ground-truth-stable test grasps ({time.perf_counter() - t0:.0f} s since the start)")
        base = load_config("synthetic-cpu", common + [f"out_dir={out / 'base'}", "train.warmup_steps=0",
                                                      "train.joint_steps=0", "train.use_deepsim=false"])
        done_steps = base_steps_done(out / "base" / "checkpoint.pt", base)
        if done_steps > args.base_steps:
            sys.exit(f"{out / 'base'} holds a base network of {done_steps} steps, more than --base-steps "
                     f"{args.base_steps}: use another --out")
        # The base stage's learning rate is constant: continuing a shorter base network equals training
        # this one from scratch.
        if done_steps < args.base_steps:
            train(base, resume=done_steps > 0, log_fn=log)
        log(f"base network: {args.base_steps} steps ({time.perf_counter() - t0:.0f} s since the start)")
        runs = {}
        for rs in seeds:
            for method, extra in ((BASELINE, ["train.use_deepsim=false", "train.warmup_steps=0"]),
                                  (DEEPSIM, ["train.use_deepsim=true", f"train.warmup_steps={args.warmup_steps}", *bank])):
                name = method if len(seeds) == 1 else f"{method}, seed {rs}"
                d = out / (("baseline" if method == BASELINE else "deepsim") + ("" if len(seeds) == 1 else f"-s{rs}"))
                d.mkdir(parents=True, exist_ok=True)
                cfg = load_config("synthetic-cpu", common + [f"out_dir={d}", f"train.joint_steps={args.joint_steps}",
                                                             f"train.seed={rs}", *extra])
                t1 = time.perf_counter()
                done = finished_run(d / "checkpoint.pt", cfg) if args.reuse_runs else None
                if done is None:
                    shutil.copy(out / "base" / "checkpoint.pt", d / "checkpoint.pt")
                    tr = train(cfg, resume=True, log_fn=log, pool=pool if cfg.train.use_deepsim else None)
                    history, clock = tr.state.history, tr.state.clock
                else:
                    log(f"{name}: reusing the finished run in {d}")
                    history, clock = done["history"], done["clock"]
                metrics, pred = evaluate_checkpoint(d / "checkpoint.pt", pool, data=test_data)
                waited = clock["waited_s"] / max(clock["wall_s"], 1e-9)
                runs[name] = {"method": method, "seed": rs, "metrics": metrics, "sd": pred["sim_displacement_m"],
                              "history": history, "seconds": time.perf_counter() - t1, "waited_fraction": waited}
                log(f"{name}: {time.perf_counter() - t1:.0f} s, waited for labels {waited:.1%}")

    table = {k: v["metrics"] for k, v in runs.items()}
    if len(seeds) > 1:  # the comparison that counts: the mean over refinement seeds
        for method in (BASELINE, DEEPSIM):
            rows = [v["metrics"] for v in runs.values() if v["method"] == method]
            table[f"{method}, mean of {len(seeds)}"] = {k: float(np.mean([r[k] for r in rows]))
                                                       for k in rows[0] if isinstance(rows[0][k], (int, float))}
    print()
    print(format_table(table))
    key = (lambda m: m) if len(seeds) == 1 else (lambda m: f"{m}, mean of {len(seeds)}")
    b, d = table[key(BASELINE)], table[key(DEEPSIM)]
    checks = {
        "SR up by >= 3 points": d["SR_pct"] - b["SR_pct"] >= 3.0,
        "SD down": d["SD_cm"] < b["SD_cm"],
        "MJE at most 5% worse": d["MJE_cm"] <= 1.05 * b["MJE_cm"],
        "SMCE at most 5% worse": d["SMCE_cm"] <= 1.05 * b["SMCE_cm"],
    }
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    print(f"\nSR {b['SR_pct']:.2f} -> {d['SR_pct']:.2f} ({d['SR_pct'] - b['SR_pct']:+.2f} points), "
          f"SD {b['SD_cm']:.2f} -> {d['SD_cm']:.2f} cm, DeepSim AE {d.get('AE_mm') or float('nan'):.2f} mm"
          + ("" if len(seeds) == 1 else f" (means over refinement seeds {seeds})"))
    if len(seeds) > 1:
        sr = {(v["method"], v["seed"]): v["metrics"]["SR_pct"] for v in runs.values()}
        gains = [sr[DEEPSIM, rs] - sr[BASELINE, rs] for rs in seeds]
        print("SR gain per seed: " + ", ".join(f"{g:+.2f}" for g in gains) + " points")
        # Paired: each seed's two arms score the same held-out grasps; McNemar's exact test pooled over the
        # seeds, and the bootstrap interval that resamples the grasps with their seeds together
        threshold_m = get_profile(cfg.pool.profile).stable_threshold_m
        by = {(v["method"], v["seed"]): np.asarray(v["sd"]) < threshold_m for v in runs.values()}
        pooled = pooled_mcnemar({rs: by[BASELINE, rs] for rs in seeds}, {rs: by[DEEPSIM, rs] for rs in seeds})
        pooled["n"] = int(len(by[BASELINE, seeds[0]]))
        print(f"paired, pooled over {len(seeds)} seeds x {pooled['n']} grasps: {pooled['gained']} gained / "
              f"{pooled['lost']} lost, McNemar p = {pooled['p_value']:.3g}, SR difference 95% "
              f"[{pooled['sr_diff_95'][0]:+.2f}, {pooled['sr_diff_95'][1]:+.2f}] points")
    # SD's mean is carried by its tail (an object that loses the hand falls ~20 cm in 0.2 s); the median is not
    med = {k: 100 * float(np.median(v["sd"])) for k, v in runs.items()}
    print("median SD: " + ", ".join(f"{k} {v:.2f} cm" for k, v in med.items()))
    for k, ok in checks.items():
        print(f"  {'met' if ok else 'NOT met'}: {k}")
    ds_waited = [v["waited_fraction"] for v in runs.values() if v["method"] == DEEPSIM]
    print(f"wall time {wall / 60:.1f} min on 2 cores (this process {cpu / 60:.1f} CPU min, workers not counted); "
          f"waited for labels {max(ds_waited):.1%} of the DeepSim runs' training (the largest)")
    write_json(out / "stability_gain.json", {"table": table, "checks": checks, "wall_s": wall,
                                             "median_sd_cm": med, "config": vars(args),
                                             **({"pooled": pooled} if len(seeds) > 1 else {})})
    (out / "stability_gain.md").write_text(markdown(table))
    first = {v["method"]: v for v in runs.values() if v["seed"] == seeds[0]}
    plot_runs(first, out / "stability_gain.png")
    plot_sd_histograms({m: np.concatenate([v["sd"] for v in runs.values() if v["method"] == m])
                        for m in (BASELINE, DEEPSIM)}, out / "stability_gain_sd.png")
    print(f"wrote {out / 'stability_gain.json'}, {out / 'stability_gain.md'}, {out / 'stability_gain.png'}")


def base_steps_done(path: Path, cfg) -> int:
    """Steps of the base network checkpointed at ``path`` (0 if none). Exits if a setting the base stage
    depends on (BASE_STAGE_KEYS) differs from ``cfg``'s: continuing it would not give the base network
    asked for. Settings of the later stages may differ (the refinements are what the runs compare)."""
    from trainer.training.checkpoint_io import load_checkpoint_file
    from trainer.training.config import checkpoint_config

    if not path.is_file():
        return 0
    d = load_checkpoint_file(path, map_location="cpu")
    have, want = checkpoint_config(d).to_dict(), cfg.to_dict()
    keys = [(sec, k) for sec in ("data", "model") for k in want[sec]] + [("train", k) for k in BASE_STAGE_KEYS]
    diff = [f"{sec}.{k}" for sec, k in keys if have[sec][k] != want[sec][k]]
    if diff:
        sys.exit(f"{path} was trained with other settings ({', '.join(diff)}): use another --out")
    return int(d["step"])


def finished_run(path: Path, cfg) -> dict | None:
    """The checkpoint's contents if it finished training with exactly ``cfg``, else None."""
    from trainer.training.checkpoint_io import load_checkpoint_file
    from trainer.training.config import checkpoint_config

    if not path.is_file():
        return None
    d = load_checkpoint_file(path, map_location="cpu")
    t = cfg.train
    same = checkpoint_config(d).to_dict() == cfg.to_dict()
    return d if same and d["step"] == t.base_steps + t.warmup_steps + t.joint_steps else None


def markdown(table: dict) -> str:
    keys = [("MJE_cm", "MJE (cm)"), ("SMCE_cm", "SMCE (cm)"), ("MCE_cm", "MCE (cm)"), ("CP_pct", "CP (%)"),
            ("PD_cm", "PD (cm)"), ("SD_cm", "SD (cm)"), ("SR_pct", "SR (%)"), ("AE_mm", "AE (mm)"), ("n", "n"),
            ("failed", "failed")]
    lines = ["| method | " + " | ".join(h for _, h in keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, r in table.items():
        cells = ["-" if r.get(k) is None else str(int(r[k])) if k in ("n", "failed") else f"{r[k]:.2f}"
                 for k, _ in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_runs(runs: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def smooth(y, k=15):  # running mean, for reading a trend through batch-to-batch noise
        y = np.asarray(y, dtype=float)
        return np.convolve(y, np.ones(k) / k, mode="valid") if len(y) >= k else y

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, r in runs.items():
        rows = [x for x in r["history"] if "hand" in x and x["stage"] == "joint"]
        if rows:  # both runs' joint stages from their first step, so the same base-network updates line up
            y = smooth([x["hand"] for x in rows])
            axes[0].plot(np.arange(len(y)), y, lw=1.5, label=name)
        sim = [x for x in r["history"] if "sim_sd_pred_cm" in x]
        if sim:
            y = smooth([x["sim_sd_pred_cm"] for x in sim])
            axes[1].plot(np.asarray([x["step"] for x in sim][: len(y)]) - sim[0]["step"], y, lw=1.5, label=name)
            joint = [i for i, x in enumerate(sim) if x["stage"] == "joint"]
            if joint:
                axes[1].axvline(joint[0], color="k", ls="--", lw=0.8, label="joint stage starts")
    axes[0].set_title("hand loss, joint stage (running mean of 15)")
    axes[0].set_xlabel("joint-stage step")
    axes[1].set_title("simulated SD of the predictions (cm, running mean of 15)", fontsize=10)
    axes[1].set_xlabel("DeepSim step (warm-up, then joint)")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
