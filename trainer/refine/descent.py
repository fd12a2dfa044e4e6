"""DeepSim without the simulator: every sample's move found by following the surrogate's gradient.

The objective is the search's (trainer/refine/search.py), with DeepSim's predicted SD in place of the
simulated one:

    cost = min(SD_hat, the profile's free fall) + the proximity cost of the move (cm)

over the same moves (``--moves``: the object's 6 values, the hand root's 6, the five finger curls through
the hand model), in the same frame. Per sample, batched: Adam on the move, in units of the search's first
spread (3 mm and 0.05 rad for the object, ...), ``descent_steps`` steps of ``descent_lr``, from the input;
the move of the lowest predicted cost seen is the answer, so the answer is never predicted worse than the
input (the input is the first point seen). DeepSim's weights are held; only the move has a gradient.

With no simulation at all this is the paper's promise, a differentiable stand-in for the simulator, used
per sample at test time; with simulations the search starts from its answer (``start="deepsim"``).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ..hand.lbs import axis_angle_to_matrix
from .options import CM, ROW_BLOCK, SearchOptions

DESCENT_CHUNK = ROW_BLOCK  # samples descended together


def move_torch(rows, i: np.ndarray, d: torch.Tensor, opts: SearchOptions):
    """(verts, root, obj_rot, obj_trans, fingers_sq_cm2) of rows ``i`` moved by ``d`` (K, dims) float64,
    differentiable in ``d``: :meth:`trainer.refine.search.Rows.move` in torch."""
    lay = opts.layout
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    rot, trans, c = t(rows.obj_rot[i]), t(rows.obj_trans[i]), t(rows.obj_centre[i])
    centre = torch.einsum("kij,kj->ki", rot, c) + trans
    new_rot = axis_angle_to_matrix(d[:, 3:6]) @ rot
    new_trans = centre + d[:, :3] - torch.einsum("kij,kj->ki", new_rot, c)
    verts, root = t(rows.verts[i]), t(rows.pivot[i])
    fingers_sq = torch.zeros(len(i), dtype=torch.float64)
    curl = lay.curl(d)
    if curl is not None:
        dv, dj = rows.articulation.displacement_torch(i, curl)
        verts = verts + dv
        fingers_sq = (dj ** 2).sum(-1).mean(-1) / CM ** 2
    if lay.root:
        turn, p = axis_angle_to_matrix(d[:, 9:12]), root[:, None]
        shift = p + d[:, None, 6:9]
        verts = torch.einsum("kij,kvj->kvi", turn, verts - p) + shift
        root = shift[:, 0]
    return verts, root, new_rot, new_trans, fingers_sq


def proximity_torch(d: torch.Tensor, opts: SearchOptions, fingers_sq_cm2: torch.Tensor) -> torch.Tensor:
    """:func:`trainer.refine.search.proximity_cm` in torch."""
    sq = (d[:, :3] ** 2).sum(1) + opts.lever_m ** 2 * (d[:, 3:6] ** 2).sum(1)
    if opts.layout.root:
        sq = sq + (d[:, 6:9] ** 2).sum(1) + opts.lever_m ** 2 * (d[:, 9:12] ** 2).sum(1)
    return opts.proximity_weight * sq / CM ** 2 + opts.finger_weight * fingers_sq_cm2


def descend(rows, screen, opts: SearchOptions, idx: np.ndarray | None = None) -> dict:
    """DeepSim's descent of rows ``idx`` (default: all; see the module docstring). Returns per row the
    answer's move ``d`` (N, dims), the predicted cost (cm) and SD (cm) of the input and of the answer
    (``cost_before_cm``, ``cost_after_cm``, ``sd_before_cm``, ``sd_after_cm``), and the seconds it took."""
    idx = np.arange(len(rows.verts)) if idx is None else np.asarray(idx)
    t0 = time.perf_counter()
    parts = [_descend_chunk(rows, screen, opts, idx[lo:lo + DESCENT_CHUNK]) for lo in range(0, len(idx), DESCENT_CHUNK)]
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    out["seconds"] = time.perf_counter() - t0
    screen.count(len(idx) * (opts.descent_steps + 1), out["seconds"])
    return out


def _descend_chunk(rows, screen, opts: SearchOptions, i: np.ndarray) -> dict:
    n, model = len(i), screen.surrogate.model
    scale = torch.as_tensor(opts.sigma0(), dtype=torch.float64)
    z = torch.zeros(n, opts.dims, dtype=torch.float64, requires_grad=True)
    adam = torch.optim.Adam([z], lr=opts.descent_lr)
    obj_index = torch.as_tensor(screen.obj_index[i]).long()
    best_d = torch.zeros(n, opts.dims, dtype=torch.float64)
    best_cost = torch.full((n,), np.inf, dtype=torch.float64)
    best_sd = torch.zeros(n, dtype=torch.float64)
    first_cost = first_sd = None
    for step in range(opts.descent_steps + 1):
        d = z * scale
        verts, root, obj_rot, obj_trans, fingers_sq = move_torch(rows, i, d, opts)
        x = screen.features(verts.float(), root.float(), obj_rot.float(), obj_trans.float(), obj_index)
        sd = torch.clamp(model.predict_sd(x).double() / CM, max=screen.cap_cm)
        cost = sd + proximity_torch(d, opts, fingers_sq)
        with torch.no_grad():
            if first_cost is None:
                first_cost, first_sd = cost.clone(), sd.clone()
            better = cost < best_cost
            best_cost = torch.where(better, cost, best_cost)
            best_sd = torch.where(better, sd, best_sd)
            best_d[better] = d[better]
        if step == opts.descent_steps:
            break
        adam.zero_grad()
        cost.sum().backward()
        adam.step()
    return {"d": best_d.numpy(), "cost_before_cm": first_cost.numpy(), "cost_after_cm": best_cost.numpy(),
            "sd_before_cm": first_sd.numpy(), "sd_after_cm": best_sd.numpy()}
