"""Training: the base network, DeepSim and their joint refinement (DeepSimHO, Algorithm 1).

The whole loop reads top to bottom in :func:`train`. Three stages by step:

0. ``base`` (``base_steps``): the base network on the accuracy losses alone. The paper starts from a
   pretrained base network (ArtiBoost); on the synthetic CPU configuration we train it here.
1. ``warmup`` (``warmup_steps``): DeepSim alone, learning from simulator labels of the base network's
   predictions, of perturbed predictions (object translation + N(0, 5 cm) per axis and a random
   rotation) and of the ground truth.
2. ``joint`` (``joint_steps``): Algorithm 1. Per batch: label the three groups, update DeepSim on all
   of them, then update the base network with the accuracy losses plus lambda_s times DeepSim's
   predicted SD on the samples whose ground truth is stable and where DeepSim and the simulator agree
   about the 1 cm threshold. The image encoder is frozen in this stage. With ``use_deepsim=False`` the
   same stage trains on the accuracy losses alone (the paper's "w/o DeepSim" baseline).

No waiting: a batch's labels are requested from the pool ``lookahead`` steps before they are used, so
the workers simulate while the optimiser works; ground-truth labels come from the persistent label
cache after their first simulation. Randomness is drawn from generators seeded by (seed, step), so a
run stopped at a checkpoint and resumed continues exactly as if it had not stopped.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from protocol import SimJob, get_profile, packb, unpackb, SimResult

from .batches import Batch, Batcher, ObjectTable
from .config import TrainConfig
from .geometry import random_rotations, vertex_faces
from .losses import (
    corner_loss,
    heatmap_loss,
    mean_distance,
    ordinal_depth_loss,
    posed_corners,
    symmetric_corner_error,
    symmetric_rotation_error,
    uvd_loss,
)
from .models.base import BaseNet, BaseOutput
from .models.deepsim import (SD_CLAMP_M, ReplayBuffer, SimTargets, deepsim_features, feature_dim, make_deepsim,
                             object_sdf_at)
from .models.ik import pretrain_ik

log = logging.getLogger("trainer.train")
GROUPS = ("pred", "perturbed", "gt")


# ------------------------------------------------------------------------------------------ data sets


def load_split(cfg: TrainConfig, split: str, limit: int | None):
    """The samples of a split, in memory."""
    kind = cfg.data.kind
    if kind == "synthetic":
        from .data.synth import SyntheticDataset

        ds = SyntheticDataset(cfg.data.root, split)
    elif kind == "dexycb":
        from .data.dexycb import DexYCB

        ds = DexYCB(cfg.data.root, split, mano_dir=cfg.data.mano_dir)
    elif kind == "ho3d":
        from .data.ho3d import HO3D

        ds = HO3D(cfg.data.root, split, mano_dir=cfg.data.mano_dir)
    else:
        raise ValueError(f"unknown data kind {kind!r}: synthetic, dexycb or ho3d")
    n = len(ds) if limit is None else min(limit, len(ds))
    return [ds[i] for i in range(n)]


def load_hand_model(cfg: TrainConfig):
    from .hand import load_hand

    return load_hand(cfg.model.hand, cfg.data.mano_dir)


def depth_radius(samples) -> float:
    """R of the 2.5D heatmaps: |z - z_root| over joints and object centres of the training data
    (99th percentile, with a 20% margin)."""
    rel = [np.abs(np.concatenate([s.joints3d[:, 2], [s.obj_trans[2]]]) - s.joints3d[0, 2]).max() for s in samples]
    return float(np.percentile(rel, 99) * 1.2)


# ------------------------------------------------------------------------------------------ Algorithm 1 pieces


def perturb(rot: torch.Tensor, trans: torch.Tensor, std_m: float, max_deg: float, gen: torch.Generator):
    """Object translation + N(0, std) per axis and a random rotation about the object's origin
    (uniform over SO(3) for max_deg >= 180, else up to max_deg about a random axis)."""
    b = rot.shape[0]
    noise = torch.randn(b, 3, generator=gen) * std_m
    if max_deg >= 180:
        r = random_rotations(b, gen)
    else:
        from .hand.lbs import axis_angle_to_matrix

        axis = torch.nn.functional.normalize(torch.randn(b, 3, generator=gen), dim=1)
        r = axis_angle_to_matrix(axis * torch.rand(b, 1, generator=gen) * np.deg2rad(max_deg))
    return r @ rot, trans + noise


def group_labels(results, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """From the 3n results of a batch (GROUPS order: predictions, perturbed, ground truth, each in the
    batch's sample order) the simulated SD of each prediction and whether its own ground truth is
    stable: sample i is results[i] and results[2n + i], never another sample's (the reference code
    indexed a shuffled 3n batch with the unshuffled order)."""
    if len(results) != 3 * n:
        raise ValueError(f"expected {3 * n} results for a batch of {n}, got {len(results)}")
    sim_sd = torch.tensor([r.displacement_m if r.status == "ok" else float("nan") for r in results[:n]])
    gt_ok = torch.tensor([r.status == "ok" and bool(r.stable) for r in results[2 * n:]])
    return sim_sd, gt_ok


def stability_mask(pred_sd: torch.Tensor, sim_sd: torch.Tensor, gt_stable: torch.Tensor, threshold_m: float):
    """DeepSimHO's mask: use the stability loss on a sample only if its ground truth is stable and
    DeepSim's prediction and the simulator's label fall on the same side of the threshold."""
    agree = (pred_sd < threshold_m) == (sim_sd < threshold_m)
    return gt_stable & agree & torch.isfinite(sim_sd)


@dataclass
class Pending:
    """A batch whose configurations were sent to the simulator and whose update is still to come."""

    step: int
    indices: list[int]
    verts: torch.Tensor  # (3B, V, 3) the three groups, in GROUPS order
    root: torch.Tensor  # (3B, 3)
    obj_rot: torch.Tensor
    obj_trans: torch.Tensor
    obj_index: torch.Tensor
    futures: list = field(default_factory=list)
    results: list | None = None

    def wait(self, clock: dict) -> list:
        if self.results is None:
            t0 = time.perf_counter()
            self.results = [f.result() for f in self.futures]
            clock["waited_s"] += time.perf_counter() - t0
        return self.results

    def state(self) -> dict:
        return {"step": self.step, "indices": self.indices, "verts": self.verts, "root": self.root,
                "obj_rot": self.obj_rot, "obj_trans": self.obj_trans, "obj_index": self.obj_index,
                "results": [packb(r.to_wire()) for r in self.results]}

    @classmethod
    def from_state(cls, d: dict) -> "Pending":
        p = cls(d["step"], d["indices"], d["verts"], d["root"], d["obj_rot"], d["obj_trans"], d["obj_index"])
        p.results = [SimResult.from_wire(unpackb(r)) for r in d["results"]]
        return p


class Trainer:
    """Holds the models, optimisers and the simulator pool of one run (see :func:`train`)."""

    def __init__(self, cfg: TrainConfig, pool=None, log_fn=None):
        self.cfg = cfg
        self.log = log_fn or (lambda msg: log.info(msg))
        t = cfg.train
        for key, allowed in (("stability_grad", ("deepsim", "finite_difference")),
                             ("stability_grad_to", ("hand_and_object", "object"))):
            if getattr(t, key) not in allowed:
                raise ValueError(f"train.{key} must be {' or '.join(allowed)}, not {getattr(t, key)!r}")
        torch.manual_seed(t.seed)
        self.out = Path(cfg.out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.samples = load_split(cfg, cfg.data.train_split, cfg.data.max_train_samples)
        self.hand = load_hand_model(cfg)
        names = sorted({s.obj_name for s in self.samples})
        self.table = ObjectTable(names, cfg.data.ycb_root, cfg.deepsim.sdf_resolution)
        self.net = BaseNet(self.hand, cfg.model.backbone, cfg.model.image_size, depth_radius(self.samples),
                           cfg.model.deconv_channels, cfg.model.weights_dir, skips=cfg.model.skips)
        self.batcher = Batcher(self.samples, self.table, t.batch_size, cfg.model.image_size, t.seed, t.jitter)
        self.vert_faces = vertex_faces(self.hand.faces, self.hand.n_verts)
        self.deepsim = make_deepsim(cfg.deepsim.variant, feature_dim(self.hand.n_verts), cfg.deepsim.hidden)
        self.opt_base = torch.optim.Adam(self.net.parameters(), lr=t.lr)
        self.opt_sim = torch.optim.Adam(self.deepsim.parameters(), lr=cfg.deepsim.lr)
        self.replay = ReplayBuffer(cfg.deepsim.replay_capacity) if cfg.deepsim.replay_capacity > 0 else None
        self.profile = get_profile(cfg.pool.profile)
        self.topology = self.hand.topology()
        self.pool = pool
        self.labeller = None
        self.step = 0
        self.pending: collections.deque[Pending] = collections.deque()
        self.clock = {"waited_s": 0.0, "wall_s": 0.0}
        self.ae_pred_ema_mm: float | None = None  # DeepSim's running held-out error on predictions (the gate)
        self.history: list[dict] = []

    # ------------------------------------------------------------------ set-up

    def stage(self, step: int) -> str:
        t = self.cfg.train
        if step < t.base_steps:
            return "base"
        if step < t.base_steps + t.warmup_steps:
            return "warmup"
        return "joint"

    @property
    def total_steps(self) -> int:
        t = self.cfg.train
        return t.base_steps + t.warmup_steps + t.joint_steps

    def needs_simulation(self) -> bool:
        t = self.cfg.train
        return t.use_deepsim and (t.warmup_steps + t.joint_steps) > 0

    def attach_pool(self, pool) -> None:
        from .label_cache import CachedLabeller, LabelCache

        self.pool = pool
        pool.add_asset(self.topology)
        for m in self.table.models:
            pool.add_asset(m.as_asset())
        cache = LabelCache(self.cfg.pool.label_cache) if self.cfg.pool.label_cache else None
        self.labeller = CachedLabeller(pool, cache)

    def ik_weights(self) -> None:
        """The IK network is pretrained once per (hand model, IK architecture, steps) on this machine and
        kept in the cache directory (``$DEEPSIMHO_CACHE_DIR/ik``, beside the CoACD decompositions): it
        depends on nothing else, and pretraining costs minutes on a CPU."""
        import hashlib

        from simworker.decompose import default_cache_dir

        shapes = ",".join(f"{k}:{tuple(v.shape)}" for k, v in self.net.ik.state_dict().items())
        arch = hashlib.sha256(shapes.encode()).hexdigest()[:8]
        path = (default_cache_dir() / "ik"
                / f"ik-{self.hand.name}-{self.topology.hash[:12]}-{arch}-{self.cfg.model.ik_steps}.pt")
        if path.is_file():
            self.net.ik.load_state_dict(torch.load(path, weights_only=True))
            return
        self.log(f"pretraining the IK network on random poses of the {self.hand.name} hand ({self.cfg.model.ik_steps} steps)")
        ik = pretrain_ik(self.hand, steps=self.cfg.model.ik_steps, seed=0,
                         log=lambda s, e: self.log(f"  ik step {s}: joint error {1e3 * e:.1f} mm"))
        self.net.ik.load_state_dict(ik.state_dict())
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        torch.save(ik.state_dict(), tmp)
        os.replace(tmp, path)

    # ------------------------------------------------------------------ losses

    def accuracy_loss(self, out: BaseOutput, b: Batch) -> tuple[torch.Tensor, dict]:
        t = self.cfg.train
        corners = self.table.corners[b.obj_index]
        terms = {"hand": mean_distance(out.joints, b.joints) + mean_distance(out.mesh_joints, b.joints)}
        if b.verts is not None:
            terms["hand"] = terms["hand"] + mean_distance(out.verts, b.verts)
        terms["o1"] = corner_loss(corners, out.obj_rot, out.obj_trans, b.obj_rot, b.obj_trans)
        terms["o2"] = symmetric_corner_error(corners, out.obj_rot, out.obj_trans, b.obj_rot, b.obj_trans,
                                             self.table.symmetries[b.obj_index]).mean()
        # logged, not trained on: the rotation error in radians, which shows a rotation head that ignores
        # the image (about 1.3 rad on the synthetic set, that of one constant rotation; docs/stability_gain.md)
        terms["rot"] = symmetric_rotation_error(out.obj_rot.detach(), b.obj_rot,
                                                self.table.symmetries[b.obj_index]).mean()
        pc, gc = (posed_corners(corners, out.obj_rot, out.obj_trans),
                  posed_corners(corners, b.obj_rot, b.obj_trans))
        terms["ordinal"] = ordinal_depth_loss(out.joints[..., 2], pc[..., 2], b.joints[..., 2], gc[..., 2])
        terms["uvd"] = uvd_loss(out.uvd, b.uvd, self.cfg.model.image_size, self.net.depth_radius_m,
                                out.root_depth_m, b.joints[:, 0, 2])
        terms["heatmap"] = heatmap_loss(out.prob_uv, out.prob_z, b.uvd, self.cfg.model.image_size,
                                        self.net.depth_radius_m)
        total = (t.lambda_h * terms["hand"] + t.lambda_o1 * terms["o1"] + t.lambda_o2 * terms["o2"]
                 + t.lambda_d * terms["ordinal"] + t.lambda_uvd * terms["uvd"] + t.lambda_heatmap * terms["heatmap"])
        return total, {k: v.item() for k, v in terms.items()}

    def features(self, verts, root, rot, trans, obj_index):
        return deepsim_features(verts, root, rot, trans, obj_index, self.table.geometry, self.hand.faces,
                                self.vert_faces)

    # ------------------------------------------------------------------ simulation

    def jobs(self, p: Pending) -> list[SimJob]:
        out = []
        for k in range(len(p.obj_index)):
            obj = self.table.models[int(p.obj_index[k])]
            out.append(SimJob(f"{p.step}-{k}", p.verts[k].double().numpy(), self.topology.hash, obj.hash,
                              p.obj_rot[k].double().numpy(), p.obj_trans[k].double().numpy(), self.profile.name,
                              self.profile.hash))
        return out

    def submit(self, step: int, b: Batch) -> Pending:
        """Predict the batch, make the three groups, send them to the simulator."""
        with torch.no_grad():
            self.net.eval()
            out = self.net(b.images, b.K)
            self.net.train()
        gen = torch.Generator().manual_seed(int(np.random.default_rng([self.cfg.train.seed, step, 13]).integers(2**62)))
        prot, ptrans = perturb(out.obj_rot, out.obj_trans, self.cfg.train.perturb_trans_std_m,
                               self.cfg.train.perturb_rot_deg, gen)
        gt_verts = b.verts if b.verts is not None else out.verts  # no mesh ground truth: no gt group label
        p = Pending(step, b.indices,
                    torch.cat([out.verts, out.verts, gt_verts]), torch.cat([out.root, out.root, b.joints[:, 0]]),
                    torch.cat([out.obj_rot, prot, b.obj_rot]), torch.cat([out.obj_trans, ptrans, b.obj_trans]),
                    torch.cat([b.obj_index] * 3))
        jobs = self.jobs(p)
        if self.cfg.train.stability_grad == "finite_difference" and self.stage(step) == "joint":
            for j in jobs[: len(b)]:  # the predictions' gradients drive the ablation's base update
                j.gradient = True
        p.futures = self.labeller.submit_many(jobs)
        return p

    # ------------------------------------------------------------------ updates

    def base_update(self, b: Batch, stability: Pending | None = None) -> dict:
        t = self.cfg.train
        frozen = self.stage(self.step) == "joint" and t.freeze_encoder_in_joint
        if frozen:
            self.net.encoder.eval()
            with torch.no_grad():
                feat = self.net.encode(b.images)
            out = self.net(b.images, b.K, features=feat)
        else:
            out = self.net(b.images, b.K)
        loss, terms = self.accuracy_loss(out, b)
        if t.lambda_contact > 0 and self.stage(self.step) == "joint":
            loss = loss + t.lambda_contact * self.contact_loss(out, b, terms)
        if stability is not None:
            results = stability.results
            n = len(b)
            sim_sd, gt_ok = group_labels(results, n)
            if t.stability_grad == "finite_difference":
                loss = loss + self.fd_stability(out, results[:n], gt_ok, terms)
            else:
                pred_sd = self.predicted_sd(out, b.obj_index)
                mask = stability_mask(pred_sd.detach(), sim_sd, gt_ok, self.profile.stable_threshold_m)
                terms["stability_pred_sd"] = pred_sd.detach().mean().item()
                terms["mask_fraction"] = float(mask.float().mean())
                gated = self.stability_gated()
                terms["stability_gated"] = float(gated)
                if mask.any() and not gated:
                    stab = pred_sd[mask].mean()
                    # |d SD_hat / d q0| over the hand mesh and the object translation: the paper's Figure 4b.
                    grads = torch.autograd.grad(stab, [out.verts, out.obj_trans], retain_graph=True, allow_unused=True)
                    terms["stab_grad_norm"] = float(torch.sqrt(sum(g.square().sum() for g in grads if g is not None)))
                    loss = loss + t.lambda_s * stab
        self.opt_base.zero_grad()
        loss.backward()
        if frozen:
            for prm in self.net.encoder.parameters():
                prm.grad = None
        torch.nn.utils.clip_grad_norm_(self.net.parameters(), t.grad_clip)
        self.opt_base.step()
        terms["loss"] = loss.item()
        return terms

    def predicted_sd(self, out: BaseOutput, obj_index: torch.Tensor) -> torch.Tensor:
        """DeepSim's SD for the base network's output, differentiable to what ``stability_grad_to`` names
        (DeepSim's own weights are held)."""
        self.deepsim.requires_grad_(False)
        verts, root = self.stability_hand(out)
        try:
            return self.deepsim.predict_sd(self.features(verts, root, out.obj_rot, out.obj_trans, obj_index))
        finally:
            self.deepsim.requires_grad_(True)

    def stability_hand(self, out: BaseOutput) -> tuple[torch.Tensor, torch.Tensor]:
        """The hand mesh and root the physical terms see: detached with ``stability_grad_to=object``, so the
        hand is held where the accuracy losses put it."""
        if self.cfg.train.stability_grad_to == "object":
            return out.verts.detach(), out.root.detach()
        return out.verts, out.root

    def contact_loss(self, out: BaseOutput, b: Batch, terms: dict) -> torch.Tensor:
        """relu(gap + contact_margin_m) averaged over the ground-truth-stable rows, where gap (m) is the
        nearest predicted hand vertex's signed distance to the predicted object (see the config)."""
        t = self.cfg.train
        stable = torch.tensor([bool(s) for s in b.gt_stable])
        verts, _ = self.stability_hand(out)
        gap = object_sdf_at(verts, out.obj_rot, out.obj_trans, b.obj_index, self.table.geometry).min(dim=1).values
        terms["contact_lost"] = float(((gap > 0) & stable).float().mean())
        return (torch.relu(gap + t.contact_margin_m) * stable).sum() / stable.sum().clamp(min=1)

    def stability_gated(self) -> bool:
        """Whether the stability loss pauses now: DeepSim's running error on new predictions is over
        ``stability_gate_ae_mm`` (see the config)."""
        gate = self.cfg.train.stability_gate_ae_mm
        return gate > 0 and (self.ae_pred_ema_mm is None or self.ae_pred_ema_mm > gate)

    def fd_stability(self, out: BaseOutput, results, gt_ok: torch.Tensor, terms: dict) -> torch.Tensor:
        """The ablation: the simulator's own finite-difference gradient of SD with respect to the
        initial object position and rotation, applied through a surrogate whose gradient it is."""
        t = self.cfg.train
        g = torch.tensor(np.stack([r.grad_obj if r.grad_obj is not None else np.full(6, np.nan) for r in results]),
                         dtype=out.obj_trans.dtype)
        mask = gt_ok & torch.isfinite(g).all(dim=1)
        terms["stab_grad_norm"] = float(g[mask].norm(dim=1).mean()) if mask.any() else float("nan")
        terms["mask_fraction"] = float(mask.float().mean())
        if not mask.any():
            return out.obj_trans.sum() * 0.0
        m = out.obj_rot.detach().transpose(1, 2) @ out.obj_rot  # identity now; its tangent is the local rotation
        omega = 0.5 * torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], dim=1)
        surrogate = (g[:, :3] * out.obj_trans).sum(1) + (g[:, 3:] * omega).sum(1)
        return t.lambda_s * surrogate[mask].mean()

    def deepsim_update(self, p: Pending) -> dict:
        """DeepSim learns from the batch's fresh labels (all three groups), then, with replay, from
        ``replay_updates`` minibatches of the labels kept from earlier batches. Its error is measured on
        the fresh labels before it learns from them: a held-out error, what the stability loss will meet."""
        ds = self.cfg.deepsim
        results = p.results
        ok = torch.tensor([r.status == "ok" for r in results])
        if not ok.any():
            return {"deepsim_loss": float("nan")}
        with torch.no_grad():
            feats = self.features(p.verts, p.root, p.obj_rot, p.obj_trans, p.obj_index)[ok]
        targets = SimTargets.from_results([r for r, k in zip(results, ok) if k], p.obj_rot[ok].numpy(),
                                          p.obj_trans[ok].numpy())
        n = len(p.indices)
        with torch.no_grad():
            err = (self.deepsim.predict_sd(feats) - targets.displacement_m.clamp(max=SD_CLAMP_M)).abs()
        is_pred = ok.nonzero()[:, 0] < n  # rows of the predictions group among the ok ones
        loss = self.deepsim_step(feats, targets)
        if self.replay is not None:
            self.replay.add(feats, targets)
            gen = torch.Generator().manual_seed(int(np.random.default_rng([self.cfg.train.seed, p.step, 29])
                                                    .integers(2**62)))
            for _ in range(ds.replay_updates):
                self.deepsim_step(*self.replay.sample(ds.replay_batch, gen))
        sd = torch.tensor([r.displacement_m if r.status == "ok" else float("nan") for r in results])
        ae_pred_mm = 1e3 * err[is_pred].mean().item() if is_pred.any() else float("nan")
        if np.isfinite(ae_pred_mm):
            a = self.cfg.train.stability_gate_ema
            prev = self.ae_pred_ema_mm
            self.ae_pred_ema_mm = ae_pred_mm if prev is None else (1 - a) * prev + a * ae_pred_mm
        ema = float("nan") if self.ae_pred_ema_mm is None else self.ae_pred_ema_mm
        return {"deepsim_loss": loss, "deepsim_ae_mm": 1e3 * err.mean().item(),
                "deepsim_ae_pred_mm": ae_pred_mm, "deepsim_ae_pred_ema_mm": ema,
                "sim_sd_pred_cm": 100 * float(torch.nanmean(sd[:n])),
                "sim_sr_pred": float((sd[:n] < self.profile.stable_threshold_m).float().mean())}

    def deepsim_step(self, feats: torch.Tensor, targets: SimTargets) -> float:
        loss = self.deepsim.loss(feats, targets)
        self.opt_sim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.deepsim.parameters(), self.cfg.train.grad_clip)
        self.opt_sim.step()
        return loss.item()

    # ------------------------------------------------------------------ the loop

    def set_lr(self) -> None:
        lr = self.cfg.train.lr if self.stage(self.step) == "base" else self.cfg.train.joint_lr
        for g in self.opt_base.param_groups:
            g["lr"] = lr

    def run(self, until: int | None = None, metrics=None) -> list[dict]:
        """Train from ``self.step`` to ``until`` (default: the end), checkpointing on the way."""
        t = self.cfg.train
        until = self.total_steps if until is None else min(until, self.total_steps)
        t_start = time.perf_counter()
        while self.step < until:
            stage = self.stage(self.step)
            self.set_lr()
            row = {"step": self.step, "stage": stage}
            if stage == "base" or (stage == "joint" and not t.use_deepsim):
                row.update(self.base_update(self.batcher.batch(self.step)))
            elif t.use_deepsim:
                self.pending.append(self.submit(self.step, self.batcher.batch(self.step)))
                if len(self.pending) > t.lookahead:
                    row.update(self.process(self.pending.popleft()))
            # else: a warm-up step of the baseline, which has no DeepSim to warm up
            self.clock["wall_s"] += time.perf_counter() - t_start
            t_start = time.perf_counter()
            self.step += 1
            row["waited_fraction"] = self.clock["waited_s"] / max(self.clock["wall_s"], 1e-9)
            self.history.append(row)
            if self.step % t.log_every == 0 or self.step == until:
                self.log(self.format_row(row))
                if metrics:
                    metrics(row)
            if t.checkpoint_every and self.step % t.checkpoint_every == 0 and self.step < self.total_steps:
                self.save()
        if self.step >= self.total_steps:
            while self.pending:  # finish the batches still in flight
                p = self.pending.popleft()
                row = {"step": p.step, "stage": self.stage(p.step), "drained": True, **self.process(p)}
                row["waited_fraction"] = self.clock["waited_s"] / max(self.clock["wall_s"], 1e-9)
                self.history.append(row)
        self.save()  # at the end, or where we were told to stop (resume continues from here)
        return self.history

    def process(self, p: Pending) -> dict:
        """The delayed half of a step: its labels are in; update DeepSim, then (joint stage) the base."""
        p.wait(self.clock)
        row = self.deepsim_update(p)
        if self.stage(p.step) == "joint":
            b = self.batcher.batch(p.step)
            row.update(self.base_update(b, p if self.cfg.train.use_deepsim else None))
        return row

    @staticmethod
    def format_row(row: dict) -> str:
        keys = ["loss", "hand", "o2", "rot", "uvd", "deepsim_loss", "deepsim_ae_mm", "deepsim_ae_pred_mm",
                "sim_sd_pred_cm", "mask_fraction", "stability_gated", "stab_grad_norm", "contact_lost"]
        parts = [f"{k}={row[k]:.4g}" for k in keys if k in row]
        return f"step {row['step']:>6} [{row['stage']}] " + " ".join(parts) + f" waited={row['waited_fraction']:.1%}"

    # ------------------------------------------------------------------ checkpoints

    def state(self) -> dict:
        for p in self.pending:
            p.wait(self.clock)
        return {"step": self.step, "config": self.cfg.to_dict(), "net": self.net.state_dict(),
                "deepsim": self.deepsim.state_dict(), "opt_base": self.opt_base.state_dict(),
                "opt_sim": self.opt_sim.state_dict(), "pending": [p.state() for p in self.pending],
                "history": self.history, "clock": self.clock,
                "replay": None if self.replay is None else self.replay.state_dict(),
                "ae_pred_ema_mm": self.ae_pred_ema_mm,
                "depth_radius_m": self.net.depth_radius_m}

    def save(self, path: Path | None = None) -> Path:
        path = path or self.out / "checkpoint.pt"
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        os.replace(tmp, path)
        (self.out / "history.json").write_text(json.dumps(self.history))
        return path

    def load(self, path: Path) -> None:
        d = torch.load(path, weights_only=False)
        self.net.load_state_dict(d["net"])
        self.deepsim.load_state_dict(d["deepsim"])
        self.opt_base.load_state_dict(d["opt_base"])
        self.opt_sim.load_state_dict(d["opt_sim"])
        self.step = d["step"]
        self.pending = collections.deque(Pending.from_state(p) for p in d["pending"])
        self.history = d["history"]
        self.clock = d["clock"]
        self.ae_pred_ema_mm = d.get("ae_pred_ema_mm")
        if self.replay is not None and d.get("replay"):
            self.replay.load_state_dict(d["replay"])


class MetricsPublisher:
    """Training metrics over Zenoh: each logged row is put as JSON on ``deepsimho/<ns>/train/<run>/metrics``,
    and the latest row answers queries there (``trainer status`` shows it)."""

    def __init__(self, session, namespace: str, run_id: str):
        import zenoh

        from protocol import Keys

        self.key = Keys(namespace).train_metrics(run_id)
        self.session = session
        self.latest = {"run_id": run_id}
        self._enc = zenoh.Encoding.APPLICATION_JSON
        self._q = session.declare_queryable(self.key, self._answer)

    def _answer(self, query) -> None:
        with query:
            query.reply(self.key, json.dumps(self.latest), encoding=self._enc)

    def __call__(self, row: dict) -> None:
        self.latest = {"run_id": self.latest["run_id"], **{k: v for k, v in row.items()
                                                          if isinstance(v, (int, float, str))}}
        self.session.put(self.key, json.dumps(self.latest), encoding=self._enc)

    def close(self) -> None:
        self._q.undeclare()


def train(cfg: TrainConfig, resume: bool = True, log_fn=None, until: int | None = None, metrics=None,
          pool=None) -> Trainer:
    """Run (or resume) the configured training; returns the Trainer with its history. ``pool``: an open
    SimPool to use (kept open); by default one is made from ``cfg.pool`` for the run."""
    import re

    from .models.base import default_threads
    from .pool import PoolOptions, SimPool

    default_threads()
    trainer = Trainer(cfg, log_fn=log_fn)
    ckpt = Path(cfg.out_dir) / "checkpoint.pt"
    if resume and ckpt.is_file():
        trainer.load(ckpt)
        trainer.log(f"resumed from {ckpt} at step {trainer.step}")
    else:
        trainer.ik_weights()
    own = pool is None
    try:
        if trainer.needs_simulation():
            if pool is None:
                p = cfg.pool
                pool = SimPool(PoolOptions(namespace=p.namespace, connect=p.connect, zenoh_config=p.zenoh_config,
                                           local_workers=p.local_workers))
            trainer.attach_pool(pool)
        publisher = None
        if pool is not None and metrics is None:
            run_id = re.sub(r"[^A-Za-z0-9_.\-]", "-", f"{cfg.name}-{os.getpid()}")
            publisher = metrics = MetricsPublisher(pool.session, cfg.pool.namespace, run_id)
        trainer.run(until, metrics)
        if publisher is not None:
            publisher.close()
    finally:
        if own and pool is not None:
            pool.close()
    return trainer
