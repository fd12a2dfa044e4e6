"""A refiner distilled from the search (amortised search, no learned surrogate): while the refiner trains,
the simulator searches around a few of its own training predictions each step (the cross-entropy method
of :mod:`.search`, driving profile only), and where the search made an unstable prediction stable, the
pair (noisy input, searched object pose) joins a buffer; beside the accuracy losses, the refiner learns to
output the searched poses of the buffer's inputs (the mean distance of the object's bounding-box corners,
metres, times ``lambda_d``).

The targets are searched around the refiner's current predictions, not around its inputs: the search's
move is a few millimetres from where the accuracy losses already take the object, so the two terms pull
in nearly the same direction. A search started at step t is consumed at step t + ``lookahead`` (waited for
if not done), so a run is a function of its seed. Labels: ``distill_rows x distill_budget`` per step,
counted in ``RefineRun.labels_used``.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import torch

from trainer.labels.configs import Config
from benchmarks.refinement.refiner import RefinerBatch, posed, refine, refiner_inputs, refiner_update, training_batch
from trainer.refine.search import Rows, Simulator, cem
from trainer.refine.options import SearchOptions


@dataclass
class DistillBuffer:
    """(noisy input, searched object pose) pairs, the oldest dropped beyond ``capacity``."""

    capacity: int
    inputs: list = field(default_factory=list)  # Config of one row each
    rot: list = field(default_factory=list)  # (3, 3) tensors
    trans: list = field(default_factory=list)  # (3,) tensors

    def add(self, noisy: Config, rot: torch.Tensor, trans: torch.Tensor) -> None:
        for i in range(len(noisy)):
            self.inputs.append(noisy.select(slice(i, i + 1)))
            self.rot.append(rot[i])
            self.trans.append(trans[i])
        drop = max(0, len(self.inputs) - self.capacity)
        del self.inputs[:drop], self.rot[:drop], self.trans[:drop]

    def __len__(self) -> int:
        return len(self.inputs)

    def sample(self, k: int, rng: np.random.Generator) -> tuple[Config, torch.Tensor, torch.Tensor]:
        idx = rng.choice(len(self), min(k, len(self)), replace=False)
        return (Config.cat([self.inputs[i] for i in idx]), torch.stack([self.rot[i] for i in idx]),
                torch.stack([self.trans[i] for i in idx]))


def _state(r):
    """The run's distillation state, made on first use: the buffer, the searches in flight, one thread."""
    if not hasattr(r, "distill"):
        r.labels.add_assets(r.topology, *r.table.assets())  # the search's jobs name them by hash
        r.distill = {"buffer": DistillBuffer(r.rc.distill_capacity), "pending": [],
                     "executor": ThreadPoolExecutor(1, thread_name_prefix="distill-search"), "made_stable": 0,
                     "searched": 0}
    return r.distill


def _rows(r, noisy: Config, inputs) -> tuple[Config, Rows]:
    """The first ``distill_rows`` rows of a batch and the refiner's predictions for them, as search rows
    (computed on the training thread: the search's thread never reads the weights being trained)."""
    k = min(r.rc.distill_rows, len(noisy))
    sub = noisy.select(slice(0, k))
    with torch.no_grad():
        pred = refine(r, sub, tuple(x[:k] for x in inputs))
        verts, _, joints = posed(r, pred)
    return sub, Rows.of(verts.numpy(), joints.numpy(), pred.obj_rot.numpy(), pred.obj_trans.numpy(),
                        [r.table.models[int(i)] for i in pred.obj_index])


def search_targets(r, step: int, sub: Config, rows: Rows) -> dict:
    """The search around the predictions ``rows``; the rows it made stable, with their searched object
    poses (the rows whose prediction was stable already, or stayed unstable, are left out)."""
    rc, k = r.rc, len(sub)
    sizes = [rc.distill_budget // rc.distill_rounds] * rc.distill_rounds  # driving simulations only, no finalists
    opts = SearchOptions(budget=sum(sizes) + 2, rounds=rc.distill_rounds, elite=rc.distill_elite, finalists=1,
                         profile=r.profile.name, seed=rc.seed * 1_000_003 + step, chunk=k, parallel_chunks=1)
    found = cem(Simulator(r.labels, rows, r.topology), np.arange(k), opts, sizes=sizes, include_input=True)
    unstable_input = found["drive_input_cost"] >= 100 * r.profile.stable_threshold_m  # cm: the input's SD alone
    made = found["drive_stable"] & unstable_input & (np.abs(found["d"]).sum(1) > 0)
    _, _, rot, trans = rows.moved(np.arange(k), found["d"])
    keep = np.flatnonzero(made)
    return {"noisy": sub.select(torch.from_numpy(keep)), "rot": torch.tensor(rot[keep], dtype=torch.float32),
            "trans": torch.tensor(trans[keep], dtype=torch.float32), "searched": k, "made_stable": len(keep),
            "labels": k * sum(sizes)}


def step_searches(r, step: int, noisy: Config, inputs, last: bool) -> None:
    """Start this step's search; move the searches due (started ``lookahead`` steps ago, or all at the
    last step) into the buffer."""
    st = _state(r)
    sub, rows = _rows(r, noisy, inputs)
    st["pending"].append(st["executor"].submit(search_targets, r, step, sub, rows))
    while st["pending"] and (len(st["pending"]) > r.rc.lookahead or last):
        got = st["pending"].pop(0).result()
        r.labels_used += got["labels"]
        st["searched"] += got["searched"]
        st["made_stable"] += got["made_stable"]
        if got["made_stable"]:
            st["buffer"].add(got["noisy"], got["rot"], got["trans"])
    if last:
        st["executor"].shutdown()


def distill_loss(r, step: int) -> tuple[torch.Tensor | None, dict]:
    """``lambda_d`` times the mean corner distance (m) of the refiner's object pose on a sample of the
    buffer's inputs to their searched poses; None while the buffer is empty."""
    st = _state(r)
    buf = st["buffer"]
    info = {"distill_buffer": len(buf), "distill_made_stable": st["made_stable"], "distill_searched": st["searched"]}
    if not len(buf):
        return None, info
    noisy, rot, trans = buf.sample(r.rc.distill_batch, np.random.default_rng([r.rc.seed, step, 23]))
    out = refine(r, noisy)
    corners = r.table.corners[noisy.obj_index]  # (B, 8, 3), the object's frame
    p = corners @ out.obj_rot.transpose(1, 2) + out.obj_trans[:, None]
    t = corners @ rot.transpose(1, 2) + trans[:, None]
    d = (p - t).norm(dim=-1).mean()
    info["distill_m"] = d.item()
    return r.rc.lambda_d * d, info


def joint(r, start: int, steps: int, on_row=None) -> list[dict]:
    """The distill arm's joint stage (refiner.joint's for the other arms): each step, the search around
    this batch's predictions starts, the one due joins the buffer, and the refiner takes its accuracy
    losses plus the distillation term."""
    history = []
    for step in range(start, start + steps):
        idx, gt, noisy = training_batch(r, step)
        batch = RefinerBatch(idx, gt, noisy, refiner_inputs(r, noisy))
        step_searches(r, step, noisy, batch.inputs, last=step == start + steps - 1)
        row = {"step": step, **refiner_update(r, batch, None, extra=lambda _: distill_loss(r, step))}  # noqa: B023
        history.append(row)
        if on_row:
            on_row(row)
    return history
