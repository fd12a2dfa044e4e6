"""The stability loss on plain tensors, for any training loop: DeepSim's predicted SD of hand-object
configurations, differentiable with respect to the hand vertices and the object pose.

    from trainer.deepsim import StabilityLoss, object_from_mesh
    from trainer.hand import load_hand

    stability = StabilityLoss("default", hand=load_hand("procedural"), objects=[object_from_mesh(v, f)])
    loss = task_loss + 0.1 * stability(hand_verts, obj_rot, obj_trans)        # metres of predicted SD

Inputs are batches in one frame whose gravity is +y (the OpenCV camera frame of DexYCB and HO3D with
the camera level, the simulator's convention), metres: ``hand_verts`` (B, V, 3), ``obj_rot`` (B, 3, 3)
(object frame -> that frame), ``obj_trans`` (B, 3), ``obj_index`` (B,) into the objects (default: all
the first). The hand root (the wrist joint, which the surrogate reads relative to the object) is
regressed from the vertices by the hand model's joint regressor unless ``root`` (B, 3) is given.

A surrogate answers for any hand with the part labels of the hand it was trained on (MANO's 16 joints):
the shipped ``default`` was trained on the procedural hand, and reads MANO or any remeshed hand with the
same parts through that hand's surface points found on the other mesh (trainer/deepsim/hand_points.py;
``hand`` then needs a rest pose: a hand model has one, a ``protocol.HandTopology`` its ``rest_verts``).
A hand whose parts differ is refused with one line
(:class:`~trainer.deepsim.surrogates.SurrogateError`). A surrogate of its own for another hand is made
with ``trainer bank --hand mano`` and ``trainer fit-surrogate``.

The paper's mask (:func:`stability_mask`) keeps a sample only if its ground truth is stable and DeepSim
and the simulator put its prediction on the same side of the threshold; :class:`StabilityLoss` applies
it when given ``gt_stable`` and ``sim_sd_m``.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
from torch import nn

from ..geometry import SDFGrid
from .models import ObjectGeometry
from .surrogates import Surrogate, SurrogateError, load_surrogate, topology_key

DEFAULT_SDF_RESOLUTION = 48  # the grid the shipped surrogate was trained with (its card says so too)


def object_from_mesh(verts, faces, name: str = "object", sdf_resolution: int = DEFAULT_SDF_RESOLUTION
                     ) -> ObjectGeometry:
    """What DeepSim needs of a rigid object, from its mesh in the object's own frame (metres): a fixed
    area-weighted surface sample and an SDF grid. The mesh must be closed and outward-wound (ValueError
    names what is wrong)."""
    from ..objects.model import make_model

    model = make_model(name, 0, np.asarray(verts, np.float64), np.asarray(faces, np.int64), np.eye(3)[None],
                       "C1", "user")
    return ObjectGeometry(name, torch.tensor(model.surface_points, dtype=torch.float32),
                          SDFGrid.from_mesh(model.verts, model.faces, sdf_resolution))


@contextlib.contextmanager
def frozen(model: nn.Module):
    """``model``'s weights held (no gradient to them) inside the block, as they were after it: the
    stability gradient goes to the configuration, never to DeepSim."""
    was = [p.requires_grad for p in model.parameters()]
    model.requires_grad_(False)
    try:
        yield model
    finally:
        for p, w in zip(model.parameters(), was):
            p.requires_grad_(w)


def stability_mask(pred_sd: torch.Tensor, sim_sd: torch.Tensor, gt_stable: torch.Tensor,
                   threshold_m: float) -> torch.Tensor:
    """DeepSimHO's mask: use the stability loss on a sample only if its ground truth is stable and
    DeepSim's prediction and the simulator's label fall on the same side of the threshold (a label
    that failed, NaN, is never used)."""
    agree = (pred_sd < threshold_m) == (sim_sd < threshold_m)
    return gt_stable.bool() & agree & torch.isfinite(sim_sd)


class Stability(nn.Module):
    """A surrogate for one hand topology and one set of objects: :meth:`sd` and
    :meth:`stable_probability` of batches of configurations, both differentiable in the inputs.

    ``surrogate``: ``"default"``, a checkpoint file, or a loaded :class:`~trainer.deepsim.surrogates.Surrogate`.
    ``hand``: a hand model of ``trainer.hand`` (its faces, part labels and joint regressor), or a
    ``protocol.HandTopology`` (then ``root`` must be passed to every call). ``objects``: a list of
    :func:`object_from_mesh` (or an ObjectTable's ``geometry``)."""

    def __init__(self, surrogate: str | Surrogate = "default", *, hand, objects: list[ObjectGeometry]):
        super().__init__()
        from protocol import HandTopology

        self.surrogate = surrogate if isinstance(surrogate, Surrogate) else load_surrogate(surrogate)
        faces, parts = (np.asarray(_numpy(hand.faces), np.int64), np.asarray(_numpy(hand.parts), np.int64))
        self.surrogate.check_topology(faces, parts)
        if not objects:
            raise SurrogateError("Stability: no objects (give object_from_mesh(verts, faces) for each)")
        want = int(self.surrogate.card.get("sdf_resolution", DEFAULT_SDF_RESOLUTION))
        got = {tuple(g.sdf.values.shape) for g in objects}
        if got != {(want,) * 3}:
            raise SurrogateError(f"surrogate {self.surrogate.name}: trained with SDF grids of {want}^3, "
                                 f"these objects have {sorted(got)}: object_from_mesh(..., sdf_resolution={want})")
        from .nearfield import NearFieldFeatures

        # another mesh than the surrogate's template is read through the template's points on it
        topology = hand if isinstance(hand, HandTopology) else hand.topology()
        points = self.surrogate.hand_points(topology)
        t = self.surrogate.template
        self.features = NearFieldFeatures(list(objects), torch.as_tensor(t.faces), len(t.parts), hand_points=points)
        self.model = self.surrogate.model
        # the root the surrogate reads: the hand's own wrist regressor, else the template's on its points
        reg = getattr(hand, "j_regressor", None)
        if reg is not None:
            weights = torch.as_tensor(_numpy(reg)[0]).float()
        elif points is None:
            weights = torch.as_tensor(t.wrist_weights).float()
        else:  # the template's wrist weights carried onto this mesh's vertices through its points
            w = torch.zeros(topology.n_verts, dtype=torch.float64)
            w.index_add_(0, points.corners.reshape(-1), (torch.as_tensor(t.wrist_weights)[:, None]
                                                         * points.weights.double()).reshape(-1))
            weights = w.float()
        self.register_buffer("root_weights", weights)
        self.threshold_m = self.surrogate.threshold_m

    def _features(self, hand_verts, obj_rot, obj_trans, obj_index, root) -> torch.Tensor:
        b = hand_verts.shape[0]
        n_verts = self.features.n_input_verts
        if hand_verts.ndim != 3 or hand_verts.shape[1:] != (n_verts, 3):
            raise ValueError(f"hand_verts must be (B, {n_verts}, 3), got {tuple(hand_verts.shape)}")
        if obj_rot.shape != (b, 3, 3) or obj_trans.shape != (b, 3):
            raise ValueError(f"obj_rot must be (B, 3, 3) and obj_trans (B, 3) for B = {b}, got "
                             f"{tuple(obj_rot.shape)} and {tuple(obj_trans.shape)}")
        if root is None:
            root = torch.einsum("v,bvc->bc", self.root_weights.to(hand_verts), hand_verts)
        if obj_index is None:
            obj_index = torch.zeros(b, dtype=torch.long, device=hand_verts.device)
        elif int(obj_index.max()) >= len(self.features.objects) or int(obj_index.min()) < 0:
            raise ValueError(f"obj_index must lie in [0, {len(self.features.objects)})")
        return self.features(hand_verts, root, obj_rot, obj_trans, obj_index)

    def sd(self, hand_verts, obj_rot, obj_trans, obj_index=None, root=None) -> torch.Tensor:
        """(B,) predicted simulated displacement of the object, metres."""
        with frozen(self.model):
            return self.model.predict_sd(self._features(hand_verts, obj_rot, obj_trans, obj_index, root))

    def stable_probability(self, hand_verts, obj_rot, obj_trans, obj_index=None, root=None) -> torch.Tensor:
        """(B,) the class head's probability that the simulator calls the configuration stable."""
        with frozen(self.model):
            return torch.sigmoid(self.model.stable_logit(
                self._features(hand_verts, obj_rot, obj_trans, obj_index, root)))

    def forward(self, hand_verts, obj_rot, obj_trans, obj_index=None, root=None) -> torch.Tensor:
        return self.sd(hand_verts, obj_rot, obj_trans, obj_index, root)


class StabilityLoss(Stability):
    """The mean predicted SD (metres) over a batch, or over the samples the paper's mask keeps when
    ``gt_stable`` (B,) and ``sim_sd_m`` (B,, the simulator's SD of these very configurations) are given;
    ``gt_stable`` alone keeps the ground-truth-stable samples. Zero (with a gradient of zero) when no
    sample is kept."""

    def forward(self, hand_verts, obj_rot, obj_trans, obj_index=None, root=None, *, gt_stable=None,
                sim_sd_m=None) -> torch.Tensor:
        sd = self.sd(hand_verts, obj_rot, obj_trans, obj_index, root)
        keep = torch.ones_like(sd, dtype=torch.bool)
        if gt_stable is not None:
            keep = torch.as_tensor(gt_stable, device=sd.device).bool()
            if sim_sd_m is not None:
                keep = stability_mask(sd.detach(), torch.as_tensor(sim_sd_m, device=sd.device, dtype=sd.dtype),
                                      keep, self.threshold_m)
        elif sim_sd_m is not None:
            raise ValueError("sim_sd_m goes with gt_stable: the paper's mask needs both")
        if not keep.any():
            return sd.sum() * 0.0
        return sd[keep].mean()


# ------------------------------------------------------------------------------------------ what the trainers share


def predicted_sd(model: nn.Module, features, verts, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
    """(B,) DeepSim's SD of configurations, differentiable to them, DeepSim's weights held: what
    Algorithm 1's stability term and the refinement benchmark's are made of."""
    with frozen(model):
        return model.predict_sd(features(verts, root, obj_rot, obj_trans, obj_index))


def pose_gradient_norms(model: nn.Module, features, verts, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
    """(B,) |d SD_hat / d (object position, body-frame rotation tangent)| per sample, the hand held: the
    same six variables as the simulator's finite-difference gradient (``simworker.run.fd_gradient``:
    position, then the free joint's body-frame rotation), so the two norms compare (the paper's Figure 4b)."""
    trans = obj_trans.detach().requires_grad_(True)
    omega = torch.zeros_like(trans, requires_grad=True)
    zero = torch.zeros_like(omega[:, 0])
    skew = torch.stack([torch.stack([zero, -omega[:, 2], omega[:, 1]], -1),
                        torch.stack([omega[:, 2], zero, -omega[:, 0]], -1),
                        torch.stack([-omega[:, 1], omega[:, 0], zero], -1)], 1)
    rot = obj_rot.detach() @ (torch.eye(3, dtype=skew.dtype, device=skew.device) + skew)  # R exp([w]x) to first order
    sd = predicted_sd(model, features, verts.detach(), root.detach(), rot, trans, obj_index)
    g_t, g_w = torch.autograd.grad(sd.sum(), [trans, omega])
    return torch.cat([g_t, g_w], dim=1).norm(dim=1)


def fd_surrogate(grad_obj: list, obj_rot: torch.Tensor, obj_trans: torch.Tensor, cap: float | None = None):
    """The finite-difference ablation: the simulator's gradient of SD with respect to the initial object
    position and body-frame rotation (``grad_obj``: per sample a (6,) array, None where there is none)
    applied through a surrogate whose gradient it is: ``g_t . t + g_w . w`` with ``w`` the tangent of the
    rotation at the current one. Returns (surrogate (B,), the gradients' norms (B,) float64, which rows
    have one (B,) bool). The norms are taken in float64: FD gradients
    can overflow float32; with ``cap`` each is scaled to at most that norm (unclipped FD turned the
    refiner's weights to NaN)."""
    raw = np.stack([g if g is not None else np.full(6, np.nan) for g in grad_obj]).astype(np.float64)
    norm = np.linalg.norm(raw, axis=1)
    finite = np.isfinite(norm)
    scale = np.ones_like(norm) if cap is None else np.minimum(1.0, cap / np.maximum(norm, 1e-300))
    with np.errstate(invalid="ignore"):  # inf * 0 in the rows np.where drops
        g = torch.tensor(np.where(finite[:, None], raw * scale[:, None], 0.0), dtype=obj_trans.dtype,
                         device=obj_trans.device)
    m = obj_rot.detach().transpose(1, 2) @ obj_rot  # the identity now; its tangent is the local rotation
    omega = 0.5 * torch.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], dim=1)
    return (g[:, :3] * obj_trans).sum(1) + (g[:, 3:] * omega).sum(1), norm, finite


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


__all__ = ["Stability", "StabilityLoss", "fd_surrogate", "frozen", "object_from_mesh", "pose_gradient_norms", "predicted_sd",
           "stability_mask", "topology_key"]
