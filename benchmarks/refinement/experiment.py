"""The refinement benchmark's comparison (benchmarks/refine_gain.py): grasp sets made once and
calibrated noise (:func:`prepare`), the shared DeepSim warm-ups (:func:`warm_up_states`), one arm's
training (:func:`run_arm`) and its row of the paper's table on the held-out inputs, per sample
(:func:`evaluate_arm`), McNemar's test and the paired bootstrap."""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from protocol import STATUS_OK, SimProfile

from trainer.training.batches import ObjectTable
from trainer.training.checkpoint_io import load_checkpoint_file
from trainer.deepsim.models import SD_CLAMP_M, DeepSimFeatures, approximation_error_m
from trainer.data.grasp_sets import GraspSet, make_grasps
from trainer.labels.configs import Config, simulate_configs
from trainer.deepsim.noise import Noise, calibrate, errors_cm
from benchmarks.refinement.refiner import RefineConfig, RefineRun, build_refine_run, joint, posed, refine, warm_up

# ------------------------------------------------------------------------------------------ evaluation


def held_out_inputs(grasps: GraspSet, hand, noise: Noise, seed: int) -> tuple[Config, Config]:
    """(ground truth, noisy input) of a held-out set: the noise fixed by ``seed``."""
    gt = Config.of_grasps(grasps, hand)
    return gt, noise.apply(gt, torch.Generator().manual_seed(seed))


def evaluate_configs(hand, table: ObjectTable, pred: Config, gt: Config, labels, profile: SimProfile,
                     deepsim=None, features: DeepSimFeatures | None = None, tag: str = "eval") -> dict:
    """The paper's table for configurations ``pred`` against ``gt`` (simulated with ``profile``), with the
    per-sample stable flags and SDs (``stable``, ``sd_m``) for paired comparisons."""
    from simworker.report import physics_metrics
    from simworker.results import results_to_arrays

    with torch.no_grad():
        out = hand(pred.rot, pred.betas, pred.trans)
    results = simulate_configs(labels, pred, table.assets(), hand.topology(), profile, tag, verts=out.verts)
    arrays = results_to_arrays(results, profile)
    m = physics_metrics(arrays, profile)
    m["MJE_cm"], m["SMCE_cm"] = errors_cm(hand, table, pred, gt)
    ok = arrays["status"] == STATUS_OK
    sd = np.where(ok, arrays["displacement"], np.where(arrays["status"] == "error", np.nan, profile.sd_cap_m))
    m["AE_mm"] = m["AE_aggregate_mm"] = None
    if deepsim is not None and ok.any():
        with torch.no_grad():
            f = features(out.verts, out.joints[:, 0], pred.obj_rot, pred.obj_trans, pred.obj_index)
            sd_hat = deepsim.predict_sd(f).numpy()
        sim = np.minimum(arrays["displacement"][ok], SD_CLAMP_M)
        m["AE_mm"] = 1e3 * approximation_error_m(sd_hat[ok], sim)  # per sample: what DeepSim is judged by
        # |mean predicted - mean simulated|: what the paper's 2.70 mm most likely is (docs/deepsim_learning.md)
        m["AE_aggregate_mm"] = 1e3 * abs(float(sd_hat[ok].mean()) - float(sim.mean()))
    return {**m, "stable": (arrays["stable"] & ok), "sd_m": sd}


def mcnemar(a: np.ndarray, b: np.ndarray) -> dict:
    """Exact McNemar test of paired binary outcomes (b against a): the discordant pairs' binomial."""
    from scipy.stats import binomtest

    gained, lost = int((~a & b).sum()), int((a & ~b).sum())
    p = binomtest(gained, gained + lost, 0.5).pvalue if gained + lost else 1.0
    return {"gained": gained, "lost": lost, "p_value": float(p)}


def bootstrap_sr_diff(a: np.ndarray, b: np.ndarray, n: int = 10000, seed: int = 0) -> list[float]:
    """95% interval (percentile bootstrap over samples, paired) of SR(b) - SR(a), in points."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (n, len(a)))
    d = 100 * (b[idx].mean(1) - a[idx].mean(1))
    return [float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))]


# DeepSim variants as the benchmarks' tables name them (trainer.training.config's deepsim.variant values)
VARIANT_NAMES = {"mlp_s": "MLP+S", "mlp_t": "MLP+T", "mlp_rt": "MLP+RT", "lstm_t": "LSTM+T", "point": "PointNet",
                 "summary": "summary MLP"}


def paired_cluster_bootstrap(base: dict, other: dict, n: int = 10000) -> list[float]:
    """95% interval of the SR difference over samples, every seed's pair of a sample kept together."""
    a = np.stack([base[s] for s in base]).astype(float)  # (seeds, N)
    b = np.stack([other[s] for s in base]).astype(float)
    idx = np.random.default_rng(0).integers(0, a.shape[1], (n, a.shape[1]))
    d = 100 * (b[:, idx].mean((0, 2)) - a[:, idx].mean((0, 2)))
    return [float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))]


def pooled_mcnemar(base: dict, other: dict) -> dict:
    """Two arms scored on the same samples with the same seeds (seed -> stable flags): McNemar's exact test
    pooled over the seeds and the cluster bootstrap's 95% interval of the SR difference."""
    seeds = sorted(base)
    a, b = {s: np.asarray(base[s], bool) for s in seeds}, {s: np.asarray(other[s], bool) for s in seeds}
    return {**mcnemar(np.concatenate(list(a.values())), np.concatenate(list(b.values()))),
            "sr_diff_95": paired_cluster_bootstrap(a, b), "seeds": len(seeds)}


def predictions_of(setup, noisy, gt, articulation: bool = False) -> dict:
    """A PREDICTIONS dict of configurations (trainer/evaluation/predictions.py), with the ground truth; with
    ``articulation``, the hand's too (trainer.evaluation.predictions.predictions_of_configs)."""
    from trainer.evaluation.predictions import predictions_of_configs

    return predictions_of_configs(setup.hand, setup.table.names, noisy, gt, articulation)


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


# ------------------------------------------------------------------------------------------ a whole comparison

# The paper's DexYCB base network (its Table 1): the error level the noise is calibrated to.
PAPER_MJE_CM = 1.12
PAPER_SMCE_CM = 1.7
HELDOUT_SEED_OFFSET = 1000  # the held-out grasps' generator seed, from the training grasps'
NOISE_SEED = 2000  # the held-out inputs' fixed noise


@dataclass(eq=False)
class Setup:
    """What every arm of a comparison shares: the grasps, the calibrated noise, the held-out inputs and
    the label sources (``labels``: the training profile's, ``eval_labels``: the evaluation profile's)."""

    hand: object
    table: ObjectTable
    train: GraspSet
    test: GraspSet  # ground-truth-stable held-out grasps
    noise: Noise
    calibration: dict
    labels: object
    train_profile: SimProfile
    eval_profile: SimProfile
    gt_test: Config
    noisy_test: Config
    labels_eval: object = None  # defaults to labels (the label cache keeps the profiles apart)
    noise_scale: float = 1.0

    def __post_init__(self):
        self.labels_eval = self.labels_eval or self.labels

    def scaled(self, k: float) -> "Setup":
        """The same comparison at ``k`` times the noise (the held-out inputs redrawn with it)."""
        noise = self.noise.scaled(k, k)
        gt, noisy = held_out_inputs(self.test, self.hand, noise, NOISE_SEED)
        return replace(self, noise=noise, gt_test=gt, noisy_test=noisy, noise_scale=self.noise_scale * k)


def prepare(out: Path, labels, train_num: int, test_num: int, seed: int, objects: list[str],
            train_profile: SimProfile, eval_profile: SimProfile, say=print, sdf_resolution: int = 48,
            targets: tuple[float, float] = (PAPER_MJE_CM, PAPER_SMCE_CM)) -> Setup:
    """Grasp sets (made once, then read from ``out``), the noise calibrated on the held-out set."""
    from trainer.hand import load_hand

    hand = load_hand("procedural")
    out.mkdir(parents=True, exist_ok=True)
    sets = {}
    for name, n, s_ in (("train", train_num, seed), ("test", test_num, seed + HELDOUT_SEED_OFFSET)):
        path = out / f"grasps-{name}-{n}-seed{s_}.npz"
        if not path.is_file():
            t0 = time.perf_counter()
            make_grasps(n, s_, objects, hand, labels, eval_profile).save(path)
            say(f"{name} grasps: {n} in {time.perf_counter() - t0:.0f} s")
        sets[name] = GraspSet.load(path)
    names = sorted(set(sets["train"].names) | set(sets["test"].names))
    for g in sets.values():  # one object index for both sets
        g.obj_index = np.array([names.index(g.names[i]) for i in g.obj_index])
        g.names = names
    test = sets["test"].subset(np.flatnonzero(sets["test"].gt_stable))
    table = ObjectTable(names, None, sdf_resolution)
    gt = Config.of_grasps(test, hand)
    noise, cal = calibrate(Noise(), hand, table, gt, *targets, NOISE_SEED)
    gt, noisy = held_out_inputs(test, hand, noise, NOISE_SEED)
    return Setup(hand, table, sets["train"], test, noise, cal, labels, train_profile, eval_profile, gt, noisy)


def warm_up_states(setup: Setup, rcs: list[RefineConfig], cache_dir: Path | None, say=print, ae_at: tuple = (),
                   ae_set: tuple | None = None) -> dict[str, tuple[dict, list]]:
    """Each variant's DeepSim after the warm-up (weights, optimiser, replay), shared by every arm and seed
    that uses it at this noise, cached in ``cache_dir``; with its AE on the held-out inputs (``ae_set``:
    configurations and their simulated SDs) after each number of labels in ``ae_at`` and at the end. The
    variants not cached yet warm up together, on one stream of labelled batches."""
    def cache(rc):
        init = "" if not rc.init_checkpoint else "-init" + hashlib.sha256(Path(rc.init_checkpoint).read_bytes()).hexdigest()[:10]
        return None if cache_dir is None else cache_dir / (f"warmup-{rc.variant}{init}-x{setup.noise_scale:g}-"
                                                           f"{rc.warmup_steps}x{rc.batch_size}.pt")

    out = {}
    for rc in rcs:
        if cache(rc) is not None and cache(rc).is_file():
            d = load_checkpoint_file(cache(rc))  # weights_only=True
            out[rc.variant] = (d["state"], d["ae_curve"])
    todo_rcs = [rc for rc in rcs if rc.variant not in out]
    if not todo_rcs:
        return out
    runs = [build_refine_run(replace(rc, seed=0), setup.hand, setup.table, setup.train, setup.noise, setup.labels,
                             setup.train_profile) for rc in todo_rcs]
    steps, per_step = todo_rcs[0].warmup_steps, 3 * todo_rcs[0].batch_size
    curves = {id(r): [] for r in runs}
    marks = {id(r): sorted(ae_at) for r in runs}

    def probe(step, run):
        seen = (step + 1) * per_step
        last = step == steps - 1  # the end of the warm-up is always measured
        todo = marks[id(run)]
        while ae_set is not None and ((todo and seen >= todo[0]) or last):
            if todo and seen >= todo[0]:
                todo.pop(0)
            last = False
            curves[id(run)].append({"labels": seen, "AE_mm": deepsim_ae_mm(run, *ae_set)})
            say(f"  {run.rc.variant}: AE on held-out inputs after {seen} labels: {curves[id(run)][-1]['AE_mm']:.2f} mm")

    t0 = time.perf_counter()
    warm_up(runs, steps, ae_probe=probe)
    say(f"  warm-up of {', '.join(r.rc.variant for r in runs)} at {setup.noise_scale:g}x noise: {steps} steps in "
        f"{time.perf_counter() - t0:.0f} s")
    for r in runs:
        state = {"deepsim": r.deepsim.state_dict(), "opt_sim": r.opt_sim.state_dict(),
                 "replay": None if r.replay is None else r.replay.state_dict()}
        if cache(r.rc) is not None:
            torch.save({"state": state, "ae_curve": curves[id(r)]}, cache(r.rc))
        out[r.rc.variant] = (state, curves[id(r)])
    return out


def deepsim_ae_mm(r: RefineRun, cfg: Config, sd_m: np.ndarray) -> float:
    """DeepSim's approximation error (mm) on configurations whose simulated SD is ``sd_m``."""
    with torch.no_grad():
        verts, root, _ = posed(r, cfg)
        sd_hat = r.deepsim.predict_sd(r.features(verts, root, cfg.obj_rot, cfg.obj_trans, cfg.obj_index)).numpy()
    return 1e3 * approximation_error_m(sd_hat, sd_m)


def run_arm(setup: Setup, rc: RefineConfig, warm: dict | None, say=print) -> RefineRun:
    """Train one arm (its joint stage, from the shared warm-up for the DeepSim arms)."""
    r = build_refine_run(rc, setup.hand, setup.table, setup.train, setup.noise, setup.labels, setup.train_profile)
    if warm is not None and rc.arm == "deepsim":
        r.deepsim.load_state_dict(warm["deepsim"])
        r.opt_sim.load_state_dict(warm["opt_sim"])
        if r.replay is not None and warm["replay"]:
            r.replay.load_state_dict(warm["replay"])
    t0 = time.perf_counter()
    if rc.arm == "distill":
        from benchmarks.refinement.distill import joint as distill_joint

        r.history = distill_joint(r, rc.warmup_steps, rc.joint_steps)
    else:
        r.history = joint(r, rc.warmup_steps, rc.joint_steps)
    r.seconds = time.perf_counter() - t0
    say(f"  {rc.arm} ({rc.variant}) seed {rc.seed} at {setup.noise_scale:g}x noise: {rc.joint_steps} steps in "
        f"{r.seconds:.0f} s")
    return r


def evaluate_arm(setup: Setup, r: RefineRun | None, tag: str) -> dict:
    """The table's row of an arm on the held-out inputs (``r`` None: the noisy inputs themselves)."""
    if r is None:
        pred = setup.noisy_test
    else:
        with torch.no_grad():
            pred = refine(r, setup.noisy_test).detach()
    deepsim = None if r is None or r.rc.arm != "deepsim" else r.deepsim
    return evaluate_configs(setup.hand, setup.table, pred, setup.gt_test, setup.labels_eval, setup.eval_profile,
                            deepsim, None if r is None else r.features, tag)


TABLE = [("MJE_cm", "MJE (cm)"), ("SMCE_cm", "SMCE (cm)"), ("CP_pct", "CP (%)"), ("PD_cm", "PD (cm)"),
         ("SD_cm", "SD (cm)"), ("SR_pct", "SR (%)"), ("AE_mm", "AE (mm)"), ("AE_aggregate_mm", "AE agg"), ("n", "n"),
         ("failed", "failed")]


def format_rows(rows: dict[str, dict]) -> str:
    head = f"{'':<34}" + "".join(f"{h:>10}" for _, h in TABLE)
    lines = [head, "-" * len(head)]
    for name, m in rows.items():
        cells = "".join(f"{'-':>10}" if m.get(k) is None else f"{m[k]:>10d}" if isinstance(m[k], int)
                        else f"{m[k]:>10.2f}" for k, _ in TABLE)
        lines.append(f"{name:<34}{cells}")
    return "\n".join(lines)


def two_arm_table(out: Path, labels, say=print, train_num: int = 300, test_num: int = 200, warmup_steps: int = 150,
                  joint_steps: int = 150, batch_size: int = 16, seed: int = 0) -> dict:
    """The refinement benchmark's main pair at a small budget (the demo's last step): the noisy inputs,
    w/o DeepSim and with DeepSim (MLP+S), one seed, and McNemar's test; returns the rows and the test."""
    from protocol import get_profile

    from trainer.data.synth import DEFAULT_OBJECTS

    setup = prepare(out, labels, train_num, test_num, seed, DEFAULT_OBJECTS, get_profile("deepsimho-v1-fast"),
                    get_profile("deepsimho-v1"), say)
    rc = RefineConfig(batch_size=batch_size, warmup_steps=warmup_steps, joint_steps=joint_steps, seed=seed)
    warm, _ = warm_up_states(setup, [rc], out, say)["mlp_s"]
    rows = {"noisy input": evaluate_arm(setup, None, "noisy")}
    for name, arm in (("w/o DeepSim", "none"), ("with DeepSim (MLP+S)", "deepsim")):
        rows[name] = evaluate_arm(setup, run_arm(setup, replace(rc, arm=arm), warm, say), name)
    test = mcnemar(rows["w/o DeepSim"]["stable"], rows["with DeepSim (MLP+S)"]["stable"])
    return {"rows": rows, "mcnemar": test, "calibration": setup.calibration}
