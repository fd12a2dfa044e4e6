"""DeepSimHO's Algorithm 1, as one loop: :func:`algorithm_1`. Its steps are the functions below it.

The stages, by step (``[train]`` in the configuration):

0. ``base`` (``base_steps``): the base network on the accuracy losses alone. The paper starts from a
   pretrained base network (ArtiBoost); on the synthetic CPU configuration it is trained here.
1. ``warmup`` (``warmup_steps``): DeepSim alone, learning from simulator labels of three groups per
   batch: the base network's predictions, perturbed predictions (object translation + N(0, 5 cm) per
   axis and a random rotation) and the ground truth.
2. ``joint`` (``joint_steps``): Algorithm 1. Per batch: label the three groups, update DeepSim on all of
   them, then update the base network with the accuracy losses plus lambda_s times DeepSim's predicted
   SD on the samples whose ground truth is stable and where DeepSim and the simulator agree about the
   stability threshold. The image encoder is frozen in this stage. With ``use_deepsim=False`` the same
   stage trains on the accuracy losses alone (the paper's "w/o DeepSim" baseline).

No waiting: a batch's labels are requested ``lookahead`` steps before they are used, so the workers
simulate while the optimiser works; the batch carries the stage decided at its own step. Randomness is
drawn from generators seeded by (seed, step), so a run stopped at a checkpoint and resumed continues
exactly as if it had not stopped (:class:`TrainState` is all that changes between steps, besides the
networks, the optimisers and DeepSim's replay buffer).
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from protocol import STATUS_OK, SimResult, packb, unpackb

from .batches import Batch
from .device import autocast
from .factory import Run
from .randomness import perturb, step_generator  # noqa: F401  (the trainer's names for them)
from .losses import accuracy_loss, accuracy_terms
from ..models.base import BaseOutput
from ..deepsim import stability
from ..deepsim.models import SD_CLAMP_M, SimTargets, object_sdf_at
from ..deepsim.stability import stability_mask
from ..labels.jobs import jobs_of
from ..labels.repairs import collect

BASE, WARMUP, JOINT = "base", "warmup", "joint"
GROUPS = ("pred", "perturbed", "gt")  # the three label groups of a batch, in this order


def stage_at(t, step: int) -> str:
    """The stage of ``step`` under the ``[train]`` section ``t``."""
    if step < t.base_steps:
        return BASE
    return WARMUP if step < t.base_steps + t.warmup_steps else JOINT


# ------------------------------------------------------------------------------------------ state


@dataclass(eq=False)
class Pending:
    """A batch whose three groups went to the simulator and whose updates are still to come."""

    step: int
    stage: str
    # what the caller needs back with the labels (the image trainer's Batch, rebuilt from (seed, step)
    # after a resume; not saved); nothing here reads it
    batch: object
    verts: torch.Tensor  # (3B, V, 3) the three groups, in GROUPS order
    root: torch.Tensor  # (3B, 3)
    obj_rot: torch.Tensor
    obj_trans: torch.Tensor
    obj_index: torch.Tensor
    futures: list = field(default_factory=list)
    # the labeller and the jobs of the futures (not saved): the results are settled by the audit's repairs
    labels: object = None
    jobs: list = field(default_factory=list)
    results: list[SimResult] | None = None
    features: torch.Tensor | None = None  # DeepSim's features of the 3B configurations, once computed; not saved

    @property
    def n(self) -> int:
        """Samples per group."""
        return len(self.obj_index) // len(GROUPS)

    def wait(self, clock: dict) -> list[SimResult]:
        if self.results is None:
            t0 = time.perf_counter()
            self.results = collect(self.labels, self.jobs, self.futures)
            clock["waited_s"] += time.perf_counter() - t0
            clock["labels"] = clock.get("labels", 0) + len(self.results)
            clock["sim_s"] = clock.get("sim_s", 0.0) + sum(r.worker_s for r in self.results)
        return self.results

    def state_dict(self) -> dict:
        return {"step": self.step, "stage": self.stage, "indices": self.batch.indices, "verts": self.verts.cpu(),
                "root": self.root.cpu(), "obj_rot": self.obj_rot.cpu(), "obj_trans": self.obj_trans.cpu(),
                "obj_index": self.obj_index.cpu(), "results": [packb(r.to_wire()) for r in self.results]}

    @classmethod
    def from_state_dict(cls, d: dict, run: Run) -> "Pending":
        stage = d.get("stage") or stage_at(run.cfg.train, d["step"])  # checkpoints before "stage" was saved
        dev = run.device  # saved on any device, resumed on this run's
        return cls(d["step"], stage, run.batch(d["step"]), d["verts"].to(dev), d["root"].to(dev),
                   d["obj_rot"].to(dev), d["obj_trans"].to(dev), d["obj_index"].to(dev),
                   results=[SimResult.from_wire(unpackb(r)) for r in d["results"]])


@dataclass(eq=False)
class TrainState:
    """What changes from step to step besides the weights: the step, the batches in flight, the rows
    logged so far, the time spent (and waited for labels), and the stability gate's running error."""

    step: int = 0
    pending: collections.deque = field(default_factory=collections.deque)
    history: list[dict] = field(default_factory=list)
    clock: dict = field(default_factory=lambda: {"waited_s": 0.0, "wall_s": 0.0})
    ae_pred_ema_mm: float | None = None  # DeepSim's running error on new predictions (the gate)

    @property
    def waited_fraction(self) -> float:
        return self.clock["waited_s"] / max(self.clock["wall_s"], 1e-9)

    def feed(self, workers: int | None) -> dict:
        """Whether the simulation keeps up: the labels per second the trainer consumed, the ones it would
        consume if it never waited, the worker seconds a label costs, and the worker cores that rate needs
        (``workers``: how many there are now, None when unknown)."""
        c = self.clock
        labels, wall = c.get("labels", 0), c["wall_s"]
        if not labels or wall <= 0:
            return {}
        busy = max(wall - c["waited_s"], 1e-9)
        per_label_s = c.get("sim_s", 0.0) / labels
        out = {"labels_per_s": labels / wall, "labels_per_s_unwaited": labels / busy,
               "worker_s_per_label": per_label_s, "workers_needed": labels / busy * per_label_s}
        if workers is not None:
            out["workers"] = workers
        return out


# ------------------------------------------------------------------------------------------ the loop


def algorithm_1(run: Run, state: TrainState, until: int, on_row: Callable[[dict], None],
                checkpoint: Callable[[], None]) -> None:
    """Train from ``state.step`` to ``until``: every step's row goes to ``on_row``, ``checkpoint()`` is
    called every ``checkpoint_every`` steps. When the last step is reached, the batches still in flight
    are finished too."""
    t = run.cfg.train
    tick = time.perf_counter()
    while state.step < until:
        step = state.step
        stage = stage_at(t, step)  # decided once; a batch in flight keeps its own
        for g in run.opt_base.param_groups:
            g["lr"] = t.lr if stage == BASE else t.joint_lr
        row = {"step": step, "stage": stage}
        if stage == BASE or (stage == JOINT and not t.use_deepsim):
            row.update(base_update(run, state, run.batch(step), stage))  # the accuracy losses alone
        elif t.use_deepsim:
            # q0 = f(I): predict this step's batch and send its three groups to the simulator
            state.pending.append(request_labels(run, step, stage, run.batch(step)))
            if len(state.pending) > t.lookahead:
                # the oldest batch's labels are in: DeepSim learns from them, then the base network
                row.update(learn_from_labels(run, state, state.pending.popleft()))
        # else: a warm-up step of the baseline, which has no DeepSim to warm up
        now = time.perf_counter()
        state.clock["wall_s"] += now - tick
        tick = now
        state.step += 1
        close_row(run, state, row)
        state.history.append(row)
        on_row(row)
        if t.checkpoint_every and state.step % t.checkpoint_every == 0 and state.step < run.total_steps:
            checkpoint()
    if state.step >= run.total_steps:
        while state.pending:  # finish the batches still in flight
            p = state.pending.popleft()
            row = {"step": p.step, "stage": p.stage, "drained": True, **learn_from_labels(run, state, p)}
            now = time.perf_counter()
            state.clock["wall_s"] += now - tick  # the wait for these labels is part of the run's time too
            tick = now
            close_row(run, state, row)
            state.history.append(row)
            on_row(row)


def close_row(run: Run, state: TrainState, row: dict) -> None:
    """A step's row gets the run's device and whether the simulation keeps up (:meth:`TrainState.feed`)."""
    row["waited_fraction"] = state.waited_fraction
    row.update(state.feed(pool_workers(run)), device=str(run.device))
    row.update(pool_audit(run))


def pool_workers(run: Run) -> int | None:
    """How many simulation workers the run's pool sees now (None without a pool)."""
    pool = getattr(run.labels, "pool", None)
    return len(pool.workers) if pool is not None and hasattr(pool, "workers") else None


def pool_audit(run: Run) -> dict:
    """The pool's audit so far (trainer/labels/audit.py), as row fields: labels audited, the answers' agreement
    (same stable side, |dSD| p95), disagreements, quarantined workers, extra simulations in % of labels."""
    pool = getattr(run.labels, "pool", None)
    a = pool.stats().get("audit") if pool is not None and hasattr(pool, "stats") else None
    if not a:
        return {}
    out = {"audit_audited": a["audited"], "audit_disagreed": a["disagreed"], "audit_quarantined": len(a["quarantined"]),
           "audit_cost_pct": a["cost_pct"]}
    if a["same_side_fraction"] is not None:
        out.update(audit_same_side=a["same_side_fraction"], audit_dsd_p95_mm=1e3 * a["dsd_p95_m"])
    return out


def learn_from_labels(run: Run, state: TrainState, p: Pending) -> dict:
    """The second half of a step whose labels are in: DeepSim learns from them; in the joint stage the
    base network is then updated with the masked stability loss."""
    p.wait(state.clock)
    row = deepsim_update(DeepSimLearner.of_run(run), state, p)
    if p.stage == JOINT:
        row.update(base_update(run, state, p.batch, p.stage, labelled=p))
    return row


# ------------------------------------------------------------------------------------------ labels


def request_labels(run: Run, step: int, stage: str, b: Batch) -> Pending:
    """Predict the batch (eval mode), make the three groups, send them to the simulator."""
    t = run.cfg.train
    with torch.no_grad(), autocast(run.device, run.amp):
        run.net.eval()
        out = run.net(b.images, b.K)
        run.net.train()
    prot, ptrans = perturb(out.obj_rot, out.obj_trans, t.perturb_trans_std_m, t.perturb_rot_deg,
                           step_generator(t.seed, step, 13))
    gt_verts = b.verts if b.verts is not None else out.verts  # no mesh ground truth: no gt group label
    p = Pending(step, stage, b, torch.cat([out.verts, out.verts, gt_verts]),
                torch.cat([out.root, out.root, b.joints[:, 0]]), torch.cat([out.obj_rot, prot, b.obj_rot]),
                torch.cat([out.obj_trans, ptrans, b.obj_trans]), torch.cat([b.obj_index] * 3))
    fd = t.stability_grad == "finite_difference" and stage == JOINT
    objs = p.obj_index.tolist()
    jobs = jobs_of([f"{step}-{k}" for k in range(len(objs))], p.verts, run.topology,
                   [run.table.models[i].hash for i in objs], p.obj_rot, p.obj_trans, run.profile,
                   [fd and k < len(b) for k in range(len(objs))])  # the predictions' gradients drive the ablation's update
    p.futures, p.labels, p.jobs = run.labels.submit_many(jobs), run.labels, jobs
    return p


def group_labels(results: list[SimResult], n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """From the 3n results of a batch (GROUPS order: predictions, perturbed, ground truth, each in the
    batch's sample order) the simulated SD of each prediction and whether its own ground truth is
    stable: sample i is results[i] and results[2n + i], never another sample's (the reference code
    indexed a shuffled 3n batch with the unshuffled order)."""
    if len(results) != 3 * n:
        raise ValueError(f"expected {3 * n} results for a batch of {n}, got {len(results)}")
    sim_sd = torch.tensor([r.displacement_m if r.status == STATUS_OK else float("nan") for r in results[:n]])
    gt_ok = torch.tensor([r.status == STATUS_OK and bool(r.stable) for r in results[2 * n:]])
    return sim_sd, gt_ok


# ------------------------------------------------------------------------------------------ DeepSim's update


@dataclass(eq=False)
class DeepSimLearner:
    """What DeepSim's update reads: the network, its input (``features(verts, root, obj_rot, obj_trans,
    obj_index)``), its optimiser, the replay buffer, and the numbers that drive them. The image trainer's
    comes from its Run (:meth:`of_run`); the refinement benchmark makes its own."""

    model: torch.nn.Module
    features: object
    opt: torch.optim.Optimizer
    replay: object  # a ReplayBuffer, or None
    replay_updates: int
    replay_batch: int
    grad_clip: float
    seed: int
    threshold_m: float
    gate_ema: float = 0.2  # the running error's weight of a new batch (the stability gate)
    device: torch.device = torch.device("cpu")

    @classmethod
    def of_run(cls, run: Run) -> "DeepSimLearner":
        ds, t = run.cfg.deepsim, run.cfg.train
        return cls(run.deepsim, run.features, run.opt_sim, run.replay, ds.replay_updates, ds.replay_batch,
                   t.grad_clip, t.seed, run.profile.stable_threshold_m, t.stability_gate_ema, run.device)


def deepsim_update(learner: DeepSimLearner, state: TrainState, p: Pending) -> dict:
    """DeepSim learns from the batch's fresh labels (all three groups), then, with replay, from
    ``replay_updates`` minibatches of the labels kept from earlier batches. Its error is measured on the
    fresh labels before it learns from them: a held-out error, what the stability loss will meet."""
    lr = learner
    results = p.results
    ok = torch.tensor([r.status == STATUS_OK for r in results], device=lr.device)
    if not ok.any():
        return {"deepsim_loss": float("nan")}
    if p.features is None:  # kept on the batch: the mask reads the predictions' rows again
        with torch.no_grad():
            p.features = lr.features(p.verts, p.root, p.obj_rot, p.obj_trans, p.obj_index)
    feats = p.features[ok]
    targets = SimTargets.from_results([r for r in results if r.status == STATUS_OK], p.obj_rot[ok].cpu().numpy(),
                                      p.obj_trans[ok].cpu().numpy()).to(lr.device)
    n = p.n
    with torch.no_grad():
        err = (lr.model.predict_sd(feats) - targets.displacement_m.clamp(max=SD_CLAMP_M)).abs()
    is_pred = ok.nonzero()[:, 0] < n  # rows of the predictions group among the ok ones
    loss = deepsim_step(lr, feats, targets)
    if lr.replay is not None:
        lr.replay.add(feats, targets)
        gen = step_generator(lr.seed, p.step, 29)
        for _ in range(lr.replay_updates):
            deepsim_step(lr, *lr.replay.sample(lr.replay_batch, gen))
    sd = torch.tensor([r.displacement_m if r.status == STATUS_OK else float("nan") for r in results])
    ae_pred_mm = 1e3 * err[is_pred].mean().item() if is_pred.any() else float("nan")
    if np.isfinite(ae_pred_mm):
        a, prev = lr.gate_ema, state.ae_pred_ema_mm
        state.ae_pred_ema_mm = ae_pred_mm if prev is None else (1 - a) * prev + a * ae_pred_mm
    ema = float("nan") if state.ae_pred_ema_mm is None else state.ae_pred_ema_mm
    return {"deepsim_loss": loss, "deepsim_ae_mm": 1e3 * err.mean().item(),
            "deepsim_ae_pred_mm": ae_pred_mm, "deepsim_ae_pred_ema_mm": ema,
            "sim_sd_pred_cm": 100 * float(torch.nanmean(sd[:n])),
            "sim_sr_pred": float((sd[:n] < lr.threshold_m).float().mean())}


def deepsim_step(learner: DeepSimLearner, feats: torch.Tensor, targets: SimTargets) -> float:
    loss = learner.model.loss(feats, targets)
    learner.opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(learner.model.parameters(), learner.grad_clip)
    learner.opt.step()
    return loss.item()


# ------------------------------------------------------------------------------------------ the base network's update


def base_update(run: Run, state: TrainState, b: Batch, stage: str, labelled: Pending | None = None) -> dict:
    """One step of the base network: the accuracy losses, in the joint stage the contact term (when on),
    and, given a ``labelled`` batch, the stability loss (masked DeepSim SD, or the FD ablation).

    In the joint stage the network runs in eval mode (BatchNorm with its running statistics, which no
    longer change): the forward that receives the stability gradient is then the same function of the
    weights as the one whose predictions were simulated (:func:`request_labels`), and with
    ``lookahead=0`` the very same configuration. The physical terms' gradient goes where
    ``stability_grad_to`` says: with ``object``, only to the parameters that move the object alone."""
    t = run.cfg.train
    joint = stage == JOINT
    frozen = joint and t.freeze_encoder_in_joint
    if joint:
        run.net.eval()
    with autocast(run.device, run.amp):  # the convolutions in bf16 with train.amp; the heads are fp32
        if frozen:
            with torch.no_grad():
                feat = run.net.encode(b.images)
            out = run.net(b.images, b.K, features=feat)
        else:
            out = run.net(b.images, b.K)
    terms = accuracy_terms(out, b, run.table, run.cfg.model.image_size, run.net.depth_radius_m)
    loss = accuracy_loss(terms, t)
    row = {k: v.item() for k, v in terms.items()}
    physical = []  # contact and stability: the terms whose gradient stability_grad_to directs
    if t.lambda_contact > 0 and joint:
        physical.append(t.lambda_contact * contact_loss(run, out, b, row))
    if labelled is not None:
        row.update(label_lag(out, labelled, len(b)))
        stab = stability_loss(run, state, out, b, labelled, row)
        if stab is not None:
            physical.append(stab)
    run.opt_base.zero_grad()
    if physical and t.stability_grad_to == "object":
        phys = sum(physical)
        owned = run.net.object_parameters()
        grads = torch.autograd.grad(phys, [prm for prm, _ in owned], retain_graph=True, allow_unused=True)
        loss.backward()
        for (prm, rows), g in zip(owned, grads):
            if g is None:
                continue
            if rows is not None:  # only the object's own rows of a layer it shares with the hand
                keep = torch.zeros_like(g)
                keep[rows] = g[rows]
                g = keep
            prm.grad = g if prm.grad is None else prm.grad + g
        loss = loss + phys.detach()
    else:
        loss = loss + sum(physical) if physical else loss
        loss.backward()
    if frozen:
        for prm in run.net.encoder.parameters():
            prm.grad = None
    torch.nn.utils.clip_grad_norm_(run.net.parameters(), t.grad_clip)
    run.opt_base.step()
    run.net.train()
    row["loss"] = loss.item()
    return row


def label_lag(out: BaseOutput, p: Pending, n: int) -> dict:
    """How far the configuration that receives the gradient is from the one that was simulated (the
    predictions group of ``p``): the mean object translation and hand vertex differences, mm. Zero with
    ``lookahead=0``; with ``lookahead=k``, what k base-network updates moved the predictions."""
    with torch.no_grad():
        return {"label_lag_obj_mm": 1e3 * (out.obj_trans - p.obj_trans[:n]).norm(dim=-1).mean().item(),
                "label_lag_hand_mm": 1e3 * (out.verts - p.verts[:n]).norm(dim=-1).mean().item()}


def stability_loss(run: Run, state: TrainState, out: BaseOutput, b: Batch, p: Pending,
                   row: dict) -> torch.Tensor | None:
    """lambda_s times the stability term of a labelled batch: DeepSim's predicted SD over the masked
    samples (None when no sample passes the mask or the gate is closed), or the finite-difference
    ablation's surrogate. The mask compares DeepSim and the simulator on the same configuration: the one
    that was simulated (``p``), while the gradient flows through the network's current output."""
    t = run.cfg.train
    n = len(b)
    sim_sd, gt_ok = (x.to(run.device) for x in group_labels(p.results, n))
    if t.stability_grad == "finite_difference":
        return t.lambda_s * fd_stability(out, p.results[:n], gt_ok, row)
    pred_sd = predicted_sd(run, out, b.obj_index)
    with torch.no_grad():
        simulated_sd = run.deepsim.predict_sd(simulated_features(run, p, n))
    mask = stability_mask(simulated_sd, sim_sd, gt_ok, run.profile.stable_threshold_m)
    gated = stability_gated(t, state)
    row.update(stability_pred_sd=pred_sd.detach().mean().item(), mask_fraction=float(mask.float().mean()),
               stability_gated=float(gated))
    if not mask.any() or gated:
        return None
    stab = pred_sd[mask].mean()
    row["stab_grad_norm"] = float(pose_gradient_norms(run, out, b.obj_index)[mask].mean())
    return t.lambda_s * stab


def pose_gradient_norms(run: Run, out: BaseOutput, obj_index: torch.Tensor) -> torch.Tensor:
    """(B,) the per-sample norm of DeepSim's gradient with respect to the object's pose (FD's variables)."""
    return stability.pose_gradient_norms(run.deepsim, run.features, out.verts, out.root, out.obj_rot, out.obj_trans,
                                         obj_index)


def simulated_features(run: Run, p: Pending, n: int) -> torch.Tensor:
    """DeepSim's features of the first ``n`` (the predictions') configurations that were simulated."""
    if p.features is not None:
        return p.features[:n]
    with torch.no_grad():
        return run.features(p.verts[:n], p.root[:n], p.obj_rot[:n], p.obj_trans[:n], p.obj_index[:n])


def stability_gated(t, state: TrainState) -> bool:
    """Whether the stability loss pauses now: DeepSim's running error on new predictions is over
    ``stability_gate_ae_mm`` (see the configuration)."""
    gate = t.stability_gate_ae_mm
    return gate > 0 and (state.ae_pred_ema_mm is None or state.ae_pred_ema_mm > gate)


def stability_hand(run: Run, out: BaseOutput) -> tuple[torch.Tensor, torch.Tensor]:
    """The hand mesh and root the physical terms see: detached with ``stability_grad_to=object``, so the
    hand is held where the accuracy losses put it."""
    if run.cfg.train.stability_grad_to == "object":
        return out.verts.detach(), out.root.detach()
    return out.verts, out.root


def predicted_sd(run: Run, out: BaseOutput, obj_index: torch.Tensor) -> torch.Tensor:
    """DeepSim's SD for the base network's output, differentiable to what ``stability_grad_to`` names
    (DeepSim's own weights are held)."""
    verts, root = stability_hand(run, out)
    return stability.predicted_sd(run.deepsim, run.features, verts, root, out.obj_rot, out.obj_trans, obj_index)


def contact_loss(run: Run, out: BaseOutput, b: Batch, row: dict) -> torch.Tensor:
    """relu(gap + contact_margin_m) averaged over the ground-truth-stable rows, where gap (m) is the
    nearest predicted hand vertex's signed distance to the predicted object (see the configuration)."""
    stable = torch.tensor([bool(s) for s in b.gt_stable], device=out.verts.device)
    verts, _ = stability_hand(run, out)
    gap = object_sdf_at(verts, out.obj_rot, out.obj_trans, b.obj_index, run.table.geometry).min(dim=1).values
    row["contact_lost"] = float(((gap > 0) & stable).float().mean())
    return (torch.relu(gap + run.cfg.train.contact_margin_m) * stable).sum() / stable.sum().clamp(min=1)


def fd_stability(out: BaseOutput, results: list[SimResult], gt_ok: torch.Tensor, row: dict) -> torch.Tensor:
    """The ablation: the simulator's own finite-difference gradient of SD with respect to the initial
    object position and rotation, applied through a surrogate whose gradient it is (unweighted)."""
    surrogate, norm, finite = stability.fd_surrogate([r.grad_obj for r in results], out.obj_rot, out.obj_trans)
    mask = gt_ok & torch.as_tensor(finite, device=gt_ok.device)
    row["stab_grad_norm"] = float(norm[mask.cpu().numpy()].mean()) if mask.any() else float("nan")  # per sample, 6-D
    row["mask_fraction"] = float(mask.float().mean())
    if not mask.any():
        return out.obj_trans.sum() * 0.0
    return surrogate[mask].mean()
