"""The refiner network and Algorithm 1 around it.

- :class:`Refiner`: the noisy configuration (joint rotations, shape, root relative to the object, object
  pose and identity, the paper's near-field signed distances) -> corrections of the hand pose and root
  and of the object pose, passed through the hand model;
- :func:`warm_up` (DeepSim alone) and :func:`joint`: the joint stage with the three label groups and the
  masked stability loss, or the accuracy losses alone ("w/o DeepSim"), or the simulator's
  finite-difference gradient ("FD"); the steps of :mod:`trainer.training.algorithm` are reused.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from protocol import STATUS_OK, SimProfile

from trainer.training.algorithm import (
    Pending,
    TrainState,
    DeepSimLearner,
    deepsim_update,
    group_labels,
    perturb,
    simulated_features,
    step_generator,
)
from trainer.training.batches import ObjectTable
from trainer.deepsim.stability import fd_surrogate, pose_gradient_norms, predicted_sd, stability_mask
from trainer.geometry import matrix_to_rot6d
from trainer.hand.lbs import axis_angle_to_matrix
from trainer.training.losses import mean_distance, symmetric_corner_error
from trainer.deepsim import nearfield as surrogate
from trainer.deepsim.models import DeepSimFeatures, ReplayBuffer
from trainer.labels.jobs import jobs_of
from trainer.data.grasp_sets import GraspSet
from trainer.labels.configs import Config, simulate_configs
from trainer.deepsim.noise import Noise


def probe_sd_cm(results, profile: SimProfile) -> float:
    """Figure 4a's point: the mean simulated SD (cm) of a batch of predictions, each SD capped at the
    profile's free fall as the metrics count a failed one (an object thrown out of a deep penetration
    can fly metres in 0.2 s and would otherwise hide every other batch's value)."""
    sd = [min(x.displacement_m, profile.sd_cap_m) for x in results if x.status == STATUS_OK]
    return 100 * float(np.mean(sd)) if sd else float("nan")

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

    arm: str = "deepsim"  # none | deepsim | finite_difference | distill (its joint stage: distill.joint)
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
    # distill arm: rows searched per step, the search's simulations per row, rounds and elite, the loss
    # weight (per metre of corner distance), the buffer's size and the pairs drawn from it per step
    distill_rows: int = 4
    distill_budget: int = 32
    distill_rounds: int = 2
    distill_elite: int = 4
    lambda_d: float = 1.0
    distill_capacity: int = 4096
    distill_batch: int = 32
    init_checkpoint: str | None = None  # DeepSim's starting weights (a bank-trained surrogate), else random
    sdf_resolution: int = 48
    probe_every: int = 10  # "none" arm: simulate its training predictions every this many steps (Figure 4a)
    grad_norm_every: int = 5  # DeepSim arms: record the per-sample gradient norms every this many steps (Figure 4b)


@dataclass(eq=False)
class RefineRun:
    """A refiner's run: the refiner and its optimiser, DeepSim and what updates it (:attr:`learner`), the
    grasps, the noise and the labeller. The refinement benchmark runs on the CPU (its networks are small;
    the simulation is its cost)."""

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
    refiner_features: DeepSimFeatures = None  # the paper's layout: the refiner reads its distances
    grad_norms: list = field(default_factory=list)  # per-sample 6-D stability gradient norms (Figure 4b)
    probe_sd: list = field(default_factory=list)  # (step, simulated SD of the predictions, cm) (Figure 4a)
    device: torch.device = torch.device("cpu")
    labels_used: int = 0  # simulations the training asked for (the stability term's or the search's)

    @property
    def learner(self) -> DeepSimLearner:
        """DeepSim's update as algorithm.deepsim_update makes it (the image trainer's too)."""
        rc = self.rc
        return DeepSimLearner(self.deepsim, self.features, self.opt_sim, self.replay, rc.replay_updates,
                              rc.replay_batch, rc.grad_clip, rc.seed, self.profile.stable_threshold_m)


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
class RefinerBatch:
    """A step's samples: their grasps' indices, the ground truth and the noisy input (and what the
    refiner reads of it, once computed); what a Pending carries back to the refiner's update."""

    idx: np.ndarray
    gt: Config
    noisy: Config
    inputs: tuple | None = None  # refiner_inputs(noisy), computed once

    def __len__(self) -> int:
        return len(self.idx)


def request(r: RefineRun, step: int, stage: str, batch: RefinerBatch, identity: bool = False) -> Pending:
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
    r.labels.add_assets(r.topology, *objects)  # served before the first job needs them (a run may start here)
    m = len(p.obj_index)
    jobs = jobs_of([f"r{rc.seed}-{step}-{k}" for k in range(m)], p.verts, r.topology,
                   [objects[int(i)].hash for i in p.obj_index], p.obj_rot, p.obj_trans, r.profile,
                   [fd and k < len(batch) for k in range(m)])
    p.futures = r.labels.submit_many(jobs)
    r.labels_used += len(jobs)
    return p


def accuracy(r: RefineRun, pred: Config, gt: Config) -> tuple[torch.Tensor, dict]:
    pv, _, pj = posed(r, pred)
    gv, _, gj = posed(r, gt)
    hand = mean_distance(pj, gj) + mean_distance(pv, gv)
    o2 = symmetric_corner_error(r.table.corners[gt.obj_index], pred.obj_rot, pred.obj_trans, gt.obj_rot, gt.obj_trans,
                                r.table.symmetries[gt.obj_index]).mean()
    return r.rc.lambda_h * hand + r.rc.lambda_o2 * o2, {"hand": hand.item(), "o2": o2.item()}


def refiner_update(r: RefineRun, batch: RefinerBatch, labelled: Pending | None, extra=None) -> dict:
    """One step of the refiner: the accuracy losses, plus (given labels) the stability term, plus
    ``extra(prediction)``'s (loss or None, figures) if given."""
    rc = r.rc
    pred = refine(r, batch.noisy, batch.inputs)
    loss, row = accuracy(r, pred, batch.gt)
    if extra is not None:
        more, info = extra(pred)
        row.update(info)
        if more is not None:
            loss = loss + more
    if labelled is not None:
        n = len(batch)
        sim_sd, gt_ok = group_labels(labelled.results, n)
        if rc.arm == "finite_difference":
            surrogate, norm, finite = fd_surrogate([x.grad_obj for x in labelled.results[:n]],
                                                   pred.obj_rot, pred.obj_trans, rc.fd_grad_cap)
            mask = gt_ok & torch.from_numpy(finite)
            row["fd_clipped"] = int((mask.numpy() & (norm > rc.fd_grad_cap)).sum())
            if mask.any():
                loss = loss + rc.lambda_s * surrogate[mask].mean()
                r.grad_norms += norm[mask.numpy()].tolist()  # the raw norms (Figure 4b)
            row["mask_fraction"] = float(mask.float().mean())
        else:
            verts, root, _ = posed(r, pred)
            if rc.stability_grad_to == "object":
                verts, root = verts.detach(), root.detach()
            sd_hat = predicted_sd(r.deepsim, r.features, verts, root, pred.obj_rot, pred.obj_trans, pred.obj_index)
            with torch.no_grad():
                on_simulated = r.deepsim.predict_sd(simulated_features(r, labelled, n))
            mask = stability_mask(on_simulated, sim_sd, gt_ok, r.profile.stable_threshold_m)
            row["mask_fraction"] = float(mask.float().mean())
            if mask.any():
                loss = loss + rc.lambda_s * sd_hat[mask].mean()
                if rc.grad_norm_every and labelled.step % rc.grad_norm_every == 0:  # a diagnostic: not every step
                    r.grad_norms += pose_gradient_norms(r.deepsim, r.features, verts, root, pred.obj_rot,
                                                        pred.obj_trans, pred.obj_index)[mask].tolist()
    r.opt_ref.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(r.refiner.parameters(), rc.grad_clip)
    r.opt_ref.step()
    row["loss"] = loss.item()
    return row


def warm_up(runs: list[RefineRun], steps: int, ae_probe=None) -> None:
    """DeepSim alone, on the three groups of the (untrained, hence identity) refiner's batches: the
    noisy inputs, perturbed, and the ground truth. Several variants learn from one stream of batches
    (``runs`` share everything but DeepSim): the labels and DeepSim's features are computed once."""
    lead, states = runs[0], [TrainState() for _ in runs]
    pipeline = collections.deque()
    for step in range(steps):
        idx, gt, noisy = training_batch(lead, step)
        pipeline.append(request(lead, step, "warmup", RefinerBatch(idx, gt, noisy), identity=True))
        while pipeline and (len(pipeline) > lead.rc.lookahead or step == steps - 1):
            p = pipeline.popleft()
            p.wait(states[0].clock)
            for r, state in zip(runs, states):
                state.history.append({"step": p.step, **deepsim_update(r.learner, state, p)})  # features reused after the first
                if ae_probe:
                    ae_probe(p.step, r)


def joint(r: RefineRun, start: int, steps: int, on_row=None) -> list[dict]:
    """The joint stage (or, for the ``none`` arm, the accuracy losses alone) for ``steps`` steps."""
    rc, history, pipeline = r.rc, [], collections.deque()
    state = TrainState()
    for step in range(start, start + steps):
        idx, gt, noisy = training_batch(r, step)
        batch = RefinerBatch(idx, gt, noisy)
        if rc.arm == "distill":
            raise ValueError("the distill arm's joint stage is benchmarks.refinement.distill.joint")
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
                row.update(deepsim_update(r.learner, state, p) if rc.arm == "deepsim" else {})
                r.probe_sd.append((p.step, probe_sd_cm(p.results[:len(p.batch)], r.profile)))
                row.update(refiner_update(r, p.batch, p))
        history.append(row)
        if on_row:
            on_row(row)
    return history
