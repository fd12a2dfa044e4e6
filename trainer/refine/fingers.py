"""The fingers as a search space: each finger's curl, through the hand model.

A prediction's fingers are bent by as much as anything else in it (the refinement benchmark's noise:
0.128 rad a joint), and no rigid move of the object or of the hand's root undoes that. The search moves
them in a space of five values, one per finger (thumb, index, middle, ring, little): a curl of ``c``
radians adds ``c`` to every joint of that finger about the joint's flexion axis, the axis about which the
bone turns towards the palm (the thumb: towards the grasp centre, a point 4 cm in front of the palm). For the procedural hand that
axis is the model frame's +z for the four fingers (bone x palm normal: their flexion, as procedural.py
defines it); the thumb turns towards the grasp centre (opposition). The same construction applies to any hand with MANO's joint tree.

Moves act on the prediction's own vertices: ``verts + (model(pose + curl) - model(pose))``, so a zero
move is the input exactly, whatever the model's fit to it. Joint limits (where the model has them): a
moved joint stays within ``[min(low, input), max(high, input)]``, so a joint inside its limits stays
inside, and one that the input already had outside goes no further out.

Where a PREDICTIONS file carries the hand's parameters (``hand_pose``, ``hand_betas``, ``hand_trans``,
``hand_model``: docs/protocol.md) they are used as they are; where it has only vertices of a known
topology, :func:`fit_articulation` fits the hand model to them (frames: the camera frame, metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

FINGERS = ("thumb", "index", "middle", "ring", "little")
# MANO joint indices of each finger, base to tip (trainer/hand/model.py), and its tip in tip_vertices' order
FINGER_JOINTS = {"thumb": (13, 14, 15), "index": (1, 2, 3), "middle": (4, 5, 6), "ring": (10, 11, 12),
                 "little": (7, 8, 9)}
GRASP_CENTRE_M = 0.04  # the point the fingers curl towards, in front of the palm
N_FINGERS = len(FINGERS)


def _rest(hand) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        rest = hand.rest()
    return rest.joints16[0].double().numpy(), rest.verts[0, hand.tip_vertices].double().numpy()


def palm_frame(hand) -> tuple[np.ndarray, np.ndarray]:
    """(the palm's unit normal, the grasp centre GRASP_CENTRE_M in front of the palm) in the rest frame."""
    j16, _ = _rest(hand)
    wrist = j16[0]
    normal = np.cross(j16[1] - wrist, j16[7] - wrist)  # index base x little base: the palm's normal (right hand)
    normal /= np.linalg.norm(normal)
    if getattr(hand, "side", "right") == "left":
        normal = -normal
    palm = np.mean([wrist, j16[1], j16[4], j16[7], j16[10]], 0)
    return normal, palm + GRASP_CENTRE_M * normal


def flexion_axes(hand) -> np.ndarray:
    """(15, 3) unit flexion axis of MANO joints 1..15 in the model's rest frame (see the module docstring)."""
    j16, tips = _rest(hand)  # tips: thumb, index, middle, ring, little
    normal, centre = palm_frame(hand)
    axes = np.zeros((15, 3))
    for f, name in enumerate(FINGERS):
        chain = FINGER_JOINTS[name]
        for k, j in enumerate(chain):
            child = j16[chain[k + 1]] if k + 1 < len(chain) else tips[f]
            # a finger bends in its own plane, towards the palm; the thumb towards the grasp centre
            a = np.cross(child - j16[j], centre - j16[j] if name == "thumb" else normal)
            axes[j - 1] = a / np.linalg.norm(a)
    return axes


def finger_of_joint() -> np.ndarray:
    """(15,) which finger (index into FINGERS) MANO joint 1..15 belongs to."""
    out = np.zeros(15, int)
    for f, name in enumerate(FINGERS):
        for j in FINGER_JOINTS[name]:
            out[j - 1] = f
    return out


@dataclass
class Articulation:
    """The hand model and every row's parameters: ``pose`` (N, 16, 3) axis-angle (joint 0 global),
    ``betas`` (N, S), ``trans`` (N, 3), such that ``hand(pose, betas, trans)`` is (or fits) the row's mesh;
    ``fit_error_mm`` the mean vertex distance of that fit (0 where the parameters came with the file)."""

    hand: object
    pose: np.ndarray
    betas: np.ndarray
    trans: np.ndarray
    fit_error_mm: np.ndarray

    def __post_init__(self):
        self.axes = torch.tensor(flexion_axes(self.hand), dtype=torch.float64)
        self.finger = torch.tensor(finger_of_joint())
        lim = self.hand.joint_limits
        self.limits = None if lim is None else lim.double()  # (15, 3, 2)
        self._base = None

    def _forward(self, pose: torch.Tensor, i: np.ndarray):
        with torch.no_grad():
            out = self.hand(pose.float(), torch.as_tensor(self.betas[i], dtype=torch.float32),
                            torch.as_tensor(self.trans[i], dtype=torch.float32))
        return out.verts.double().numpy(), out.joints.double().numpy()

    def base(self):
        """(verts, joints) of the model at every row's own parameters, computed once."""
        if self._base is None:
            self._base = self._forward(torch.as_tensor(self.pose), np.arange(len(self.pose)))
        return self._base

    def curled(self, i: np.ndarray, curl: np.ndarray) -> torch.Tensor:
        """(K, 16, 3) the poses of rows ``i`` with each finger curled by ``curl`` (K, 5) radians, within the
        limits (see the module docstring)."""
        base = torch.as_tensor(self.pose[i], dtype=torch.float64)
        c = torch.as_tensor(curl, dtype=torch.float64)[:, self.finger]  # (K, 15)
        fingers = base[:, 1:] + c[..., None] * self.axes
        if self.limits is not None:
            lo = torch.minimum(self.limits[..., 0], base[:, 1:])
            hi = torch.maximum(self.limits[..., 1], base[:, 1:])
            fingers = torch.maximum(torch.minimum(fingers, hi), lo)
        return torch.cat([base[:, :1], fingers], 1)

    def displacement(self, i: np.ndarray, curl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """What curling rows ``i`` by ``curl`` (K, 5) does to the model's (vertices, joints): (K, V, 3) and
        (K, 21, 3) displacements, camera frame, metres."""
        if not np.any(curl):
            n = len(i)
            return np.zeros((n, self.hand.n_verts, 3)), np.zeros((n, 21, 3))
        v, j = self._forward(self.curled(i, curl), i)
        bv, bj = self.base()
        dv, dj = v - bv[i], j - bj[i]
        still = ~np.any(curl, 1)  # rows not curled: exactly unmoved (a batch's float rounding may differ)
        dv[still], dj[still] = 0.0, 0.0
        return dv, dj


    def displacement_torch(self, i: np.ndarray, curl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`displacement` differentiable in ``curl`` (K, 5) float64: (K, V, 3) and (K, 21, 3) float64."""
        out = self.hand(self.curled(i, curl).float(), torch.as_tensor(self.betas[i], dtype=torch.float32),
                        torch.as_tensor(self.trans[i], dtype=torch.float32))
        bv, bj = self.base()
        return out.verts.double() - torch.as_tensor(bv[i]), out.joints.double() - torch.as_tensor(bj[i])


def articulation_of(pred: dict, hand) -> Articulation:
    """The rows' articulation: from the PREDICTIONS file's ``hand_pose``/``hand_betas``/``hand_trans``, or
    fitted to its ``hand_verts``."""
    if "hand_pose" in pred:
        pose = np.asarray(pred["hand_pose"], np.float64).reshape(len(pred["hand_verts"]), 16, 3)
        return Articulation(hand, pose, np.asarray(pred["hand_betas"], np.float64),
                            np.asarray(pred["hand_trans"], np.float64), np.zeros(len(pose)))
    return fit_articulation(hand, pred["hand_verts"])


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations R minimising |R (src - mean) - (dst - mean)| per row (src (P, 3), dst (N, P, 3))."""
    a = src - src.mean(0)
    b = dst - dst.mean(1, keepdims=True)
    u, _, vt = np.linalg.svd(np.einsum("pi,npj->nij", a, b))
    d = np.sign(np.linalg.det(np.einsum("nij,njk->nik", u, vt)))
    fix = np.ones((len(dst), 3))
    fix[:, 2] = d
    return np.einsum("nji,nj,nkj->nik", vt, fix, u)


def fit_articulation(hand, verts: np.ndarray, steps: int = 200, lr: float = 0.03) -> Articulation:
    """The hand model's parameters that best reproduce ``verts`` (N, V, 3), camera frame: the global
    rotation started from the palm's best rigid fit to the rest pose, then pose, shape and translation by
    Adam on the mean squared vertex distance (the project's own IK, by optimisation), in blocks of
    ROW_BLOCK rows (a row's fit depends on its block alone: a shard of whole blocks fits as the whole set)."""
    from .options import ROW_BLOCK

    verts = np.asarray(verts, np.float64)
    parts = [_fit_block(hand, verts[lo:lo + ROW_BLOCK], steps, lr) for lo in range(0, len(verts), ROW_BLOCK)]
    cat = lambda k: np.concatenate([getattr(p, k) for p in parts])  # noqa: E731
    return Articulation(hand, cat("pose"), cat("betas"), cat("trans"), cat("fit_error_mm"))


def _fit_block(hand, verts: np.ndarray, steps: int, lr: float) -> Articulation:
    from scipy.spatial.transform import Rotation

    verts = np.asarray(verts, np.float64)
    n = len(verts)
    with torch.no_grad():
        rest = hand.rest()
    rest_v = rest.verts[0].double().numpy()
    palm = (hand.parts == 0).numpy()
    r0 = _kabsch(rest_v[palm], verts[:, palm])
    target = torch.tensor(verts, dtype=torch.float32)
    glob = torch.tensor(Rotation.from_matrix(r0).as_rotvec(), dtype=torch.float32).requires_grad_(True)
    fingers = torch.zeros(n, 45, requires_grad=True)
    betas = torch.zeros(n, hand.n_shape, requires_grad=True)
    # translation: the palm's centroid moved onto the prediction's
    t0 = verts[:, palm].mean(1) - np.einsum("nij,j->ni", r0, rest_v[palm].mean(0))
    trans = torch.tensor(t0, dtype=torch.float32).requires_grad_(True)
    opt = torch.optim.Adam([glob, fingers, betas, trans], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        out = hand(torch.cat([glob, fingers], 1), betas, trans)
        loss = (out.verts - target).square().sum(-1).mean() + 1e-7 * betas.square().sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        pose = torch.cat([glob, fingers], 1)
        out = hand(pose, betas, trans)
        err = 1e3 * (out.verts - target).norm(dim=-1).mean(1).double().numpy()
    return Articulation(hand, pose.detach().double().numpy().reshape(n, 16, 3), betas.detach().double().numpy(),
                        trans.detach().double().numpy(), err)

