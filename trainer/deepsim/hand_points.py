"""A surrogate's view of a hand that does not depend on the mesh: the template's part-labelled surface
points, found on any hand with the same parts (MANO's 16 joints).

A near-field surrogate (trainer/deepsim/nearfield.py) reads the hand as points on its surface: the ones
nearest the object, their normals and how many lie near or inside it. It was trained on one mesh, its
template (the procedural hand's 1102 vertices for the shipped ``default``). Another mesh of a hand with
the same parts (MANO's 778 vertices, a remeshed hand with four times as many, another vertex order) is
read through :class:`HandPoints`: every template point is tied once, per hand topology, to a point of the
other mesh's surface of the same part (a face and its barycentric weights), and a posed mesh gives the
posed template points as those fixed mixtures of its vertices. Linear in the vertices, so gradients flow
through it; the template's own topology is read as it is (no map).

How a template point finds its place (:func:`fit_hand_points`), both hands at a reference pose (the rest
pose where known):

1. the template's 16 part centroids are aligned to the other hand's by a similarity (Umeyama: rotation,
   scale, translation), which carries the template into the other hand's frame and size;
2. each part is then aligned on its own by a few rigid ICP steps (nearest vertices), absorbing a different
   pose of a finger or a different shape;
3. each aligned template point is projected onto the nearest surface point of the other mesh's faces that
   touch the same part.

Frames: any, the same for both meshes; metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

ICP_STEPS = 10  # per-part rigid alignment steps (a few suffice: the similarity already holds the palm)
PROJECTION_CHUNK = 256  # template points projected at once (points x faces tests, bounded memory)


class HandPointsError(ValueError):
    """A hand whose parts do not match the template's, in one line."""


def check_parts(parts: np.ndarray, want: np.ndarray, what: str = "this hand") -> None:
    """HandPointsError unless ``parts`` has exactly the template's part labels (``want``), every one on at
    least one vertex: the check a surrogate makes of a hand instead of its topology."""
    have, need = np.unique(parts), np.unique(want)
    if not np.array_equal(have, need):
        raise HandPointsError(f"{what} has parts {_labels(have)}, the surrogate's hand {_labels(need)} (MANO's 16 "
                              "joints: one label 0..15 per vertex, every label on some vertex)")


def _labels(a: np.ndarray) -> str:
    a = np.asarray(a)
    if len(a) and np.array_equal(a, np.arange(a[0], a[0] + len(a))):
        return f"{a[0]}..{a[-1]}" if len(a) > 1 else str(a[0])
    return "{" + ", ".join(map(str, a[:20])) + (", ..." if len(a) > 20 else "") + "}"


@dataclass
class HandPoints:
    """Template points as fixed mixtures of another mesh's vertices: point t is ``sum_k weights[t, k] *
    verts[corners[t, k]]``. ``parts`` (T,) the template points' part labels; ``distance_m`` (T,) how far
    each aligned template point was from the surface it landed on (a measure of the fit)."""

    corners: torch.Tensor  # (T, 3) long, vertex indices of the other mesh
    weights: torch.Tensor  # (T, 3) float, barycentric, summing to 1
    n_in: int  # the other mesh's vertex count
    parts: np.ndarray
    distance_m: np.ndarray

    @property
    def n_out(self) -> int:
        return len(self.corners)

    def __call__(self, verts: torch.Tensor) -> torch.Tensor:
        """(B, T, 3) the template points of posed meshes ``verts`` (B, n_in, 3); differentiable."""
        if verts.shape[-2] != self.n_in:
            raise ValueError(f"hand_verts must have {self.n_in} vertices, got {tuple(verts.shape)}")
        c, w = self.corners.to(verts.device), self.weights.to(verts)
        return (verts[:, c] * w[None, :, :, None]).sum(2)

    def numpy(self, verts: np.ndarray) -> np.ndarray:
        c, w = self.corners.numpy(), self.weights.double().numpy()
        return (np.asarray(verts)[:, c] * w[None, :, :, None]).sum(2)


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale, R, t) minimising |s R src + t - dst| over corresponding points (Umeyama 1991)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = u @ np.diag(d) @ vt
    s = float((sig * d).sum() / max((a ** 2).sum() / len(src), 1e-30))
    return s, r, md - s * r @ ms


def _rigid(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    _, r, _ = _similarity(src, dst)
    return r, dst.mean(0) - r @ src.mean(0)


def fit_hand_points(template_rest: np.ndarray, template_parts: np.ndarray, rest: np.ndarray, faces: np.ndarray,
                    parts: np.ndarray) -> HandPoints:
    """The template's points (its vertices ``template_rest`` (T, 3) with their ``template_parts``) tied to
    a mesh (``rest`` (V, 3) a reference pose of it, ``faces`` (F, 3), ``parts`` (V,)) with the same part
    labels (see the module docstring). HandPointsError when the parts differ."""
    from scipy.spatial import cKDTree

    from ..geometry import closest_point_on_triangles

    template_rest, rest = np.asarray(template_rest, np.float64), np.asarray(rest, np.float64)
    template_parts, parts, faces = (np.asarray(template_parts), np.asarray(parts), np.asarray(faces, np.int64))
    check_parts(parts, template_parts)
    labels = np.unique(template_parts)
    cen_t = np.stack([template_rest[template_parts == p].mean(0) for p in labels])
    cen = np.stack([rest[parts == p].mean(0) for p in labels])
    s, r, t = _similarity(cen_t, cen)
    aligned = template_rest @ (s * r).T + t
    corners = np.zeros((len(template_rest), 3), np.int64)
    weights = np.zeros((len(template_rest), 3))
    distance = np.zeros(len(template_rest))
    for p in labels:
        mine = np.flatnonzero(template_parts == p)
        verts_p = np.flatnonzero(parts == p)
        tree = cKDTree(rest[verts_p])
        pts = aligned[mine]
        for _ in range(ICP_STEPS):  # each part on its own, rigidly, onto the other mesh's part
            _, nn = tree.query(pts)
            rp, tp = _rigid(pts, rest[verts_p[nn]])
            pts = pts @ rp.T + tp
        tri = faces[np.isin(faces, verts_p).any(1)]  # every face that touches the part
        a, b, c = (torch.tensor(rest[tri[:, k]]) for k in range(3))
        for lo in range(0, len(mine), PROJECTION_CHUNK):
            q = torch.tensor(pts[lo:lo + PROJECTION_CHUNK])[:, None]
            near, bary = closest_point_on_triangles(q, a[None], b[None], c[None])
            d = (near - q).norm(dim=-1)  # (chunk, faces)
            best = d.argmin(1)
            rows = mine[lo:lo + PROJECTION_CHUNK]
            k = torch.arange(len(rows))
            corners[rows] = tri[best.numpy()]
            weights[rows] = bary[k, best].numpy()
            distance[rows] = d[k, best].numpy()
    return HandPoints(torch.tensor(corners), torch.tensor(weights, dtype=torch.float32), len(parts),
                      template_parts.copy(), distance)
