"""``trainer demo``: what the project does, on the embedded default, with one simulation pool.

:func:`run_refine_demo` (``trainer demo``, ``scripts/demo.sh``; about 3 minutes on 2 cores): synthetic grasps
stable in simulation, predictions of them at the paper's error level (the ground truth with noise
calibrated to the paper's DexYCB base network, standing in for an estimator's output), refined by ``trainer
refine`` with the default DeepSim surrogate; the paper's table before and after, and a sheet of pictures.

:func:`run_demo` (``trainer demo --train``) is the whole training pipeline:

1. generate the synthetic data set (procedural hand, procedural YCB-like objects), labelled by the pool
2. train the base network, warm DeepSim up, refine both with Algorithm 1
3. evaluate on the test split: the paper's table, printed and written as JSON
4. pictures: a contact sheet of the data, the training curves, the SD histogram of the test
   predictions, and renders of a stable and an unstable test prediction before and after simulation
5. the test predictions refined as ``trainer refine --surrogate default --moves object+root --budget 16``
   refines them (the default DeepSim surrogate screens the search's candidates, the simulator decides): SR
   before and after, simulations per sample; then what the full benchmarks found on held-out inputs at the
   paper's error level

The default budget takes about 15 minutes on a 2-core machine (17 with the install from scratch);
``--scale`` multiplies every step count and the data set size.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm


DEMO_GRASPS = 200  # synthetic grasps simulated; about 3 in 5 are stable, and those are the ground truth
DEMO_SEED = 7000  # the demo's grasps: none of the benchmarks' (their seeds are 0 and 1000)
DEMO_NOISE_SEED = 2000


def run_refine_demo(out: Path, pool, grasps: int = DEMO_GRASPS, budget: int = 16, seed: int = 0, log=print,
                    label_cache: str | None = None) -> dict:
    """The refinement demo (the module docstring): writes ``out``/predictions.npz, refined.npz (and its
    .csv and .json), metrics.json (the paper's table before and after) and refinement.png."""
    import torch

    from protocol import DEFAULT_PROFILE_NAME, get_profile
    from simworker.results import write_npz_atomic

    from .data.synth import DEFAULT_OBJECTS
    from .deepsim.noise import PAPER_LEVEL
    from .evaluation.evaluate import accuracy_metrics, evaluate_predictions, format_table, write_json
    from .hand import load_hand
    from .labels.cache import CachedLabeller, LabelCache
    from .data.grasp_sets import make_grasps
    from .labels.configs import Config
    from .evaluation.predictions import object_table, predictions_of_configs
    from .refine.options import SearchOptions
    from .refine.pictures import refinement_sheet
    from .refine.run import format_summary, refine_predictions, save_refined

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    since = lambda: f"{time.perf_counter() - t0:.0f} s"  # noqa: E731
    hand, profile = load_hand("procedural"), get_profile(DEFAULT_PROFILE_NAME)
    labels = CachedLabeller(pool, LabelCache(label_cache or out / "labels.sqlite"))
    log(f"[1/4] {grasps} synthetic grasps (the procedural hand, {len(DEFAULT_OBJECTS)} YCB-like objects), simulated "
        f"with {profile.name}")
    g = make_grasps(grasps, DEMO_SEED + seed, DEFAULT_OBJECTS, hand, labels, profile)
    gt_set = g.subset(np.flatnonzero(g.gt_stable))
    log(f"      {len(gt_set)} of {grasps} hold the object: they are the ground truth ({since()})")
    gt = Config.of_grasps(gt_set, hand)
    noisy = PAPER_LEVEL.apply(gt, torch.Generator().manual_seed(DEMO_NOISE_SEED + seed))
    pred = predictions_of_configs(hand, gt_set.names, noisy, gt, articulation=True)
    pred["data_kind"] = np.array("synthetic")
    table = object_table(pred, None)
    acc = accuracy_metrics(pred, table)
    write_npz_atomic(out / "predictions.npz", pred)
    log(f"[2/4] predictions of them: the ground truth with noise calibrated to the paper's DexYCB base network "
        f"(MJE {acc['MJE_cm']:.2f} cm, SMCE {acc['SMCE_cm']:.2f} cm here; the paper's 1.12 and 1.70), standing in for "
        f"an estimator's output: {out / 'predictions.npz'}")
    log(f"[3/4] trainer refine: DeepSim's gradient first, then {budget} simulations per sample screened by the "
        f"default surrogate")
    opts = SearchOptions(budget=budget, moves=DEMO_MOVES)
    result = refine_predictions(pred, labels, table, opts, surrogate="default")
    save_refined(result, out / "refined.npz")
    print(format_summary(result.summary))
    log(f"      the same from the command line: trainer refine {out / 'predictions.npz'} --out {out / 'refined.npz'} "
        f"--surrogate default --moves {DEMO_MOVES} --budget {budget} --local-workers 2 --pictures {out} ({since()})")
    log("[4/4] the paper's table before and after, simulated again")
    rows = {"predictions": evaluate_predictions(pred, labels), "refined": evaluate_predictions(result.predictions, labels)}
    write_json(out / "metrics.json", rows)
    print(format_table(rows))
    sheet = refinement_sheet(pred, result.predictions, result.report, table, out / "refinement.png", opts.score_profile)
    s = result.summary
    log(f"SR {s['SR_before_pct']:.1f}% -> {s['SR_after_pct']:.1f}% on these {s['n']} predictions ({s['gained']} made "
        f"stable, {s['lost']} made unstable); pictures: {sheet}")
    log(BENCHMARK_LINE)
    log(f"the whole training pipeline (synthetic images, a network trained with DeepSim by Algorithm 1, "
        f"evaluation): trainer demo --train, about 15 minutes on 2 cores ({since()} so far)")
    summary = {"seconds": round(time.perf_counter() - t0, 1), "grasps": grasps, "ground_truth": len(gt_set),
               "metrics": rows, "pictures": str(sheet) if sheet else None,
               "refine": {k: s[k] for k in ("n", "SR_before_pct", "SR_after_pct", "gained", "lost",
                                            "simulations_per_sample", "s_per_sample")}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def run_demo(out: Path, data: Path, pool, num: int = 240, image_size: int = 96, scale: float = 1.0,
             label_cache: str | None = None, seed: int = 0, log=print, refine_budget: int = 16) -> dict:
    """The demo's five steps (the module docstring); ``refine_budget``: simulations per sample of step 5
    (0 skips it)."""
    from protocol import DEFAULT_PROFILE_NAME, get_profile

    from .training.config import load_config
    from .data.sheet import contact_sheet
    from .data.synth import SyntheticDataset, generate
    from .training.device import torch_threads
    from .evaluation.evaluate import evaluate_checkpoint, format_table, write_json
    from .hand import load_hand
    from .pictures.plots import plot_history, plot_sd_histograms
    from .training.train import train

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    profile = get_profile(DEFAULT_PROFILE_NAME)
    n = max(24, int(num * scale))  # the floors keep a smoke run (tests: --scale 0.02) meaningful
    log(f"[1/5] synthetic data set: {n} samples in {data}")
    # while generating, the cores belong to the renderer and the workers
    with torch_threads(1), tqdm(total=n, unit="sample", desc="synth", leave=False, disable=None) as bar:
        manifest = generate(data, n, seed, image_size, pool, load_hand(), profile, progress=bar.update)
    log(f"      stable {manifest['stable_fraction']:.1%}, train {len(manifest['splits']['train'])}, "
        f"test {len(manifest['splits']['test'])} ({time.perf_counter() - t0:.0f} s)")
    steps = lambda k: max(2, int(k * scale))  # noqa: E731
    cfg = load_config("synthetic-cpu", [
        f"data.root={data}", f"out_dir={out / 'run'}", f"model.image_size={image_size}", f"train.seed={seed}",
        f"train.base_steps={steps(250)}", f"train.warmup_steps={steps(30)}", f"train.joint_steps={steps(60)}",
        f"model.ik_steps={max(50, int(500 * scale))}", "train.log_every=50", "train.checkpoint_every=100",
        f"pool.label_cache={label_cache or out / 'labels.sqlite'}"])
    log(f"[2/5] training: {cfg.train.base_steps} base, {cfg.train.warmup_steps} DeepSim warm-up, "
        f"{cfg.train.joint_steps} joint steps")
    tr = train(cfg, resume=True, log_fn=lambda m: log("      " + m), pool=pool)
    waited = tr.state.waited_fraction
    log(f"      done ({time.perf_counter() - t0:.0f} s); waited for labels {waited:.1%} of the training time")
    log("[3/5] evaluation on the test split")
    metrics, pred = evaluate_checkpoint(tr.checkpoint, pool, save_predictions=str(out / "predictions.npz"))
    table = {"ours (DeepSim, MLP+S)": metrics}
    write_json(out / "metrics.json", table)
    log("[4/5] pictures")
    threshold_m = profile.stable_threshold_m
    pictures = [out / "samples.png", *plot_history(tr.state.history, out),
                plot_sd_histograms({"test predictions": pred["sim_displacement_m"]}, out / "sd_histogram.png",
                                   threshold_m)]
    ds = SyntheticDataset(data, "test")
    contact_sheet([ds[i] for i in range(min(8, len(ds)))], str(out / "samples.png"))
    pictures += render_examples(out, pred, tr.run, threshold_m)
    print(format_table(table))
    refine = None
    if refine_budget > 0:
        log("[5/5] the test predictions refined through the simulator, the default DeepSim surrogate screening "
            "the candidates")
        refine = refine_demo(out, pool, refine_budget, log)
    summary = {"metrics": metrics, "seconds": round(time.perf_counter() - t0, 1), "waited_fraction": waited,
               "pictures": [str(p) for p in pictures], "samples": n, "refine": refine}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    log(f"wrote {out / 'metrics.json'} and {len(pictures)} pictures in {out} ({summary['seconds']:.0f} s in all)")
    return summary


# What the full benchmarks found (docs/refine_budget.md, docs/refine_gain.md), printed beside the demo's own
# small run so that a newcomer reads both: the demo's predictions are far from the paper's error level.
DEMO_MOVES = "object+root"  # the best setting of the budget curve at 16 simulations (docs/refine.md)
BENCHMARK_VERDICT = (
    "On the full benchmarks (held-out noisy grasps at the paper's error level, MJE 1.12 cm, SMCE 1.70 cm): "
    "trainer refine --surrogate default --moves object+root --budget 16 raises SR by {gain16}, and with "
    "--moves object+root+fingers by {gain64} (docs/refine.md); training DeepSim into a refiner's "
    "weights (Algorithm 1, MLP+S, 3 x 348 inputs) lost 3.07 points against the same refiner without it "
    "(p = 0.033, docs/refine_gain.md), and a refiner distilled from 3,000 searched grasps did not beat it either "
    "(-5.27 points, p = 1.4e-4; -2.30 with a squared distillation term); Algorithm 1 run to 16,000 steps with "
    "the bank-trained DeepSim frozen led by +6.90 points at 8,000 steps (p = 4.9e-5) only with MJE 18% worse, "
    "and with MJE held within 5% ended level (-0.19 points, p = 0.96; docs/refine_scale.md).")
BENCHMARK_GAIN_16 = "+45.9 points (25.9% to 71.7%) on 3 x 348 inputs, none lost"  # docs/refine.md, DeepSim first
BENCHMARK_GAIN_64 = "+47.1 points (to 73.0%, at 16), none lost"  # the same table: object+root+fingers, DeepSim first
BENCHMARK_LINE = ("the full benchmark (3 noise draws x 348 held-out grasps at the paper's error level, docs/refine.md): "
                  "trainer refine --surrogate default --moves object+root --budget 16 takes SR from 25.9% to 71.7%, "
                  "none made worse")


def refine_demo(out: Path, pool, budget: int, log=print) -> dict:
    """Step 5: ``out``/predictions.npz refined through ``pool`` with the default surrogate, written as
    ``out``/refined.npz (and .csv, .json); the summary."""
    from .labels.cache import CachedLabeller, LabelCache
    from .evaluation.predictions import load_predictions, object_table
    from .refine.options import SearchOptions
    from .refine.run import format_summary, refine_predictions, save_refined

    t0 = time.perf_counter()
    pred = load_predictions(out / "predictions.npz")
    labels = CachedLabeller(pool, LabelCache(out / "refine" / "labels.sqlite"))
    result = refine_predictions(pred, labels, object_table(pred, None), SearchOptions(budget=budget, moves=DEMO_MOVES),
                                surrogate="default")
    save_refined(result, out / "refined.npz")
    print(format_summary(result.summary))
    print(f"the same from the command line: trainer refine {out / 'predictions.npz'} --out {out / 'refined.npz'} "
          f"--surrogate default --moves {DEMO_MOVES} --budget {budget} --local-workers 2 "
          f"({time.perf_counter() - t0:.0f} s)")
    print(BENCHMARK_VERDICT.format(gain16=BENCHMARK_GAIN_16, gain64=BENCHMARK_GAIN_64))
    s = result.summary
    return {k: s[k] for k in ("n", "SR_before_pct", "SR_after_pct", "gained", "lost", "simulations_per_sample",
                              "s_per_sample")}


def render_examples(out: Path, pred: dict, run, threshold_m: float) -> list[Path]:
    """Before/after renders of one stable and one unstable test prediction (``run``: a factory.Run)."""
    from .pictures.render_sim import render_configuration

    sd = pred["sim_displacement_m"]
    paths = []
    for label, pick in (("stable", np.flatnonzero(sd < threshold_m)), ("unstable", np.flatnonzero(sd >= threshold_m))):
        if len(pick) == 0:
            continue
        i = int(pick[np.argmin(sd[pick])] if label == "stable" else pick[np.argmax(np.minimum(sd[pick], 0.2))])
        png = out / f"prediction_{label}.png"
        render_configuration(pred["hand_verts"][i], run.hand.faces.numpy(), run.hand.parts.numpy(),
                             run.table.model_of(pred["obj_name"][i]), pred["obj_rot"][i], pred["obj_trans"][i], png,
                             gif=out / f"prediction_{label}.gif")
        paths += [png, out / f"prediction_{label}.gif"]
    return paths
