"""DeepSim's effect where it can be measured: refining noisy hand-object configurations.

The image benchmark cannot reach the paper's error level on a CPU budget, so this one takes the image
network out: the inputs are ground-truth grasps perturbed by parametric noise calibrated (without
simulation) to the errors of the paper's DexYCB base network, and a refiner network learns to correct
them, with and without DeepSim's stability loss (ContactOpt's "Perturbed ContactPose" isolates a
refiner's effect the same way). The pieces:

- :class:`GraspSet`: ground-truth grasps of the synthetic generator with their simulated stability;
- :class:`Noise`: hand global rotation, finger angles, hand root offset, object rotation and translation;
  :func:`calibrate` scales it to a target MJE and SMCE;
- :class:`Refiner`: the noisy configuration (joint rotations, shape, root relative to the object,
  object pose and identity, DeepSim's near-field signed distances) -> corrections of the hand pose and
  root and of the object pose, passed through the hand model;
- :func:`train_refiner`: Algorithm 1 around the refiner (DeepSim warm-up, then the joint stage with the
  three label groups and the masked stability loss), or the accuracy losses alone ("w/o DeepSim"), or
  the simulator's finite-difference gradient ("FD"); the steps of :mod:`trainer.algorithm` are reused;
- :func:`evaluate_refiner`: the paper's table on held-out grasps with fixed noise, per sample.

Frames: the camera frame (OpenCV, gravity +y), metres, radians.
"""

from __future__ import annotations

import collections
import copy
import hashlib
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from protocol import STATUS_OK, SimJob, SimProfile

from .algorithm import (Pending, TrainState, deepsim_update, group_labels, perturb, simulated_features, stability_mask,
                        step_generator)
from .batches import ObjectTable
from .checkpoint_io import load_checkpoint_file
from .geometry import matrix_to_rot6d
from .hand.lbs import axis_angle_to_matrix
from .losses import mean_distance, symmetric_corner_error
from .models import surrogate
from .models.deepsim import DeepSimFeatures, ReplayBuffer

# ------------------------------------------------------------------------------------------ grasps


@dataclass
class GraspSet:
    """Ground-truth grasps: hand parameters in the camera frame, the object's pose, and the simulated
    stability of the ground truth. ``names[obj_index[i]]`` is sample i's object."""

    names: list[str]
    pose: np.ndarray  # (N, 48) axis-angle, joint 0 the global rotation
    betas: np.ndarray  # (N, n_shape)
    trans: np.ndarray  # (N, 3)
    obj_index: np.ndarray  # (N,)
    obj_rot: np.ndarray  # (N, 3, 3)
    obj_trans: np.ndarray  # (N, 3)
    gt_sd_m: np.ndarray  # (N,) simulated SD of the ground truth
    gt_stable: np.ndarray  # (N,)

    def __len__(self) -> int:
        return len(self.pose)

    def subset(self, idx) -> "GraspSet":
        idx = np.asarray(idx)
        return GraspSet(self.names, *(getattr(self, f.name)[idx] for f in fields(self) if f.name != "names"))

    def save(self, path: str | Path) -> None:
        from simworker.results import write_npz_atomic

        write_npz_atomic(path, {"names": np.array(self.names), **{f.name: getattr(self, f.name) for f in fields(self)
                                                                   if f.name != "names"}})

    @classmethod
    def load(cls, path: str | Path) -> "GraspSet":
        with np.load(path, allow_pickle=False) as d:
            return cls([str(n) for n in d["names"]], *(d[f.name] for f in fields(cls) if f.name != "names"))


def make_grasps(num: int, seed: int, objects: list[str], hand, labels, profile: SimProfile, progress=None) -> GraspSet:
    """``num`` grasps of the synthetic generator (seed ``seed``: the same grasps every time), their
    ground truth simulated through ``labels`` (a pool or a CachedLabeller) with ``profile``."""
    from .data.synth import SynthGenerator

    gen = SynthGenerator(copy.deepcopy(hand), objects, seed, image_size=64)
    scenes = []
    for i in range(num):
        scenes.append(gen.scene(i))
        if progress:
            progress(1)
    names = sorted({s.obj.name for s in scenes})
    table = {n: i for i, n in enumerate(names)}
    g = GraspSet(names, np.stack([s.pose for s in scenes]), np.stack([s.betas for s in scenes]),
                 np.stack([s.trans for s in scenes]), np.array([table[s.obj.name] for s in scenes]),
                 np.stack([s.obj_rot for s in scenes]), np.stack([s.obj_trans for s in scenes]), np.zeros(num),
                 np.zeros(num, bool))
    objs = {s.obj.name: s.obj for s in scenes}
    cfg = Config.of_grasps(g, hand)
    results = simulate_configs(labels, cfg, [objs[n].as_asset() for n in names], hand.topology(), profile, "gt",
                               hand=hand)
    g.gt_sd_m = np.array([r.displacement_m if r.status == STATUS_OK else np.nan for r in results])
    g.gt_stable = np.array([r.status == STATUS_OK and bool(r.stable) for r in results])
    return g


# ------------------------------------------------------------------------------------------ configurations


@dataclass
class Config:
    """A batch of hand-object configurations: per-joint rotation matrices (joint 0 global), shape, hand
    translation, object pose and identity; ``hand(...)`` gives the mesh."""

    rot: torch.Tensor  # (B, 16, 3, 3)
    betas: torch.Tensor  # (B, n_shape)
    trans: torch.Tensor  # (B, 3)
    obj_rot: torch.Tensor  # (B, 3, 3)
    obj_trans: torch.Tensor  # (B, 3)
    obj_index: torch.Tensor  # (B,)

    def __len__(self) -> int:
        return len(self.rot)

    @classmethod
    def of_grasps(cls, g: GraspSet, hand, idx=None) -> "Config":
        idx = np.arange(len(g)) if idx is None else np.asarray(idx)
        t = lambda a: torch.tensor(a[idx], dtype=torch.float32)  # noqa: E731
        return cls(axis_angle_to_matrix(hand.axis_angle(t(g.pose))), t(g.betas), t(g.trans), t(g.obj_rot),
                   t(g.obj_trans), torch.tensor(g.obj_index[idx]))

    def detach(self) -> "Config":
        return Config(*(x.detach() for x in (self.rot, self.betas, self.trans, self.obj_rot, self.obj_trans)),
                      self.obj_index)

    def select(self, idx) -> "Config":
        """The configurations ``idx`` (a slice, indices or a boolean mask)."""
        return Config(*(getattr(self, f.name)[idx] for f in fields(self)))

    @classmethod
    def cat(cls, parts: list["Config"]) -> "Config":
        return cls(*(torch.cat([getattr(p, f.name) for p in parts]) for f in fields(cls)))


def simulate_configs(labels, cfg: Config, objects: list, topology, profile: SimProfile, tag: str,
                     hand=None, verts: torch.Tensor | None = None, gradient: bool = False):
    """The simulator's results for every configuration of ``cfg`` (``objects[i]`` the asset of object
    index i), in order; ``verts`` if already computed, else from ``hand``."""
    return [f.result() for f in submit_configs(labels, cfg, objects, topology, profile, tag, hand, verts, gradient)]


def submit_configs(labels, cfg: Config, objects: list, topology, profile: SimProfile, tag: str,
                   hand=None, verts: torch.Tensor | None = None, gradient: bool = False) -> list:
    """:func:`simulate_configs` without waiting: the futures of the results, in order."""
    if verts is None:
        with torch.no_grad():
            verts = hand(cfg.rot, cfg.betas, cfg.trans).verts
    labels.add_assets(topology, *objects)
    jobs = [SimJob.of(f"{tag}-{i}", hand_verts=verts[i].double().numpy(), hand=topology,
                      obj=objects[int(cfg.obj_index[i])].hash, obj_rot=cfg.obj_rot[i].double().numpy(),
                      obj_trans=cfg.obj_trans[i].double().numpy(), profile=profile, gradient=gradient)
            for i in range(len(cfg))]
    return labels.submit_many(jobs)


# ------------------------------------------------------------------------------------------ noise


@dataclass(frozen=True)
class Noise:
    """Standard deviations of the perturbation: per axis of a rotation vector (rad) or a translation (m).
    The global hand rotation turns the hand about its root joint; finger noise is added to every other
    joint's axis-angle; the root offset moves the hand relative to the object; the object turns about
    its canonical origin and moves."""

    hand_rot_rad: float = 0.06
    finger_rad: float = 0.12
    root_m: float = 0.006
    obj_rot_rad: float = 0.07
    obj_trans_m: float = 0.006

    def scaled(self, hand: float, obj: float) -> "Noise":
        """The hand's terms times ``hand``, the object's and the root offset's times ``obj``."""
        return Noise(self.hand_rot_rad * hand, self.finger_rad * hand, self.root_m * obj, self.obj_rot_rad * obj,
                     self.obj_trans_m * obj)

    def apply(self, c: Config, gen: torch.Generator) -> Config:
        b = len(c)
        n = lambda *shape: torch.randn(*shape, generator=gen)  # noqa: E731
        joints = axis_angle_to_matrix(torch.cat([n(b, 1, 3) * self.hand_rot_rad, n(b, 15, 3) * self.finger_rad], 1))
        rot = torch.cat([joints[:, :1] @ c.rot[:, :1], c.rot[:, 1:] @ joints[:, 1:]], 1)
        return Config(rot, c.betas, c.trans + n(b, 3) * self.root_m,
                      axis_angle_to_matrix(n(b, 3) * self.obj_rot_rad) @ c.obj_rot, c.obj_trans + n(b, 3) * self.obj_trans_m,
                      c.obj_index)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def probe_sd_cm(results, profile: SimProfile) -> float:
    """Figure 4a's point: the mean simulated SD (cm) of a batch of predictions, each SD capped at the
    profile's free fall as the metrics count a failed one (an object thrown out of a deep penetration
    can fly metres in 0.2 s and would otherwise hide every other batch's value)."""
    sd = [min(x.displacement_m, profile.sd_cap_m) for x in results if x.status == STATUS_OK]
    return 100 * float(np.mean(sd)) if sd else float("nan")


def errors_cm(hand, table: ObjectTable, pred: Config, gt: Config) -> tuple[float, float]:
    """(MJE, SMCE) in cm of ``pred`` against ``gt`` (MJE: joints after aligning the roots; SMCE: the
    bounding-box corners minimised over the object's symmetries)."""
    with torch.no_grad():
        j = hand(pred.rot, pred.betas, pred.trans).joints
        g = hand(gt.rot, gt.betas, gt.trans).joints
        mje = ((j - j[:, :1]) - (g - g[:, :1])).norm(dim=-1).mean()
        smce = symmetric_corner_error(table.corners[gt.obj_index], pred.obj_rot, pred.obj_trans, gt.obj_rot,
                                      gt.obj_trans, table.symmetries[gt.obj_index]).mean()
    return 100 * float(mje), 100 * float(smce)


def calibrate(base: Noise, hand, table: ObjectTable, gt: Config, mje_cm: float, smce_cm: float,
              seed: int) -> tuple[Noise, dict]:
    """``base`` scaled (its hand terms, and its object terms) so that the noisy ``gt`` has the target
    MJE and SMCE, by bisection on each scale with the noise of ``seed`` (no simulation involved)."""
    def measure(k_h, k_o):
        return errors_cm(hand, table, base.scaled(k_h, k_o).apply(gt, torch.Generator().manual_seed(seed)), gt)

    def solve(which, target):
        lo, hi = 0.0, 1.0
        while measure(*((hi, 1.0) if which == 0 else (1.0, hi)))[which] < target:
            hi *= 2
        for _ in range(40):
            mid = (lo + hi) / 2
            if measure(*((mid, 1.0) if which == 0 else (1.0, mid)))[which] < target:
                lo = mid
            else:
                hi = mid
        return (lo + hi) / 2

    k_h, k_o = solve(0, mje_cm), solve(1, smce_cm)
    mje, smce = measure(k_h, k_o)
    return base.scaled(k_h, k_o), {"hand_scale": k_h, "object_scale": k_o, "MJE_cm": mje, "SMCE_cm": smce}


# ------------------------------------------------------------------------------------------ the refiner


class Refiner(nn.Module):
    """Noisy configuration -> corrected configuration. The last layer starts at zero: an untrained
    refiner returns its input, so DeepSim's warm-up sees the noisy inputs themselves."""

    def __init__(self, n_joints: int, n_shape: int, n_objects: int, n_distances: int, hidden=(512, 512, 256)):
        super().__init__()
        self.n_joints, self.n_objects = n_joints, n_objects
        dims = [n_joints * 6 + n_shape + 3 + 6 + n_objects + n_distances, *hidden]
        self.body = nn.Sequential(*(m for a, b in zip(dims[:-1], dims[1:]) for m in (nn.Linear(a, b), nn.ReLU())))
        self.out = nn.Linear(dims[-1], n_joints * 3 + 3 + 3 + 3)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    ROT_SCALE_RAD = 0.1  # the output's units: corrections of the order of the noise
    TRANS_SCALE_M = 0.01

    def forward(self, c: Config, root: torch.Tensor, distances: torch.Tensor) -> Config:
        b = len(c)
        x = torch.cat([matrix_to_rot6d(c.rot).reshape(b, -1), c.betas, 10 * (root - c.obj_trans),
                       matrix_to_rot6d(c.obj_rot), F.one_hot(c.obj_index, self.n_objects).float(), distances], 1)
        y = self.out(self.body(x))
        j = self.n_joints * 3
        d_rot = axis_angle_to_matrix(self.ROT_SCALE_RAD * y[:, :j].reshape(b, self.n_joints, 3))
        rot = torch.cat([d_rot[:, :1] @ c.rot[:, :1], c.rot[:, 1:] @ d_rot[:, 1:]], 1)
        return Config(rot, c.betas, c.trans + self.TRANS_SCALE_M * y[:, j:j + 3],
                      axis_angle_to_matrix(self.ROT_SCALE_RAD * y[:, j + 3:j + 6]) @ c.obj_rot,
                      c.obj_trans + self.TRANS_SCALE_M * y[:, j + 6:j + 9], c.obj_index)


# ------------------------------------------------------------------------------------------ Algorithm 1 around it


@dataclass
class RefineConfig:
    """One arm's training: ``arm`` is ``none`` (the accuracy losses alone: "w/o DeepSim"), ``deepsim``
    (Algorithm 1) or ``finite_difference`` (the simulator's own gradient through the object's pose)."""

    arm: str = "deepsim"
    variant: str = "mlp_s"
    seed: int = 0
    batch_size: int = 32
    warmup_steps: int = 300
    joint_steps: int = 300
    lr: float = 1e-3  # the refiner's Adam
    deepsim_lr: float = 1e-4
    deepsim_hidden: list[int] = field(default_factory=lambda: [1024, 1024, 1024, 512, 256, 128])
    replay_capacity: int = 8192
    replay_updates: int = 2
    replay_batch: int = 64
    lambda_h: float = 0.5
    lambda_o2: float = 0.2
    lambda_s: float = 1.0
    stability_grad_to: str = "hand_and_object"
    perturb_trans_std_m: float = 0.05
    perturb_rot_deg: float = 180.0
    lookahead: int = 1
    grad_clip: float = 1.0
    # FD arm: each sample's finite-difference gradient is clipped to this norm (SD metres per metre or per
    # radian) before it drives the refiner. Chained over 100 contact steps it explodes: unclipped, norms
    # beyond float32's range turned the refiner's weights to NaN at the first joint step (every held-out
    # prediction then failed). The raw norms are what Figure 4b plots.
    fd_grad_cap: float = 10.0
    init_checkpoint: str | None = None  # DeepSim's starting weights (a bank-trained surrogate), else random
    sdf_resolution: int = 48
    probe_every: int = 10  # "none" arm: simulate its training predictions every this many steps (Figure 4a)
    grad_norm_every: int = 5  # DeepSim arms: record the per-sample gradient norms every this many steps (Figure 4b)


class _Sections:
    """The two sections of the image trainer's configuration that algorithm.deepsim_update reads."""

    def __init__(self, rc: RefineConfig):
        from types import SimpleNamespace

        self.deepsim = SimpleNamespace(replay_updates=rc.replay_updates, replay_batch=rc.replay_batch)
        self.train = SimpleNamespace(seed=rc.seed, stability_gate_ema=0.2, grad_clip=rc.grad_clip)


@dataclass(eq=False)
class RefineRun:
    """A refiner's run: the attributes algorithm.deepsim_update needs (``cfg``, ``features``,
    ``deepsim``, ``opt_sim``, ``replay``, ``profile``, ``device``) and the refiner's own. The refinement
    benchmark runs on the CPU (its networks are small; the simulation is its cost)."""

    rc: RefineConfig
    hand: object
    table: ObjectTable
    grasps: GraspSet
    noise: Noise
    features: DeepSimFeatures
    deepsim: nn.Module
    opt_sim: torch.optim.Optimizer
    replay: ReplayBuffer | None
    refiner: Refiner
    opt_ref: torch.optim.Optimizer
    profile: SimProfile
    topology: object
    labels: object
    cfg: _Sections = None
    refiner_features: DeepSimFeatures = None  # the paper's layout: the refiner reads its distances
    grad_norms: list = field(default_factory=list)  # per-sample 6-D stability gradient norms (Figure 4b)
    probe_sd: list = field(default_factory=list)  # (step, simulated SD of the predictions, cm) (Figure 4a)
    device: torch.device = torch.device("cpu")

    def __post_init__(self):
        self.cfg = _Sections(self.rc)


def build_refine_run(rc: RefineConfig, hand, table: ObjectTable, grasps: GraspSet, noise: Noise, labels,
                     profile: SimProfile) -> RefineRun:
    torch.manual_seed(rc.seed)
    refiner_features = DeepSimFeatures(table.geometry, hand.faces, hand.n_verts)
    features = surrogate.deepsim_features(rc.variant, table.geometry, hand.faces, hand.n_verts)
    n_dist = hand.n_verts + len(table.geometry[0].points)
    refiner = Refiner(16, hand.n_shape, len(table.names), n_dist)
    deepsim = surrogate.build_deepsim(rc.variant, hand.n_verts, rc.deepsim_hidden, len(table.geometry[0].points))
    if rc.init_checkpoint:
        surrogate.load_deepsim_weights(deepsim, rc.init_checkpoint, rc.variant)
    fused = {"fused": True} if not torch.cuda.is_available() else {}  # the CPU's fused Adam: ~10% of a step less
    return RefineRun(rc, hand, table, grasps, noise, features, deepsim,
                     torch.optim.Adam(deepsim.parameters(), lr=rc.deepsim_lr, **fused),
                     ReplayBuffer(rc.replay_capacity) if rc.replay_capacity > 0 else None, refiner,
                     torch.optim.Adam(refiner.parameters(), lr=rc.lr, **fused), profile, hand.topology(), labels,
                     refiner_features=refiner_features)


def posed(r: RefineRun, c: Config):
    """(verts, root joint) of a configuration."""
    out = r.hand(c.rot, c.betas, c.trans)
    return out.verts, out.joints[:, 0], out.joints


def distances(r: RefineRun, c: Config, verts: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
    """DeepSim's near-field signed distances (hand -> object, object -> hand) of a configuration."""
    n = r.hand.n_verts + len(r.table.geometry[0].points)
    return r.refiner_features(verts, root, c.obj_rot, c.obj_trans, c.obj_index)[:, -n:]


def refiner_inputs(r: RefineRun, noisy: Config) -> tuple[torch.Tensor, torch.Tensor]:
    """(root joint, near-field distances) of the noisy input: what the refiner reads besides the pose."""
    with torch.no_grad():
        verts, root, _ = posed(r, noisy)
        return root, distances(r, noisy, verts, root)


def refine(r: RefineRun, noisy: Config, inputs: tuple | None = None) -> Config:
    """The refiner's output for a noisy input (``inputs``: its :func:`refiner_inputs`, if known)."""
    root, d = inputs if inputs is not None else refiner_inputs(r, noisy)
    return r.refiner(noisy.detach(), root, d)


def training_batch(r: RefineRun, step: int) -> tuple[np.ndarray, Config, Config]:
    """(indices, ground truth, noisy input) of a step: drawn from (seed, step) alone."""
    rng = np.random.default_rng([r.rc.seed, step, 7])
    idx = rng.choice(len(r.grasps), r.rc.batch_size, replace=False)
    gt = Config.of_grasps(r.grasps, r.hand, idx)
    return idx, gt, r.noise.apply(gt, step_generator(r.rc.seed, step, 17))


@dataclass(eq=False)
class _RefineBatch:
    """What algorithm.deepsim_update reads of a batch: its length (and the noisy input, kept for the
    refiner's update)."""

    idx: np.ndarray
    gt: Config
    noisy: Config
    inputs: tuple | None = None  # refiner_inputs(noisy), computed once

    def __len__(self) -> int:
        return len(self.idx)


def request(r: RefineRun, step: int, stage: str, batch: _RefineBatch, identity: bool = False) -> Pending:
    """The refined predictions, perturbed predictions and the ground truth of a batch, to the simulator
    (Algorithm 1's three groups, in algorithm.GROUPS order). ``identity``: the refiner is untrained and
    returns its input (the warm-up), so it is not run."""
    rc = r.rc
    if batch.inputs is None and not identity:
        batch.inputs = refiner_inputs(r, batch.noisy)
    with torch.no_grad():
        pred = batch.noisy if identity else refine(r, batch.noisy, batch.inputs)
        pv, proot, _ = posed(r, pred)
        gv, groot, _ = posed(r, batch.gt)
    prot, ptrans = perturb(pred.obj_rot, pred.obj_trans, rc.perturb_trans_std_m, rc.perturb_rot_deg,
                           step_generator(rc.seed, step, 13))
    p = Pending(step, stage, batch, torch.cat([pv, pv, gv]), torch.cat([proot, proot, groot]),
                torch.cat([pred.obj_rot, prot, batch.gt.obj_rot]), torch.cat([pred.obj_trans, ptrans, batch.gt.obj_trans]),
                torch.cat([batch.gt.obj_index] * 3))
    fd = rc.arm == "finite_difference" and stage == "joint"
    objects = r.table.assets()
    jobs = [SimJob.of(f"r{rc.seed}-{step}-{k}", hand_verts=p.verts[k].double().numpy(), hand=r.topology,
                      obj=objects[int(p.obj_index[k])].hash, obj_rot=p.obj_rot[k].double().numpy(),
                      obj_trans=p.obj_trans[k].double().numpy(), profile=r.profile, gradient=fd and k < len(batch))
            for k in range(len(p.obj_index))]
    p.futures = r.labels.submit_many(jobs)
    return p


def accuracy(r: RefineRun, pred: Config, gt: Config) -> tuple[torch.Tensor, dict]:
    pv, _, pj = posed(r, pred)
    gv, _, gj = posed(r, gt)
    hand = mean_distance(pj, gj) + mean_distance(pv, gv)
    o2 = symmetric_corner_error(r.table.corners[gt.obj_index], pred.obj_rot, pred.obj_trans, gt.obj_rot, gt.obj_trans,
                                r.table.symmetries[gt.obj_index]).mean()
    return r.rc.lambda_h * hand + r.rc.lambda_o2 * o2, {"hand": hand.item(), "o2": o2.item()}


def refiner_update(r: RefineRun, batch: _RefineBatch, labelled: Pending | None) -> dict:
    """One step of the refiner: the accuracy losses, plus (given labels) the stability term."""
    rc = r.rc
    pred = refine(r, batch.noisy, batch.inputs)
    loss, row = accuracy(r, pred, batch.gt)
    if labelled is not None:
        n = len(batch)
        sim_sd, gt_ok = group_labels(labelled.results, n)
        if rc.arm == "finite_difference":
            raw = np.stack([x.grad_obj if x.grad_obj is not None else np.full(6, np.nan)
                            for x in labelled.results[:n]])  # float64: FD norms overflow float32
            norm = np.linalg.norm(raw, axis=1)
            finite = np.isfinite(norm)
            mask = gt_ok & torch.from_numpy(finite)
            scale = np.minimum(1.0, rc.fd_grad_cap / np.maximum(norm, 1e-300))
            with np.errstate(invalid="ignore"):  # inf * 0 in the rows np.where drops
                g = torch.tensor(np.where(finite[:, None], raw * scale[:, None], 0.0), dtype=torch.float32)
            row["fd_clipped"] = int((mask.numpy() & (norm > rc.fd_grad_cap)).sum())
            if mask.any():
                m = pred.obj_rot.detach().transpose(1, 2) @ pred.obj_rot  # identity; its tangent: the local rotation
                omega = 0.5 * torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], 1)
                surrogate = (g[:, :3] * pred.obj_trans).sum(1) + (g[:, 3:] * omega).sum(1)
                loss = loss + rc.lambda_s * surrogate[mask].mean()
                r.grad_norms += norm[mask.numpy()].tolist()  # the raw norms (Figure 4b)
            row["mask_fraction"] = float(mask.float().mean())
        else:
            verts, root, _ = posed(r, pred)
            if rc.stability_grad_to == "object":
                verts, root = verts.detach(), root.detach()
            r.deepsim.requires_grad_(False)
            try:
                sd_hat = r.deepsim.predict_sd(r.features(verts, root, pred.obj_rot, pred.obj_trans, pred.obj_index))
                with torch.no_grad():
                    on_simulated = r.deepsim.predict_sd(simulated_features(r, labelled, n))
            finally:
                r.deepsim.requires_grad_(True)
            mask = stability_mask(on_simulated, sim_sd, gt_ok, r.profile.stable_threshold_m)
            row["mask_fraction"] = float(mask.float().mean())
            if mask.any():
                loss = loss + rc.lambda_s * sd_hat[mask].mean()
                if rc.grad_norm_every and labelled.step % rc.grad_norm_every == 0:  # a diagnostic: not every step
                    r.grad_norms += pose_grad_norms(r, pred, verts.detach(), root.detach())[mask].tolist()
    r.opt_ref.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(r.refiner.parameters(), rc.grad_clip)
    r.opt_ref.step()
    row["loss"] = loss.item()
    return row


def pose_grad_norms(r: RefineRun, pred: Config, verts, root) -> torch.Tensor:
    """(B,) |d SD_hat / d (object position, body-frame rotation tangent)|: FD's variables."""
    trans = pred.obj_trans.detach().requires_grad_(True)
    omega = torch.zeros_like(trans, requires_grad=True)
    zero = torch.zeros_like(omega[:, 0])
    skew = torch.stack([torch.stack([zero, -omega[:, 2], omega[:, 1]], -1),
                        torch.stack([omega[:, 2], zero, -omega[:, 0]], -1),
                        torch.stack([-omega[:, 1], omega[:, 0], zero], -1)], 1)
    rot = pred.obj_rot.detach() @ (torch.eye(3) + skew)
    r.deepsim.requires_grad_(False)
    try:
        sd = r.deepsim.predict_sd(r.features(verts, root, rot, trans, pred.obj_index))
        g = torch.autograd.grad(sd.sum(), [trans, omega])
    finally:
        r.deepsim.requires_grad_(True)
    return torch.cat(g, dim=1).norm(dim=1)


def warm_up(runs: list[RefineRun], steps: int, ae_probe=None) -> None:
    """DeepSim alone, on the three groups of the (untrained, hence identity) refiner's batches: the
    noisy inputs, perturbed, and the ground truth. Several variants learn from one stream of batches
    (``runs`` share everything but DeepSim): the labels and DeepSim's features are computed once."""
    lead, states = runs[0], [TrainState() for _ in runs]
    pipeline = collections.deque()
    for step in range(steps):
        idx, gt, noisy = training_batch(lead, step)
        pipeline.append(request(lead, step, "warmup", _RefineBatch(idx, gt, noisy), identity=True))
        while pipeline and (len(pipeline) > lead.rc.lookahead or step == steps - 1):
            p = pipeline.popleft()
            p.wait(states[0].clock)
            for r, state in zip(runs, states):
                state.history.append({"step": p.step, **deepsim_update(r, state, p)})  # features reused after the first
                if ae_probe:
                    ae_probe(p.step, r)


def joint(r: RefineRun, start: int, steps: int, on_row=None) -> list[dict]:
    """The joint stage (or, for the ``none`` arm, the accuracy losses alone) for ``steps`` steps."""
    rc, history, pipeline = r.rc, [], collections.deque()
    state = TrainState()
    for step in range(start, start + steps):
        idx, gt, noisy = training_batch(r, step)
        batch = _RefineBatch(idx, gt, noisy)
        if rc.arm == "none":
            row = {"step": step, **refiner_update(r, batch, None)}
            if rc.probe_every and (step - start) % rc.probe_every == 0:
                with torch.no_grad():
                    pred = refine(r, noisy, batch.inputs)
                res = simulate_configs(r.labels, pred, r.table.assets(), r.topology, r.profile, f"probe{rc.seed}-{step}",
                                       hand=r.hand)
                r.probe_sd.append((step, probe_sd_cm(res, r.profile)))
        else:
            pipeline.append(request(r, step, "joint", batch))
            row = {"step": step}
            while pipeline and (len(pipeline) > rc.lookahead or step == start + steps - 1):
                p = pipeline.popleft()
                p.wait(state.clock)
                row.update(deepsim_update(r, state, p) if rc.arm == "deepsim" else {})
                r.probe_sd.append((p.step, probe_sd_cm(p.results[:len(p.batch)], r.profile)))
                row.update(refiner_update(r, p.batch, p))
        history.append(row)
        if on_row:
            on_row(row)
    return history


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
        sim = np.minimum(arrays["displacement"][ok], 0.2)
        m["AE_mm"] = 1e3 * float(np.abs(sd_hat[ok] - sim).mean())  # per sample: what DeepSim is judged by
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
    from .hand import load_hand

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
    ok = np.isfinite(sd_m)
    return 1e3 * float(np.abs(sd_hat[ok] - np.minimum(sd_m[ok], 0.2)).mean())


def run_arm(setup: Setup, rc: RefineConfig, warm: dict | None, say=print) -> RefineRun:
    """Train one arm (its joint stage, from the shared warm-up for the DeepSim arms)."""
    r = build_refine_run(rc, setup.hand, setup.table, setup.train, setup.noise, setup.labels, setup.train_profile)
    if warm is not None and rc.arm == "deepsim":
        r.deepsim.load_state_dict(warm["deepsim"])
        r.opt_sim.load_state_dict(warm["opt_sim"])
        if r.replay is not None and warm["replay"]:
            r.replay.load_state_dict(warm["replay"])
    t0 = time.perf_counter()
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

    from .data.synth import DEFAULT_OBJECTS

    setup = prepare(out, labels, train_num, test_num, seed, DEFAULT_OBJECTS, get_profile("deepsimho-v1-fast"),
                    get_profile("deepsimho-v1"), say)
    rc = RefineConfig(batch_size=batch_size, warmup_steps=warmup_steps, joint_steps=joint_steps, seed=seed)
    warm, _ = warm_up_states(setup, [rc], out, say)["mlp_s"]
    rows = {"noisy input": evaluate_arm(setup, None, "noisy")}
    for name, arm in (("w/o DeepSim", "none"), ("with DeepSim (MLP+S)", "deepsim")):
        rows[name] = evaluate_arm(setup, run_arm(setup, replace(rc, arm=arm), warm, say), name)
    test = mcnemar(rows["w/o DeepSim"]["stable"], rows["with DeepSim (MLP+S)"]["stable"])
    return {"rows": rows, "mcnemar": test, "calibration": setup.calibration}


__all__ = ["Config", "GraspSet", "Noise", "RefineConfig", "Refiner", "bootstrap_sr_diff", "build_refine_run",
           "calibrate", "evaluate_configs", "held_out_inputs", "joint", "make_grasps", "mcnemar", "refine",
           "replace", "timed", "warm_up"]
