"""The amortised method at scale: a search data set made through the service, and a refiner distilled
from it offline, against the same refiner trained on the accuracy losses alone.

    python benchmarks/refine_scale.py [--out out/refine_scale] [--docs docs] [--train-num 3000]
        [--sizes 300 1000 3000] [--seeds 0 1 2] [--steps 2000] [--search-budget 16]
        [--search-moves object+root+fingers] [--lambda-d 1] [--stage data|distill|all|alg1] [--quick]
        [--alg1-arms base frozen tuned held] [--alg1-marks 200 2000 4000] [--alg1-draws 8]
        [--stage alg1-select --val-num 300 --select-lambdas 0.25 0.5 1 --select-marks 2000 4000]
        [--select-arm tuned|frozen] [--alg1-arms ... frozen-held]

1. **The search data set.** ``--train-num`` training grasps of the synthetic generator (seed 0: the
   refinement benchmark's training grasps are its first 1,500), one noisy input each at the calibrated
   noise level (the noise of chunk c drawn from seed ``PAIR_NOISE_SEED + c``, apart from the held-out
   draws), searched by ``trainer refine`` (``--search-budget`` simulations per sample, both profiles,
   ``--search-moves``, the default surrogate screening): the cheapest setting of the budget curve that keeps
   most of its gain (docs/refine_budget_table.md). Kept in chunks of 250 pairs (noisy input -> searched
   answer, SD and stable side before and after, simulations spent): a stopped run resumes at the first
   missing chunk, and the label cache answers what a cut-short chunk had simulated.
2. **Distillation, offline.** The refinement benchmark's refiner (benchmarks/refinement/refiner.py), trained
   without the simulator for ``--steps`` steps on the first S pairs' noisy inputs (fixed: their near-field
   distances, the refiner's costly input, are computed once): the accuracy losses against the ground truth
   and, for the distilled arm, ``--lambda-d`` times the same losses against the targets (the searched
   answer where the search left the input stable, the input itself where it did not). The w/o DeepSim arm
   is the same run without that term (same inputs, batches, seeds). Learning curve over S in ``--sizes``.
   The diagnosis (``--alone-sizes``, the largest S by default): the refiner trained on the pairs whose search
   ended stable only, toward the searched answer alone, without the ground truth's losses: whether it
   learns the search's corrections at all; and the distillation term in squared distances (divided by 1 cm),
   which, unlike distances, do not hold the refiner at the input where the target is the input.
3. **Evaluation.** Every refiner on the refinement benchmark's 348 held-out inputs (ground-truth-stable
   grasps of seed 1000, the noise of seed 2000), simulated with deepsimho-v1 through the label cache; per S,
   McNemar's exact test of the distilled arm against w/o DeepSim per seed and pooled over seeds, and the
   bootstrap interval that keeps a sample's seeds together.

4. **Algorithm 1 at scale** (``--stage alg1``, apart from ``all``: hours on 2 cores). The refinement
   benchmark's refiner trained on the ``--train-num`` training grasps for ``max(--alg1-marks)`` steps of
   ``--batch-size``, evaluated (and its state kept, so that a longer run resumes) at every mark. Its noisy
   inputs come from a pool of ``--alg1-draws`` draws per grasp at the calibrated noise (draw k from seed
   ``ALG1_NOISE_SEED + k``), the near-field distances it reads computed once: computed per step they cost
   0.5 s a batch, ten times the rest of a step. Arms (same seeds, same batches): ``base``, the accuracy
   losses alone (w/o DeepSim); ``frozen``, plus the stability term of the bank-trained DeepSim (the default
   surrogate, trainer/deepsim/surrogates/default.pt) held fixed, masked to the grasps whose ground truth is
   stable, with no simulation (the loss any network can take through ``trainer.deepsim.Stability``);
   ``tuned``, Algorithm 1's joint stage from the same DeepSim: the three label groups of every batch
   simulated with the training profile, DeepSim fine-tuned on them online (with replay), the paper's
   mask; ``held`` (``--alg1-arms held``), the fine-tuned arm at the weight ``--stage alg1-select`` chose, and
   ``frozen-held`` the frozen arm at the weight ``--stage alg1-select --select-arm frozen`` chose.
   Merged into the JSON files below (names ``<arm> (<steps> steps)``, ``pooled`` against ``base`` at the same
   steps; a mark not run again keeps its entry), its table in ``refine_scale_alg1_table.md``; every mark's row
   with its per-input outcomes also in ``--docs``/refine_scale_alg1_rows.jsonl (about 2.6 KB a row, committed:
   what a lost ``out`` cannot take back), read back from there.
   What it costs on 2 cores: the 3,000 training grasps 19 minutes (``--grasps-from`` reuses another run's),
   the pool 5 minutes (``out``/alg1-inputs-3000x8.pt, 209 MB); a step 0.024 s (base), 0.065 s (frozen), 0.5 s
   (tuned and held: 64 fresh simulations of the fast profile a step, the ground truth's from the label
   cache), so 16,000 steps take 6 minutes, 17 minutes and 2.2 hours a seed; an evaluation (348 inputs through
   the exact profile) about 10 s. A mark's state (``out``/alg1-<arm>-<seed>-<steps>.pt: refiner, DeepSim,
   both optimisers, the fine-tuned arms' replay buffer) is 19 MB (50 MB with the replay); a stopped run
   resumes from its last.
5. **The held arms' weights** (``--stage alg1-select [--select-arm frozen]``): the fine-tuned (or frozen) arm
   at every ``--select-lambdas`` and
   w/o DeepSim, trained on the training grasps but the last ``--val-num`` (300) and evaluated at
   ``--select-marks`` on the ground-truth-stable ones of those (one noise draw, seed ALG1_VAL_NOISE_SEED),
   never on the held-out inputs; the weight whose MJE and SMCE stay within 5% of w/o DeepSim's at every
   mark, with the best SR at the last, is the held arm's (``refine_scale_select.json``, its table
   ``refine_scale_select_table.md``; the frozen arm's ``refine_scale_select_frozen.json``); the held arm then
   trains on all the training grasps, on the other
   arms' batches. Under Adam only the ratio of the stability weight to the accuracy
   weights moves the refiner (the loss's scale cancels in Adam's step, up to its epsilon and the gradient
   clip), so the accuracy weights are not searched separately. A weight that misses at a mark (the mean over
   the seeds that have run there) cannot be chosen, so it is not run on to the later marks; with ``--docs``
   each row is added to ``--docs``/refine_scale_select[_frozen].json as it comes, so a reset of ``out`` loses
   no mark (its states, in ``out``, are lost: a weight starts again from step 0). The weights tried before
   and decided keep their rows in the report. 33 minutes a weight at 4,000 steps (the frozen arm: 9 minutes
   a weight at 8,000).

Writes ``refine_scale.json`` (arm name -> ``SR_pct``, ``MJE_cm``, ``SMCE_cm`` and, for every arm but the
baselines, ``pooled`` against the w/o DeepSim arm of the same size: ``p_value``, ``gained``, ``lost``),
``refine_scale_runs.json`` (every figure: the data set's statistics, per seed rows, timings) and
``refine_scale_table.md`` to ``--out`` (and ``--docs``).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import STATUS_OK, get_profile  # noqa: E402
from trainer.training.checkpoint_io import save_checkpoint_file  # noqa: E402
from trainer.training.batches import ObjectTable  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.hand import load_hand  # noqa: E402
from trainer.hand.lbs import axis_angle_to_matrix  # noqa: E402
from trainer.data import grasp_sets as gsets  # noqa: E402
from trainer.labels import configs as rc  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.deepsim.noise import Noise, calibrate  # noqa: E402
from trainer.refine import SearchOptions, refine_predictions  # noqa: E402
from benchmarks.refinement import experiment as rx  # noqa: E402
from benchmarks.refinement.refiner import RefineConfig, build_refine_run, refiner_inputs  # noqa: E402

CHUNK = 250  # pairs per chunk file
PAIR_NOISE_SEED = 30_000  # chunk c's noisy inputs: torch.Generator seed PAIR_NOISE_SEED + c
BASELINE, DISTILL = "w/o DeepSim", "distilled refiner"
ALONE = "distilled refiner, targets alone"  # the diagnosis: the searched answers alone, without the ground truth
SQUARED = "distilled refiner, squared"  # the distillation term as squared distances: no pull at its start
ARMS = (BASELINE, DISTILL, ALONE, SQUARED)
CM = 0.01  # the squared term's unit: a squared distance per centimetre, so that at 1 cm it equals the distance


def say(m: str) -> None:
    print(m, flush=True)


def fail(m: str) -> None:
    """A wrong argument found after the parser: one line, exit 2."""
    print(f"refine_scale: {m}", file=sys.stderr)
    raise SystemExit(2)


# ------------------------------------------------------------------------------------------ the grasps and noise


def setup_of(out: Path, labels, train_num: int, quick: bool) -> rx.Setup:
    """The training grasps (seed 0), the refinement benchmark's held-out grasps and noise, its held-out
    inputs. The noise is read from ``out``/noise.json if there (the refinement benchmark's calibration),
    else calibrated here once."""
    hand = load_hand("procedural")
    objects = DEFAULT_OBJECTS[:4] if quick else DEFAULT_OBJECTS
    test_num = 24 if quick else 600
    sets = {}
    for name, n, seed in (("train", train_num, 0), ("test", test_num, rx.HELDOUT_SEED_OFFSET)):
        path = out / f"grasps-{name}-{n}-seed{seed}.npz"
        if not path.is_file():
            t0 = time.perf_counter()
            gsets.make_grasps(n, seed, objects, hand, labels, get_profile("deepsimho-v1")).save(path)
            say(f"{name} grasps: {n} in {time.perf_counter() - t0:.0f} s")
        sets[name] = gsets.GraspSet.load(path)
    names = sorted(set(sets["train"].names) | set(sets["test"].names))
    for g in sets.values():
        g.obj_index = np.array([names.index(g.names[i]) for i in g.obj_index])
        g.names = names
    table = ObjectTable(names, None, 24 if quick else 48)
    test = sets["test"].subset(np.flatnonzero(sets["test"].gt_stable))
    noise_path = out / "noise.json"
    if noise_path.is_file():
        noise, cal = Noise(**json.loads(noise_path.read_text())), None
    else:
        noise, cal = calibrate(Noise(), hand, table, rc.Config.of_grasps(test, hand), rx.PAPER_MJE_CM, rx.PAPER_SMCE_CM,
                               rx.NOISE_SEED)
        noise_path.write_text(json.dumps(noise.to_dict()))
    gt, noisy = rx.held_out_inputs(test, hand, noise, rx.NOISE_SEED)
    return rx.Setup(hand, table, sets["train"], test, noise, cal, labels, get_profile("deepsimho-v1-fast"),
                    get_profile("deepsimho-v1"), gt, noisy)


# ------------------------------------------------------------------------------------------ 1. the search data set


def config_arrays(c: rc.Config, prefix: str) -> dict[str, np.ndarray]:
    return {f"{prefix}_{k}": getattr(c, k).numpy() for k in ("rot", "betas", "trans", "obj_rot", "obj_trans", "obj_index")}


def config_of(d, prefix: str, idx=slice(None)) -> rc.Config:
    t = lambda k: torch.tensor(np.asarray(d[f"{prefix}_{k}"])[idx])  # noqa: E731  (a copy)
    return rc.Config(t("rot").float(), t("betas").float(), t("trans").float(), t("obj_rot").float(),
                     t("obj_trans").float(), t("obj_index").long())


def search_chunk(setup: rx.Setup, labels, c: int, opts: SearchOptions, surrogate) -> dict[str, np.ndarray]:
    """Chunk ``c``'s pairs: its grasps' noisy inputs, searched."""
    idx = np.arange(c * CHUNK, min((c + 1) * CHUNK, len(setup.train)))
    gt = rc.Config.of_grasps(setup.train, setup.hand, idx)
    noisy = setup.noise.apply(gt, torch.Generator().manual_seed(PAIR_NOISE_SEED + c))
    t0 = time.perf_counter()
    res = refine_predictions(rx.predictions_of(setup, noisy, gt, articulation=True), labels, setup.table, replace(opts, seed=c),
                             surrogate=surrogate)
    p, rep = res.predictions, res.report
    answer = rc.Config(axis_angle_to_matrix(torch.as_tensor(p["hand_pose"], dtype=torch.float32)), noisy.betas,
                       torch.as_tensor(p["hand_trans"], dtype=torch.float32),
                       torch.as_tensor(p["obj_rot"], dtype=torch.float32),
                       torch.as_tensor(p["obj_trans"], dtype=torch.float32), noisy.obj_index)
    with torch.no_grad():  # the answer's parameters must give the answer's mesh: the hand model round trip
        err_m = float(np.abs(setup.hand(answer.rot, answer.betas, answer.trans).verts.numpy() - p["hand_verts"]).max())
    return {"grasp": idx, **config_arrays(noisy, "noisy"), **config_arrays(answer, "answer"),
            "sd_before_m": rep["sd_before_m"], "stable_before": rep["stable_before"],
            "sd_after_m": rep["sd_after_m"], "stable_after": rep["stable_after"],
            "simulations": rep["simulations"], "gt_stable": setup.train.gt_stable[idx],
            "wall_s": np.array(time.perf_counter() - t0), "mesh_roundtrip_m": np.array(err_m)}


def search_data(out: Path, setup: rx.Setup, labels, opts: SearchOptions, surrogate) -> dict[str, np.ndarray]:
    """Every chunk (made where missing), concatenated; prints each chunk as it finishes."""
    from simworker.results import write_npz_atomic

    chunks = []
    for c in range(-(-len(setup.train) // CHUNK)):
        path = out / f"pairs-{opts.moves}-{opts.budget}-{c:03d}.npz"
        if not path.is_file():
            d = search_chunk(setup, labels, c, opts, surrogate)
            write_npz_atomic(path, d)
            say(f"  pairs chunk {c}: {len(d['grasp'])} inputs, SR {100 * d['stable_before'].mean():.1f} -> "
                f"{100 * d['stable_after'].mean():.1f}%, {d['simulations'].mean():.1f} sims and "
                f"{float(d['wall_s']) / len(d['grasp']):.3f} s per sample; mesh round trip {1e6 * float(d['mesh_roundtrip_m']):.1f} um")
        with np.load(path) as f:
            chunks.append({k: f[k] for k in f.files})
    keys = [k for k in chunks[0] if chunks[0][k].ndim]
    data = {k: np.concatenate([ch[k] for ch in chunks]) for k in keys}
    data["wall_s"] = np.array(sum(float(ch["wall_s"]) for ch in chunks))
    return data


def data_stats(data: dict) -> dict:
    n = len(data["grasp"])
    made = data["stable_after"] & ~data["stable_before"]
    return {"pairs": n, "SR_before_pct": 100 * float(data["stable_before"].mean()),
            "SR_after_pct": 100 * float(data["stable_after"].mean()), "made_stable": int(made.sum()),
            "lost": int((data["stable_before"] & ~data["stable_after"]).sum()),
            "SD_before_cm": 100 * float(np.nanmean(data["sd_before_m"])), "SD_after_cm": 100 * float(np.nanmean(data["sd_after_m"])),
            "sims_per_sample": float(data["simulations"].mean()), "s_per_sample": float(data["wall_s"]) / n,
            "gt_stable_pct": 100 * float(data["gt_stable"].mean())}


# ------------------------------------------------------------------------------------------ 2. distillation


def distill_targets(data: dict, size: int) -> tuple[rc.Config, rc.Config]:
    """(noisy inputs, targets) of the first ``size`` pairs: the searched answer where the search left the
    input stable (scored by the exact profile), the input itself where it did not."""
    noisy = config_of(data, "noisy", slice(0, size))
    target = config_of(data, "answer", slice(0, size))
    keep = torch.from_numpy(~np.asarray(data["stable_after"][:size], bool))
    for f in ("rot", "trans", "obj_rot", "obj_trans"):
        getattr(target, f)[keep] = getattr(noisy, f)[keep]
    return noisy, target


@dataclass
class PairSet:
    """The pairs as the refiner trains on them: noisy inputs with what it reads of them (root joint,
    near-field distances: the costly part, computed once), the ground truth's and the targets' keypoints
    and meshes (computed once, so a step poses only its prediction)."""

    noisy: rc.Config
    root: torch.Tensor
    dist: torch.Tensor
    gt: rc.Config
    gt_joints: torch.Tensor
    gt_verts: torch.Tensor
    target: rc.Config
    target_joints: torch.Tensor
    target_verts: torch.Tensor
    searched: np.ndarray  # the pairs whose target is the searched answer (the search ended stable)


def pair_set(setup: rx.Setup, data: dict, size: int, r) -> PairSet:
    noisy, target = distill_targets(data, size)
    gt = rc.Config.of_grasps(setup.train, setup.hand, np.asarray(data["grasp"][:size]))
    parts = []  # in chunks: the near-field distances of thousands of inputs at once do not fit in memory
    for i in torch.arange(size).split(100):
        root, dist = refiner_inputs(r, noisy.select(i))
        with torch.no_grad():
            g, t = gt.select(i), target.select(i)
            g, t = setup.hand(g.rot, g.betas, g.trans), setup.hand(t.rot, t.betas, t.trans)
        parts.append((root, dist, g.joints, g.verts, t.joints, t.verts))
    root, dist, gj, gv, tj, tv = (torch.cat(x) for x in zip(*parts))
    return PairSet(noisy, root, dist, gt, gj, gv, target, tj, tv, np.asarray(data["stable_after"][:size], bool))


def accuracy_to(r, pred: rc.Config, joints, verts, pj, pv, ref: rc.Config, squared: bool = False) -> torch.Tensor:
    """The refinement benchmark's accuracy losses (benchmarks/refinement/refiner.py ``accuracy``) of a
    prediction (posed: ``pj``, ``pv``) against a reference whose keypoints and mesh are known; ``squared``:
    each distance squared and divided by 1 cm (smooth where the prediction is the reference)."""
    from trainer.training.losses import mean_distance, symmetric_corner_error

    o2 = symmetric_corner_error(r.table.corners[ref.obj_index], pred.obj_rot, pred.obj_trans, ref.obj_rot,
                                ref.obj_trans, r.table.symmetries[ref.obj_index])
    if squared:
        sq = lambda a, b: ((a - b).square().sum(-1)).mean() / CM  # noqa: E731
        return r.rc.lambda_h * (sq(pj, joints) + sq(pv, verts)) + r.rc.lambda_o2 * o2.square().mean() / CM
    hand = mean_distance(pj, joints) + mean_distance(pv, verts)
    return r.rc.lambda_h * hand + r.rc.lambda_o2 * o2.mean()


def build_refiner(setup: rx.Setup, seed: int, quick: bool):
    hidden = [64, 64, 64, 32, 16, 8] if quick else [1024, 1024, 1024, 512, 256, 128]  # DeepSim's: built, unused
    cfg = RefineConfig(arm="none", seed=seed, warmup_steps=0, deepsim_hidden=hidden,
                       sdf_resolution=24 if quick else 48, probe_every=0)
    return build_refine_run(cfg, setup.hand, setup.table, setup.train, setup.noise, None, setup.train_profile)


def train_refiner(setup: rx.Setup, pairs: PairSet, size: int, seed: int, steps: int, batch: int, lambda_d: float,
                  arm: str, quick: bool):
    """One refiner of ``arm`` trained offline on the first ``size`` pairs: each step a batch of their noisy
    inputs, the accuracy losses against the ground truth, and (every arm but the baseline) ``lambda_d``
    times the same losses against the targets. No simulation. ALONE: only the pairs whose search ended
    stable, toward the searched answer, without the ground truth: can the refiner learn the search's
    corrections at all? SQUARED: the distillation term in squared distances, which do not hold the refiner
    at the input where the target is the input."""
    distill, gt_weight, squared = arm != BASELINE, 0.0 if arm == ALONE else 1.0, arm == SQUARED
    r = build_refiner(setup, seed, quick)
    pool = np.flatnonzero(pairs.searched[:size]) if arm == ALONE else np.arange(size)
    t0 = time.perf_counter()
    history = []
    for step in range(steps):
        i = torch.from_numpy(np.random.default_rng([seed, step, 29]).choice(pool, min(batch, len(pool)), replace=False))
        pred = r.refiner(pairs.noisy.select(i), pairs.root[i], pairs.dist[i])
        out = setup.hand(pred.rot, pred.betas, pred.trans)
        loss = accuracy_to(r, pred, pairs.gt_joints[i], pairs.gt_verts[i], out.joints, out.verts, pairs.gt.select(i))
        row = {"step": step, "accuracy": loss.item()}
        loss = gt_weight * loss
        if distill:
            d = accuracy_to(r, pred, pairs.target_joints[i], pairs.target_verts[i], out.joints, out.verts,
                            pairs.target.select(i), squared)
            loss = loss + lambda_d * d
            row["distill"] = d.item()
        r.opt_ref.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(r.refiner.parameters(), r.rc.grad_clip)
        r.opt_ref.step()
        history.append(row)
    r.seconds = time.perf_counter() - t0
    r.history = history
    return r


def evaluate(setup: rx.Setup, r, inputs: tuple, tag: str, noisy: rc.Config | None = None,
             gt: rc.Config | None = None) -> dict:
    """The refiner's row on the held-out inputs, or on ``noisy`` against ``gt`` (``inputs``: what it reads of
    them, computed once)."""
    from benchmarks.refinement.refiner import refine

    noisy, gt = (setup.noisy_test, setup.gt_test) if noisy is None else (noisy, gt)
    t0 = time.perf_counter()
    with torch.no_grad():
        pred = refine(r, noisy, inputs).detach()
    forward = (time.perf_counter() - t0) / len(gt.obj_index)
    m = rx.evaluate_configs(setup.hand, setup.table, pred, gt, setup.labels_eval, setup.eval_profile, tag=tag)
    m["forward_s_per_sample"] = forward  # without the near-field distances (about 40 ms a sample on one core)
    return m


# ------------------------------------------------------------------------------------------ 4. Algorithm 1 at scale

ALG1_NOISE_SEED = 40_000  # draw k of the training inputs' pool: torch.Generator seed ALG1_NOISE_SEED + k
ALG1_VAL_NOISE_SEED = 50_000  # the validation split's inputs (one draw per grasp): torch.Generator seed
ALG1_ARMS = {"base": "w/o DeepSim, Algorithm 1's batches", "frozen": "Algorithm 1, bank DeepSim frozen",
             "frozen-held": "Algorithm 1, bank DeepSim frozen, accuracy held",
             "tuned": "Algorithm 1, bank DeepSim fine-tuned",
             "held": "Algorithm 1, bank DeepSim fine-tuned, accuracy held"}
HELD = {"held": "tuned", "frozen-held": "frozen"}  # an accuracy-held arm -> the arm it trains as, at the chosen weight
ACCURACY_TOLERANCE = 0.05  # the held arms: MJE and SMCE at most 5% above w/o DeepSim's (on the validation split)
ALG1_ROWS = "refine_scale_alg1_rows.jsonl"  # every mark's row (with its per-input outcomes), kept in --docs
SELECT = {"tuned": "refine_scale_select.json",  # the validation split's runs and the weight they chose, per arm
          "frozen": "refine_scale_select_frozen.json"}


def alg1_id(arm: str, lambda_s: float) -> str:
    """A run's arm as its rows and kept states name it: the kind, and the stability weight where not 1
    (the held arms: the weight the validation split chose, recorded in their rows)."""
    return arm if arm == "base" or arm in HELD or lambda_s == 1.0 else f"{arm}@{lambda_s:g}"


def alg1_label(aid: str) -> str:
    kind, _, lam = aid.partition("@")
    return ALG1_ARMS[kind] + (f", lambda_s {lam}" if lam else "")


def alg1_kind(aid: str, held_lambdas: dict) -> tuple[str, float]:
    """The arm as trained (base, frozen or tuned) and its stability weight (``held_lambdas``: the held arms'
    chosen weights, checked by ``alg1_stage``)."""
    kind, _, lam = aid.partition("@")
    if kind in HELD:
        return HELD[kind], held_lambdas[kind]
    return kind, float(lam) if lam else 1.0


@dataclass
class InputPool:
    """Noisy inputs of the training grasps (``draws`` per grasp) and what the refiner reads of them."""

    grasp: np.ndarray  # (N,) the training grasp of each input
    noisy: rc.Config
    root: torch.Tensor
    dist: torch.Tensor


def input_pool(out: Path, setup: rx.Setup, r, draws: int) -> InputPool:
    """The pool (made once, kept in ``out``): draw k of every grasp's noise from seed ALG1_NOISE_SEED + k."""
    path = out / f"alg1-inputs-{len(setup.train)}x{draws}.pt"
    if path.is_file():
        d = torch.load(path, weights_only=True)
        return InputPool(d["grasp"].numpy(), rc.Config(*d["noisy"]), d["root"], d["dist"])
    t0 = time.perf_counter()
    n = len(setup.train)
    gt = rc.Config.of_grasps(setup.train, setup.hand, np.arange(n))
    noisy, roots, dists = [], [], []
    for k in range(draws):
        c = setup.noise.apply(gt, torch.Generator().manual_seed(ALG1_NOISE_SEED + k))
        for i in torch.arange(n).split(100):  # in chunks: thousands at once do not fit in memory
            root, dist = refiner_inputs(r, c.select(i))
            noisy.append(c.select(i)), roots.append(root), dists.append(dist)
    pool = InputPool(np.tile(np.arange(n), draws), rc.Config.cat(noisy), torch.cat(roots), torch.cat(dists))
    fields = [getattr(pool.noisy, f) for f in ("rot", "betas", "trans", "obj_rot", "obj_trans", "obj_index")]
    save_checkpoint_file({"grasp": torch.from_numpy(pool.grasp), "noisy": fields, "root": pool.root, "dist": pool.dist},
                         path)
    say(f"  the training inputs' pool: {n} grasps x {draws} draws in {time.perf_counter() - t0:.0f} s")
    return pool


def alg1_run(setup: rx.Setup, arm: str, seed: int, quick: bool, lambda_s: float, batch: int):
    """A refiner of ``arm`` (base, frozen, tuned) and (frozen, tuned) the bank-trained DeepSim it trains against."""
    from trainer.deepsim.surrogates import DEFAULT_NAME, surrogate_path

    hidden = [64, 64, 64, 32, 16, 8] if quick else [1024, 1024, 1024, 512, 256, 128]
    cfg = RefineConfig(arm="none" if arm == "base" else "deepsim", variant="point", seed=seed, warmup_steps=0,
                       joint_steps=0, batch_size=batch, lambda_s=lambda_s, deepsim_hidden=hidden,
                       init_checkpoint=None if arm == "base" else str(surrogate_path(DEFAULT_NAME)),
                       sdf_resolution=24 if quick else 48, probe_every=0, grad_norm_every=0)
    return build_refine_run(cfg, setup.hand, setup.table, setup.train, setup.noise, setup.labels, setup.train_profile)


def alg1_state(r) -> dict:
    return {"refiner": r.refiner.state_dict(), "opt_ref": r.opt_ref.state_dict(), "deepsim": r.deepsim.state_dict(),
            "opt_sim": r.opt_sim.state_dict(), "replay": None if r.replay is None else r.replay.state_dict(),
            "labels_used": r.labels_used, "labels_failed": r.labels_failed, "seconds": r.seconds}


def alg1_load(r, d: dict) -> None:
    r.refiner.load_state_dict(d["refiner"]), r.opt_ref.load_state_dict(d["opt_ref"])
    r.deepsim.load_state_dict(d["deepsim"]), r.opt_sim.load_state_dict(d["opt_sim"])
    if r.replay is not None and d["replay"]:
        r.replay.load_state_dict(d["replay"])
    r.labels_used, r.labels_failed, r.seconds = d["labels_used"], d.get("labels_failed", 0), d["seconds"]


def alg1_segment(setup: rx.Setup, pool: InputPool, r, arm: str, start: int, end: int,
                 allowed: np.ndarray | None = None) -> None:
    """Steps ``start`` to ``end`` of an arm (base, frozen, tuned); every batch drawn from (seed, step) alone, so
    the arms and a resumed run see the same batches (``allowed``: the pool positions it draws from, all by
    default). ``tuned``'s labels are in flight one step ahead (the benchmark's lookahead) and all are used
    before the segment ends."""
    from benchmarks.refinement.refiner import RefinerBatch, posed, refiner_update, request
    from trainer.training.algorithm import TrainState, deepsim_update
    from trainer.deepsim.stability import predicted_sd

    cfg, state, pipeline = r.rc, TrainState(), collections.deque()
    t0 = time.perf_counter()
    for step in range(start, end):
        j = np.random.default_rng([cfg.seed, step, 31]).choice(len(pool.grasp) if allowed is None else len(allowed),
                                                               cfg.batch_size, replace=False)
        j = torch.from_numpy(j if allowed is None else allowed[j])
        idx = pool.grasp[j.numpy()]
        b = RefinerBatch(idx, rc.Config.of_grasps(setup.train, setup.hand, idx), pool.noisy.select(j),
                         (pool.root[j], pool.dist[j]))
        if arm == "tuned":
            pipeline.append(request(r, step, "joint", b))
            while pipeline and (len(pipeline) > cfg.lookahead or step == end - 1):
                p = pipeline.popleft()
                p.wait(state.clock)
                r.labels_failed += sum(x.status != STATUS_OK for x in p.results)
                deepsim_update(r.learner, state, p)
                refiner_update(r, p.batch, p)
            continue
        ok = torch.from_numpy(np.asarray(setup.train.gt_stable[idx], bool))

        def stability(pred, ok=ok):  # the mask without a simulator: the grasps whose ground truth is stable
            if not ok.any():
                return None, {}
            verts, root, _ = posed(r, pred)
            sd = predicted_sd(r.deepsim, r.features, verts, root, pred.obj_rot, pred.obj_trans, pred.obj_index)
            return cfg.lambda_s * sd[ok].mean(), {}

        refiner_update(r, b, None, stability if arm == "frozen" else None)
    r.seconds += time.perf_counter() - t0


def append_row(path: Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(row, default=float) + "\n")


def keep_select_row(path: Path, row: dict) -> None:
    """``row`` added to the rows of the selection report at ``path`` (made if absent; its table and choice are
    rewritten when the selection ends)."""
    report = json.loads(path.read_text()) if path.is_file() else {"rows": []}
    key = (row["arm"], row["steps"], row["seed"])
    report["rows"] = [d for d in report.get("rows", []) if (d["arm"], d["steps"], d["seed"]) != key] + [row]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, default=float) + "\n")


def read_rows(*paths: Path) -> dict:
    """Rows by (arm, steps, seed) from jsonl files (the first file's row wins)."""
    runs = {}
    for path in reversed(paths):
        if path.is_file():
            for line in path.read_text().splitlines():
                d = json.loads(line)
                runs[d["arm"], d["steps"], d["seed"]] = d
    return runs


def alg1_train(setup: rx.Setup, pool: InputPool, out: Path, tag: str, todo: list, marks: list[int], runs: dict,
               rows_path: Path, evaluate_at, args, allowed: np.ndarray | None = None,
               held_lambdas: dict | None = None, gives_up=None, keep=None) -> None:
    """Every (arm id, seed) of ``todo`` trained to the last of ``marks`` without a row, resumed from its latest
    state kept as ``out``/<tag>-<arm>-<seed>-<steps>.pt at or before the first; at every mark without a row,
    ``evaluate_at(r, name)``'s row appended to ``rows_path`` and ``runs``. ``gives_up(aid, m)``, where given,
    stops an arm at the first mark with rows where it is true (not run on, nor resumed past it later); ``keep(row)``,
    where given, keeps each row also where a reset of ``out`` does not lose it (the committed ``--docs``)."""
    for aid, seed in todo:
        missing = [m for m in marks if (aid, m, seed) not in runs]
        stop = next((m for m in marks if m < missing[0] and gives_up is not None and gives_up(aid, m)), None)
        if stop is not None:
            say(f"  {alg1_label(aid):<38} seed {seed}: misses the accuracy at {stop} steps, not run on")
            continue
        kind, lam = alg1_kind(aid, held_lambdas or {})
        r = alg1_run(setup, kind, seed, args.quick, lam, args.batch_size)
        r.seconds, r.labels_failed, done = 0.0, 0, 0
        def state(m: int, aid=aid, seed=seed) -> Path:
            return out / f"{tag}-{aid}-{seed}-{m}.pt"

        # from the latest state kept at or before the first mark without a row, to the last mark without one
        # (a state kept beyond, by a run with other marks, is left as it is)
        kept = [m for m in marks if m <= missing[0] and state(m).is_file()]
        if kept:
            done = kept[-1]
            alg1_load(r, torch.load(state(done), weights_only=False))
        for m in [m for m in marks if done <= m <= missing[-1]]:
            if m > done:
                alg1_segment(setup, pool, r, kind, done, m, allowed)
                done = m
                save_checkpoint_file(alg1_state(r), state(m))
            if (aid, m, seed) in runs:
                continue
            e = evaluate_at(r, f"{tag}-{aid}-{seed}-{m}")
            row = {"arm": aid, "steps": m, "seed": seed, **{k: e[k] for k in (*KEYS, "n")}, "train_s": r.seconds,
                   "labels": r.labels_used, "labels_failed": r.labels_failed,
                   "lambda_s": 0.0 if kind == "base" else lam, "stable": e["stable"].tolist()}
            runs[aid, m, seed] = row
            append_row(rows_path, row)
            if keep is not None:
                keep(row)
            say(f"  {alg1_label(aid):<38} seed {seed} at {m:>6} steps: SR {e['SR_pct']:.1f}%, MJE {e['MJE_cm']:.3f}, "
                f"SMCE {e['SMCE_cm']:.3f} cm; {r.seconds:.0f} s, {r.labels_used} labels")
            if gives_up is not None and m < missing[-1] and gives_up(aid, m):
                say(f"  {alg1_label(aid):<38} seed {seed}: misses the accuracy at {m} steps, not run on")
                break


def alg1_inputs(args, out: Path, setup: rx.Setup) -> tuple[InputPool, object]:
    t0 = time.perf_counter()
    lead = build_refiner(setup, 0, args.quick)
    pool = input_pool(out, setup, lead, args.alg1_draws)
    say(f"the pool ({len(pool.grasp)} inputs): {time.perf_counter() - t0:.0f} s")
    return pool, lead


def held_lambda_of(out: Path, docs: str | None, arm: str) -> float | None:
    """The weight the validation split chose for ``arm`` (``out``'s selection, else the one kept in ``docs``)."""
    for path in [out / SELECT[arm]] + ([Path(docs) / SELECT[arm]] if docs else []):
        if path.is_file():
            return json.loads(path.read_text()).get("chosen_lambda_s")
    return None


def alg1_stage(args, out: Path, setup: rx.Setup) -> None:
    """Every (arm, seed) in ``--alg1-arms`` x ``--alg1-seeds`` trained to the last mark (resumed from its
    latest kept state), a row per mark in ``out``/alg1-runs.jsonl (and the rows kept in ``--docs``, read back
    from there when ``out`` has lost them); then the report, merged."""
    rows_path = out / "alg1-runs.jsonl"
    runs = read_rows(rows_path, *([Path(args.docs) / ALG1_ROWS] if args.docs else []))
    marks = sorted(args.alg1_marks)
    ids = [alg1_id(a, args.lambda_s) for a in args.alg1_arms]
    held = {a: held_lambda_of(out, args.docs, HELD[a]) for a in ids if a in HELD}
    for a, lam in held.items():
        if lam is None:
            extra = "" if HELD[a] == "tuned" else f" --select-arm {HELD[a]}"
            fail(f"--alg1-arms {a}: no weight chosen yet (run --stage alg1-select{extra} first)")
    todo = [(a, s) for a in ids for s in args.alg1_seeds if any((a, m, s) not in runs for m in marks)]
    if todo:
        pool, lead = alg1_inputs(args, out, setup)
        test_inputs = refiner_inputs(lead, setup.noisy_test)
        alg1_train(setup, pool, out, "alg1", todo, marks, runs, rows_path,
                   lambda r, tag: evaluate(setup, r, test_inputs, tag), args, held_lambdas=held,
                   keep=(lambda row: append_row(Path(args.docs) / ALG1_ROWS, row)) if args.docs else None)
    alg1_report(args, out, setup, runs)


# ---------------------------------------------------------------- 4b. the held arm's weight, on a validation split

def val_split(setup: rx.Setup, pool: InputPool, val_num: int) -> tuple[np.ndarray, rc.Config, rc.Config]:
    """The training grasps' last ``val_num`` as the validation split: the pool positions of the other grasps'
    inputs (the selection runs train on those alone), and the ground truth and noisy inputs (one draw, seed
    ALG1_VAL_NOISE_SEED) of the split's ground-truth-stable grasps, as the held-out inputs are chosen."""
    n = len(setup.train)
    if not 0 < val_num < n:
        fail(f"--val-num: {val_num} is not between 0 and the {n} training grasps")
    val = np.arange(n - val_num, n)
    val = val[np.asarray(setup.train.gt_stable[val], bool)]
    gt, noisy = rx.held_out_inputs(setup.train.subset(val), setup.hand, setup.noise, ALG1_VAL_NOISE_SEED)
    return np.flatnonzero(pool.grasp < n - val_num), gt, noisy


def seed_mean(runs: dict, aid: str, m: int, k: str, seeds: list[int]) -> float:
    """The mean of ``aid``'s figure ``k`` at ``m`` steps over ``seeds``."""
    return float(np.mean([runs[aid, m, s][k] for s in seeds]))


def accuracy_vs_base(runs: dict, aid: str, m: int, seeds: list[int]) -> dict[str, float]:
    """``aid``'s MJE and SMCE at ``m`` steps against w/o DeepSim's, in percent: the ratio of the means over ``seeds``."""
    return {k: 100 * (seed_mean(runs, aid, m, k, seeds) / seed_mean(runs, "base", m, k, seeds) - 1)
            for k in ("MJE_cm", "SMCE_cm")}


def misses(runs: dict, aid: str, m: int, seeds: list[int], tolerance: float = ACCURACY_TOLERANCE) -> bool:
    """Whether ``aid``'s MJE or SMCE at ``m`` steps is over ``tolerance`` above w/o DeepSim's, over those of
    ``seeds`` both have run there (False where none has)."""
    have = [s for s in seeds if (aid, m, s) in runs and ("base", m, s) in runs]
    return bool(have) and max(accuracy_vs_base(runs, aid, m, have).values()) > 100 * tolerance


def held_marks(runs: dict, aid: str, marks: list[int], seeds: list[int],
               tolerance: float = ACCURACY_TOLERANCE) -> tuple[list[int], bool] | None:
    """The marks ``aid`` has rows at for every seed, up to and with the first where it misses, and whether it
    held at all of them; None while that is not known (a seed's row missing before any miss)."""
    done = []
    for m in marks:
        if any((a, m, s) not in runs for a in (aid, "base") for s in seeds):
            return None
        done.append(m)
        if misses(runs, aid, m, seeds, tolerance):
            return done, False
    return done, True


def choose_lambda(runs: dict, lambdas: list[float], marks: list[int], seeds: list[int],
                  tolerance: float = ACCURACY_TOLERANCE, arm: str = "tuned") -> tuple[float | None, list[dict]]:
    """The stability weight whose MJE and SMCE (means over the seeds) stay within ``tolerance`` of the w/o
    DeepSim arm's at every mark, the highest SR at the last mark among those (the larger weight on a tie);
    None if none does. With each weight's figures at every mark it ran to: a weight is rejected at the first
    mark where it misses, and need not have rows after it."""
    table, best = [], None
    for lam in lambdas:
        aid = alg1_id(arm, lam)
        known = held_marks(runs, aid, marks, seeds, tolerance)
        if known is None:
            raise ValueError(f"{aid}: rows missing at a mark before it missed the accuracy")
        for m in known[0]:
            row = {"lambda_s": lam, "steps": m, **{k: seed_mean(runs, aid, m, k, seeds) for k in KEYS}}
            row.update({f"{k}_vs_base_pct": v for k, v in accuracy_vs_base(runs, aid, m, seeds).items()})
            row["SR_vs_base_pts"] = row["SR_pct"] - seed_mean(runs, "base", m, "SR_pct", seeds)
            table.append(row)
        if known[1]:
            sr = seed_mean(runs, aid, marks[-1], "SR_pct", seeds)
            if best is None or sr >= best[1]:
                best = (lam, sr)
    return (None if best is None else best[0]), table


def alg1_select(args, out: Path, setup: rx.Setup) -> None:
    """``--select-arm`` (the fine-tuned arm by default) at each of ``--select-lambdas`` and w/o DeepSim, trained on
    the training grasps but the last ``--val-num`` and evaluated on those (never on the held-out inputs) at
    ``--select-marks``; the weight ``choose_lambda`` picks is its held arm's (``--alg1-arms held``, frozen-held)."""
    arm = args.select_arm
    rows_path = out / "alg1-select.jsonl"
    runs = read_rows(rows_path)
    for kept in [Path(args.docs) / f for f in SELECT.values()] if args.docs else []:  # rows a reset of out/ lost
        for d in json.loads(kept.read_text()).get("rows", []) if kept.is_file() else []:
            runs.setdefault((d["arm"], d["steps"], d["seed"]), d)
    marks, seeds = sorted(args.select_marks), args.select_seeds
    ids = ["base"] + [alg1_id(arm, lam) for lam in args.select_lambdas]

    def todo() -> list:
        return [(a, s) for a in ids for s in seeds if any((a, m, s) not in runs for m in marks)]

    def gives_up(aid: str, m: int) -> bool:  # a weight that misses at a mark is not run on: it cannot be chosen
        return aid != "base" and misses(runs, aid, m, seeds)

    pool, lead = alg1_inputs(args, out, setup)
    allowed, gt, noisy = val_split(setup, pool, args.val_num)
    say(f"validation split: the last {args.val_num} training grasps, {len(gt.obj_index)} of them ground-truth stable; "
        f"the runs train on {len(allowed)} inputs of the others")
    inputs = refiner_inputs(lead, noisy) if todo() else None
    while todo():  # again while rows come: a seed stopped by its own miss runs on if the seeds' mean held there
        before = len(runs)
        alg1_train(setup, pool, out, "alg1-select", todo(), marks, runs, rows_path,
                   lambda r, tag: evaluate(setup, r, inputs, tag, noisy, gt), args, allowed, gives_up=gives_up,
                   keep=(lambda row: keep_select_row(Path(args.docs) / SELECT[arm], row)) if args.docs else None)
        if len(runs) == before:
            break
    # the weights tried before and not listed now keep their rows in the report, where they are decided
    found = {alg1_kind(a, {})[1] for a, m, s in runs if a.partition("@")[0] == arm}
    lambdas = sorted(set(args.select_lambdas) | {lam for lam in found
                                                 if held_marks(runs, alg1_id(arm, lam), marks, seeds) is not None})
    reported = ["base"] + [alg1_id(arm, lam) for lam in lambdas]
    chosen, table = choose_lambda(runs, lambdas, marks, seeds, arm=arm)
    lines = [("| lambda_s | steps | MJE (cm) | vs w/o DeepSim | SMCE (cm) | vs w/o DeepSim | SD (cm) | SR (%) | "
              "SR vs w/o DeepSim (pts) |"), "|---|---|---|---|---|---|---|---|---|"]
    for m in marks:
        b = {k: seed_mean(runs, "base", m, k, seeds) for k in KEYS}
        lines.append(f"| 0 (w/o DeepSim) | {m} | {b['MJE_cm']:.3f} | - | {b['SMCE_cm']:.3f} | - | {b['SD_cm']:.2f} | "
                     f"{b['SR_pct']:.1f} | - |")
        for t in (t for t in table if t["steps"] == m):
            lines.append(f"| {t['lambda_s']:g} | {m} | {t['MJE_cm']:.3f} | {t['MJE_cm_vs_base_pct']:+.1f}% | "
                         f"{t['SMCE_cm']:.3f} | {t['SMCE_cm_vs_base_pct']:+.1f}% | {t['SD_cm']:.2f} | {t['SR_pct']:.1f} | "
                         f"{t['SR_vs_base_pts']:+.1f} |")
    md = "\n".join(lines) + "\n"
    print("\n" + md + f"chosen: lambda_s {chosen}" + ("" if chosen is not None else
          " (no weight tried holds MJE and SMCE within 5%: try smaller --select-lambdas)"))
    report = {"arm": arm, "chosen_lambda_s": chosen, "tolerance": ACCURACY_TOLERANCE, "val_num": args.val_num,
              "val_inputs": len(gt.obj_index), "train_inputs": len(allowed), "lambdas": lambdas,
              "marks": marks, "seeds": seeds, "table": table,
              "rows": [runs[k] for k in sorted(runs, key=str) if k[0] in reported and k[1] in marks and k[2] in seeds]}
    for where in [out] + ([Path(args.docs)] if args.docs else []):
        where.mkdir(parents=True, exist_ok=True)
        (where / SELECT[arm]).write_text(json.dumps(report, indent=1, default=float) + "\n")
        (where / SELECT[arm].replace(".json", "_table.md")).write_text(md)


# ---------------------------------------------------------------- 4c. the report

def pooled_vs(base_rows: dict, arm_rows: dict) -> dict:
    """An arm against its baseline over the seeds both ran (seed -> row with ``stable`` and ``SR_pct``): McNemar's
    exact test pooled over the seeds, the bootstrap interval that resamples inputs with their seeds together, the
    SR difference."""
    seeds = sorted(arm_rows)
    st = rx.pooled_mcnemar({s: base_rows[s]["stable"] for s in seeds}, {s: arm_rows[s]["stable"] for s in seeds})
    st["sr_diff_pts"] = (float(np.mean([arm_rows[s]["SR_pct"] for s in seeds]))
                         - float(np.mean([base_rows[s]["SR_pct"] for s in seeds])))
    return st


def pooled_cell(st: dict) -> str:
    """The table's four cells of a pooled comparison: SR difference, gained / lost, p, the 95% interval."""
    return (f"{st['sr_diff_pts']:+.2f} | {st['gained']} / {st['lost']} | {st['p_value']:.3g} | "
            f"[{st['sr_diff_95'][0]:+.2f}, {st['sr_diff_95'][1]:+.2f}]")


def alg1_details(runs: dict, noisy_stable: np.ndarray, noisy_sr: float) -> dict:
    """Name ``<arm> (<steps> steps)`` -> its seeds' rows (without the per-input outcomes), the paired test
    against the noisy input and (every arm but w/o DeepSim) the pooled one against w/o DeepSim at the same steps."""
    detail = {}
    for aid, m in sorted({(k[0], k[1]) for k in runs}, key=lambda x: (x[1], x[0])):
        done = sorted(s for (a, mm, s) in runs if a == aid and mm == m)
        vs_in = rx.mcnemar(np.concatenate([noisy_stable] * len(done)),
                           np.concatenate([np.asarray(runs[aid, m, s]["stable"], bool) for s in done]))
        vs_in["sr_diff_pts"] = seed_mean(runs, aid, m, "SR_pct", done) - noisy_sr
        d = {"seeds": {str(s): {k: v for k, v in runs[aid, m, s].items() if k != "stable"} for s in done},
             "vs_input": vs_in}
        paired = [s for s in done if ("base", m, s) in runs]
        if aid != "base" and paired:
            d["pooled"] = pooled_vs({s: runs["base", m, s] for s in paired}, {s: runs[aid, m, s] for s in paired})
        detail[f"{alg1_label(aid)} ({m} steps)"] = d
    return detail


def name_parts(name: str) -> tuple[int, int, str]:
    """(steps, the arm's place in ALG1_ARMS, label) of a name ``<label> (<steps> steps)``: the table's order."""
    label, _, steps = name.rpartition(" (")
    place = max((i for i, v in enumerate(ALG1_ARMS.values()) if label.startswith(v)), default=len(ALG1_ARMS))
    return int(steps.split()[0]), place, label


def alg1_report(args, out: Path, setup: rx.Setup, runs: dict) -> None:
    """The rows into refine_scale.json / _runs.json, merged with what they hold (an entry replaced only by one of
    as many seeds or more: a mark not run again keeps its figures), and the table of every entry."""
    noisy_row = rx.evaluate_arm(setup, None, "noisy")
    new = alg1_details(runs, np.asarray(noisy_row["stable"], bool), noisy_row["SR_pct"])
    head = ["| arm | steps | seeds x n | MJE (cm) | SMCE (cm) | CP (%) | PD (cm) | SD (cm) | SR (%) | SR vs w/o DeepSim (pts) | "
            "gained / lost | p (pooled) | 95% interval | SR vs input (pts), p | simulations | s per step |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
            f"| noisy input | - | 1 x {noisy_row['n']} | {noisy_row['MJE_cm']:.3f} | {noisy_row['SMCE_cm']:.3f} | "
            f"{noisy_row['CP_pct']:.1f} | {noisy_row['PD_cm']:.2f} | {noisy_row['SD_cm']:.2f} | {noisy_row['SR_pct']:.1f} | "
            "- | - | - | - | - | - | - |"]
    for where in [out] + ([Path(args.docs)] if args.docs else []):
        where.mkdir(parents=True, exist_ok=True)
        js, jr = where / "refine_scale.json", where / "refine_scale_runs.json"
        s_all = json.loads(js.read_text()) if js.is_file() else {}
        r_all = json.loads(jr.read_text()) if jr.is_file() else {}
        detail = dict(r_all.get("alg1", {}).get("arms", {}))
        for name, d in new.items():
            if len(d["seeds"]) >= len(detail.get(name, {}).get("seeds", {})):
                detail[name] = d
        detail = {k: detail[k] for k in sorted(detail, key=name_parts)}
        lines, summary = list(head), {}
        for name, d in detail.items():
            m, _, label = name_parts(name)
            rows = list(d["seeds"].values())
            mean = {k: float(np.mean([x[k] for x in rows])) for k in KEYS}
            entry = {k: mean[k] for k in ("SR_pct", "MJE_cm", "SMCE_cm", "SD_cm", "CP_pct", "PD_cm")}
            entry["seeds"] = len(rows)  # a run still under way writes its entries too: how many seeds they average
            cell = "- | - | - | -"
            if "pooled" in d:
                st = d["pooled"]
                entry["pooled"] = {"p_value": st["p_value"], "gained": st["gained"], "lost": st["lost"]}
                cell = pooled_cell(st)
            summary[name] = entry
            vs_in = d["vs_input"]
            sims = float(np.mean([x["labels"] for x in rows]))
            per_step = float(np.mean([x["train_s"] for x in rows])) / m
            lines.append(f"| {label} | {m} | {len(rows)} x {rows[0]['n']} | {mean['MJE_cm']:.3f} | {mean['SMCE_cm']:.3f} | "
                         f"{mean['CP_pct']:.1f} | {mean['PD_cm']:.2f} | {mean['SD_cm']:.2f} | {mean['SR_pct']:.1f} | {cell} | "
                         f"{vs_in['sr_diff_pts']:+.2f}, {vs_in['p_value']:.2g} | {sims:,.0f} | {per_step:.3f} |")
        md = "\n".join(lines) + "\n"
        s_all = {k: v for k, v in s_all.items() if not k.startswith(tuple(ALG1_ARMS.values()))}
        s_all.setdefault("noisy input", {k: noisy_row[k] for k in ("SR_pct", "MJE_cm", "SMCE_cm")})
        s_all.update(summary)
        r_all["alg1"] = {"config": {k: getattr(args, k) for k in ("train_num", "alg1_arms", "alg1_seeds", "alg1_marks",
                                                                  "alg1_draws", "batch_size", "lambda_s")},
                         "arms": detail}
        js.write_text(json.dumps(s_all, indent=1, default=float) + "\n")
        jr.write_text(json.dumps(r_all, indent=1, default=float) + "\n")
        (where / "refine_scale_alg1_table.md").write_text(md)
        if where != out:
            (where / ALG1_ROWS).write_text("".join(json.dumps(runs[k], default=float) + "\n"
                                                   for k in sorted(runs, key=str)))
    print("\n" + md)


# ------------------------------------------------------------------------------------------ reports

KEYS = ("MJE_cm", "SMCE_cm", "CP_pct", "PD_cm", "SD_cm", "SR_pct")


def arm_name(base: str, size: int) -> str:
    return f"{base} ({size} grasps)" if base == BASELINE else f"{base} ({size} pairs)"


def reports(runs: dict, stats: dict, noisy_row: dict, seeds: list[int], sizes: list[int], config: dict) -> tuple[dict, dict, str]:
    """(refine_scale.json, refine_scale_runs.json, the table) from the per-(arm, size, seed) rows."""
    summary, detail = {"noisy input": {k: noisy_row[k] for k in ("SR_pct", "MJE_cm", "SMCE_cm")}}, {}
    lines = ["| arm | S | seeds x n | MJE (cm) | SMCE (cm) | SD (cm) | SR (%) | SR vs w/o DeepSim (pts) | gained / lost | p (pooled) | 95% interval |",
             "|---|---|---|---|---|---|---|---|---|---|---|",
             f"| noisy input | - | 1 x {noisy_row['n']} | {noisy_row['MJE_cm']:.3f} | {noisy_row['SMCE_cm']:.3f} | "
             f"{noisy_row['SD_cm']:.2f} | {noisy_row['SR_pct']:.1f} | - | - | - | - |"]
    for size in sizes:
        for base in ARMS:
            done = [s for s in seeds if (base, size, s) in runs]
            if not done:
                continue
            rows = [runs[base, size, s] for s in done]
            name = arm_name(base, size)
            mean = {k: float(np.mean([m[k] for m in rows])) for k in KEYS}
            entry = {"SR_pct": mean["SR_pct"], "MJE_cm": mean["MJE_cm"], "SMCE_cm": mean["SMCE_cm"]}
            cell = "- | - | - | -"
            if base != BASELINE and all((BASELINE, size, s) in runs for s in done):
                st = pooled_vs({s: runs[BASELINE, size, s] for s in done}, {s: runs[base, size, s] for s in done})
                cell = pooled_cell(st)
                entry["pooled"] = {"p_value": st["p_value"], "gained": st["gained"], "lost": st["lost"]}
                detail[name] = {"pooled": st}
            summary[name] = entry
            detail.setdefault(name, {})["seeds"] = {str(s): {k: v for k, v in runs[base, size, s].items()
                                                             if k not in ("stable", "sd_m")} for s in done}
            lines.append(f"| {base} | {size} | {len(done)} x {rows[0]['n']} | {mean['MJE_cm']:.3f} | {mean['SMCE_cm']:.3f} | "
                         f"{mean['SD_cm']:.2f} | {mean['SR_pct']:.1f} | {cell} |")
    return summary, {"config": config, "search_data": stats, "arms": detail}, "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine_scale")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--train-num", type=int, default=3000)
    ap.add_argument("--sizes", type=int, nargs="+", default=[300, 1000, 3000])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=2000, help="refiner steps (the refinement benchmark's: 200)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lambda-d", type=float, default=1.0)
    ap.add_argument("--alone-sizes", type=int, nargs="*", default=None,
                    help="sizes of the two diagnostic arms: the targets alone, without the ground truth's accuracy "
                         "losses (does it learn the search's corrections at all?), and the distillation term in "
                         "squared distances (default: the largest size)")
    ap.add_argument("--search-budget", type=int, default=16)
    ap.add_argument("--search-moves", default="object+root+fingers")
    ap.add_argument("--surrogate", default="default", help="the search's screening surrogate ('none': without)")
    ap.add_argument("--stage", choices=("data", "distill", "all", "alg1", "alg1-select"), default="all",
                    help="alg1: Algorithm 1 at scale (not part of all: hours on 2 cores); alg1-select: the held "
                         "arm's stability weight chosen on a validation split of the training grasps")
    ap.add_argument("--alg1-arms", nargs="+", default=["base", "frozen", "tuned"], choices=list(ALG1_ARMS),
                    help="held / frozen-held: the fine-tuned / frozen arm at the weight --stage alg1-select chose")
    ap.add_argument("--alg1-seeds", type=int, nargs="+", default=None, help="default: --seeds")
    ap.add_argument("--alg1-marks", type=int, nargs="+", default=[200, 2000, 4000],
                    help="steps at which the refiners are evaluated (and kept); they train to the last")
    ap.add_argument("--alg1-draws", type=int, default=8, help="noisy inputs per training grasp in the pool")
    ap.add_argument("--lambda-s", type=float, default=1.0, help="the stability term's weight (alg1)")
    ap.add_argument("--val-num", type=int, default=300, help="alg1-select: the last training grasps held out")
    ap.add_argument("--select-lambdas", type=float, nargs="+", default=[0.25, 0.5, 1.0],
                    help="alg1-select: the stability weights tried")
    ap.add_argument("--select-arm", choices=("tuned", "frozen"), default="tuned",
                    help="alg1-select: the arm whose weight is chosen (the held / frozen-held arm's)")
    ap.add_argument("--select-marks", type=int, nargs="+", default=None,
                    help="alg1-select: the steps at which MJE and SMCE must hold (and SR is compared at the last; "
                         "default 2000 4000)")
    ap.add_argument("--select-seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--grasps-from", default=None, help="a folder whose grasp sets (grasps-*.npz) to reuse")
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a tiny run of every stage (the test suite's)")
    args = ap.parse_args(argv)
    if args.quick:
        args.train_num, args.sizes, args.seeds, args.steps, args.search_budget = 24, [12, 24], [0], 4, 8
        args.batch_size, args.alg1_marks, args.alg1_draws = 4, [2, 4], 1
        args.val_num = 8
    if args.select_marks is None:
        args.select_marks = [2, 4] if args.quick else [2000, 4000]
    if args.alg1_seeds is None:
        args.alg1_seeds = args.seeds
    if args.alone_sizes is None:
        args.alone_sizes = [max(args.sizes)]
    largest = max(args.sizes + args.alone_sizes)  # the pairs any arm trains on
    if largest > args.train_num:
        ap.error(f"--sizes/--alone-sizes: {largest} is more than --train-num {args.train_num}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.grasps_from:
        import shutil

        for f in Path(args.grasps_from).glob("grasps-*.npz"):
            if not (out / f.name).is_file():
                shutil.copy(f, out / f.name)
    from trainer.deepsim.surrogates import load_surrogate

    surrogate = None if args.surrogate == "none" else load_surrogate(args.surrogate)
    t_start = time.perf_counter()
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.wait_for_workers(args.local_workers, 60)
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        setup = setup_of(out, labels, args.train_num, args.quick)
        opts = SearchOptions(budget=args.search_budget, moves=args.search_moves)
        say(f"{len(setup.train)} training grasps ({100 * setup.train.gt_stable.mean():.1f}% stable), {len(setup.test)} "
            f"held-out inputs; noise {json.dumps(setup.noise.to_dict())}")
        if args.stage == "alg1":
            return alg1_stage(args, out, setup)
        if args.stage == "alg1-select":
            return alg1_select(args, out, setup)
        data = search_data(out, setup, labels, opts, surrogate)
        stats = data_stats(data)
        say(f"search data set: {json.dumps(stats)}")
        if args.stage == "data":
            return
        rows_path = out / f"runs-{args.steps}-{args.lambda_d:g}.jsonl"
        runs = {}
        if rows_path.is_file():
            for line in rows_path.read_text().splitlines():
                d = json.loads(line)
                runs[d["arm"], d["size"], d["seed"]] = d
        noisy_row = rx.evaluate_arm(setup, None, "noisy")
        todo = [(size, seed, base) for size in args.sizes for seed in args.seeds for base in (BASELINE, DISTILL)
                if (base, size, seed) not in runs]
        todo += [(size, seed, base) for base in (ALONE, SQUARED) for size in args.alone_sizes for seed in args.seeds
                 if (base, size, seed) not in runs]
        if todo:
            t0 = time.perf_counter()
            lead = build_refiner(setup, 0, args.quick)
            pairs = pair_set(setup, data, largest, lead)
            test_inputs = refiner_inputs(lead, setup.noisy_test)  # 348: fits
            say(f"the refiner's inputs of {largest} pairs and {len(setup.test)} held-out inputs: "
                f"{time.perf_counter() - t0:.0f} s")
        for size, seed, base in todo:
            if base == ALONE and not pairs.searched[:size].any():
                say(f"  {base}: no search of the first {size} pairs ended stable; not trained")
                continue
            r = train_refiner(setup, pairs, size, seed, args.steps, args.batch_size, args.lambda_d, base, args.quick)
            m = evaluate(setup, r, test_inputs, f"scale-{base}-{size}-{seed}-{args.steps}-{args.lambda_d:g}")
            row = {"arm": base, "size": size, "seed": seed, **{k: m[k] for k in (*KEYS, "n")},
                   "train_s": r.seconds, "forward_s_per_sample": m["forward_s_per_sample"],
                   "final_distill_m": r.history[-1].get("distill"), "stable": m["stable"].tolist()}
            runs[base, size, seed] = row
            with open(rows_path, "a") as f:
                f.write(json.dumps(row, default=float) + "\n")
            say(f"  {base:<18} S {size:>5} seed {seed}: SR {m['SR_pct']:.1f}%, MJE {m['MJE_cm']:.3f}, "
                f"SMCE {m['SMCE_cm']:.3f} cm; trained in {r.seconds:.0f} s")
    summary, detail, md = reports(runs, stats, noisy_row, args.seeds, sorted(set(args.sizes + args.alone_sizes)), vars(args))
    detail["wall_s"] = time.perf_counter() - t_start
    print("\n" + md)
    for d in [out] + ([Path(args.docs)] if args.docs else []):
        d.mkdir(parents=True, exist_ok=True)
        js, jr = d / "refine_scale.json", d / "refine_scale_runs.json"
        # Algorithm 1's rows (--stage alg1) and the image trainer's (stability_gain.py) are other runs': kept
        kept = {k: v for k, v in (json.loads(js.read_text()) if js.is_file() else {}).items()
                if k.startswith(tuple(ALG1_ARMS.values()) + ("image trainer",))}
        old = json.loads(jr.read_text()) if jr.is_file() else {}
        jr_kept = {k: old[k] for k in ("alg1", "image_trainer") if old.get(k)}
        js.write_text(json.dumps({**summary, **kept}, indent=1, default=float) + "\n")
        jr.write_text(json.dumps({**detail, **jr_kept}, indent=1, default=float) + "\n")
        (d / "refine_scale_table.md").write_text(md)


if __name__ == "__main__":
    main()
