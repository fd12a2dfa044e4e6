"""Metrics of one configuration, from its rollout and its geometry. Units: metres.

- SD (``displacement_m``): distance the object's canonical origin moved during the run.
- contact: the simulator found hand-object contacts at the initial pose.
- PD (``penetration_m``): the deepest hand vertex inside the object mesh, as a true (not squared)
  distance, 0 when no vertex is inside. Computed with libigl's exact signed distance to the
  watertight object mesh (pseudonormal sign, negative inside), independent of MuJoCo's hulls.
"""

from __future__ import annotations

import weakref

import igl
import numpy as np

from .objects import PreparedObject

HULL_SLACK_M = 1e-9  # far above the plane test's rounding (~1e-17 m at object scale), far below any depth


def displacement_m(initial_trans: np.ndarray, final_trans: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(final_trans) - np.asarray(initial_trans)))


def penetration_depth_m(
    hand_verts_sim: np.ndarray, obj_rot: np.ndarray, obj_trans: np.ndarray, obj: PreparedObject
) -> float:
    # Into the object's canonical frame: x_obj = R^T (x_sim - t).
    p = (np.asarray(hand_verts_sim, np.float64) - obj_trans) @ obj_rot
    # Only vertices inside the object's bounding box can be inside the object, and of those only the
    # ones inside its convex hull (kept within HULL_SLACK_M of a facet, so that rounding in the plane
    # test never drops a vertex on or just inside the surface). The signed distance of a vertex does
    # not depend on which others are queried, so culling gives the very PD of all vertices.
    inside_box = np.all((p >= obj.aabb_min_m) & (p <= obj.aabb_max_m), axis=1)
    if not inside_box.any():
        return 0.0
    cand = p[inside_box]
    in_hull = (cand @ obj.hull_normals.T + obj.hull_offsets_m <= HULL_SLACK_M).all(axis=1)
    if not in_hull.any():
        return 0.0
    return deepest_inside_m(np.ascontiguousarray(cand[in_hull]), obj)


def deepest_inside_m(q: np.ndarray, obj: PreparedObject) -> float:
    """max(0, -min signed distance) of the points ``q`` (object frame), as libigl's signed distance with
    the pseudonormal sign gives it, without building libigl's tree and normals per call (about 2 ms).

    The object's AABB tree and pseudonormals are built once (:func:`_signing`); the tree's squared
    distances and closest points are the very ones ``igl.signed_distance`` computes, and the sign is that
    of libigl's ``pseudonormal_test`` on them: the face's normal where the closest point lies inside its
    triangle, the edge's (uniform) or the vertex's (angle-weighted) pseudonormal where it lies on one,
    positive where (q - c) . n >= 0. Where the closest point is more than EDGE_CLEARANCE_M from every
    edge, (q - c) is along the face normal and no rounding can flip the sign. A point whose feature or
    sign is within rounding of libigl's thresholds is given to ``igl.signed_distance`` itself."""
    v, f = obj.verts, obj.faces
    signing = _signing(obj)
    sqrd, face, c = signing.tree.squared_distance(v, f, q)
    face = np.asarray(face, np.int64).ravel()
    tri = v[f[face]]  # (N, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    qc = q - c
    dot = np.einsum("ij,ij->i", qc, normal)
    # Distance of c to the edge opposite each corner (libigl's edge k joins corners k+1 and k+2).
    edge = np.stack([_segment_distance(c, tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]) for k in range(3)], axis=1)
    clear = (edge.min(axis=1) > EDGE_CLEARANCE_M) & (sqrd > 0.0) & (dot != 0.0)
    inside = clear & (dot < 0)
    depth = float(np.sqrt(sqrd[inside].max())) if inside.any() else 0.0
    # The others can raise the depth only if they are farther from the surface than it; a point on the
    # surface (sqrd 0) has libigl's sign +1 and adds nothing.
    rest = np.flatnonzero(~clear & (sqrd > depth * depth))
    if len(rest) == 0:
        return max(0.0, depth)
    n, ambiguous = signing.pseudonormals(face[rest], c[rest], tri[rest], edge[rest])
    d = np.einsum("ij,ij->i", qc[rest], n)
    ambiguous |= np.abs(d) <= SIGN_RTOL * np.linalg.norm(qc[rest], axis=1) * np.linalg.norm(n, axis=1)
    own = rest[~ambiguous & (d < 0)]
    if len(own):
        depth = max(depth, float(np.sqrt(sqrd[own].max())))
    ask = rest[ambiguous]
    if len(ask):
        sd, _, _, _ = igl.signed_distance(np.ascontiguousarray(q[ask]), v, f,
                                          sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        depth = max(depth, float(-sd.min()))
    return max(0.0, depth)


# libigl's pseudonormal test treats a closest point within 1e-12 of a vertex or an edge (or with a
# barycentric coordinate under 1e-12) as on it; this clearance is far above both.
EDGE_CLEARANCE_M = 1e-9
LIBIGL_EPS_M = 1e-12  # that threshold (pseudonormal_test.cpp)
LIBIGL_MIN_DOUBLE_AREA_M2 = 1e-4  # above it libigl classifies by barycentric coordinates instead
# A distance within this factor of LIBIGL_EPS_M, or a (q - c) . n within this share of |q - c| |n|, is left
# to libigl: our arithmetic may round differently from its there.
EPS_MARGIN = 100.0
SIGN_RTOL = 1e-9


class _Signing:
    """The object's AABB tree and libigl's pseudonormals (face, uniform edge, angle-weighted vertex)."""

    def __init__(self, obj: PreparedObject):
        v, f = obj.verts, obj.faces
        self.tree = igl.AABB()
        self.tree.init(v, f)
        self.faces = f
        self.face_n = igl.per_face_normals(v, f)
        self.vert_n = igl.per_vertex_normals(v, f, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_ANGLE)
        self.edge_n, _, self.emap = igl.per_edge_normals(v, f, igl.PER_EDGE_NORMALS_WEIGHTING_TYPE_UNIFORM)
        self.big = np.asarray(igl.doublearea(v, f)).ravel() > LIBIGL_MIN_DOUBLE_AREA_M2

    def pseudonormals(self, face, c, tri, edge) -> tuple[np.ndarray, np.ndarray]:
        """libigl's normal for closest points ``c`` on faces ``face`` (triangles ``tri``; ``edge`` (N, 3):
        distances to the edge opposite each corner), and where that choice is within rounding."""
        corner, edge = np.linalg.norm(c[:, None, :] - tri, axis=2), edge.copy()  # (N, 3) each
        at_corner, on_edge = corner < LIBIGL_EPS_M, edge < LIBIGL_EPS_M

        def near(d):
            return ((d >= LIBIGL_EPS_M / EPS_MARGIN) & (d <= LIBIGL_EPS_M * EPS_MARGIN)).any(axis=1)

        big = self.big[face]
        if big.any():  # libigl's other branch: a barycentric coordinate <= eps puts c on that feature
            b = np.asarray(igl.barycentric_coordinates(np.ascontiguousarray(c[big]), *(
                np.ascontiguousarray(tri[big, j]) for j in range(3))))
            small = b <= LIBIGL_EPS_M
            two = small.sum(axis=1) == 2
            at_corner[big] = two[:, None] & ~small & (np.cumsum(~small, axis=1) == 1)
            on_edge[big] = (small.sum(axis=1) == 1)[:, None] & small
            corner[big], edge[big] = b, b  # for the ambiguity test: b itself near eps
        ambiguous = near(corner) | near(edge)
        n = self.face_n[face].copy()
        k = np.argmax(on_edge, axis=1)  # libigl takes the first edge, then overrides with a corner
        e = on_edge.any(axis=1)
        n[e] = self.edge_n[self.emap[len(self.faces) * k[e] + face[e]]]
        k = np.argmax(at_corner, axis=1)
        a = at_corner.any(axis=1)
        n[a] = self.vert_n[self.faces[face[a], k[a]]]
        return n, ambiguous


_SIGNING: "weakref.WeakKeyDictionary[PreparedObject, _Signing]" = weakref.WeakKeyDictionary()


def _signing(obj: PreparedObject) -> _Signing:
    """The object's tree and pseudonormals, built on first use and kept as long as the object is."""
    s = _SIGNING.get(obj)
    if s is None:
        s = _SIGNING[obj] = _Signing(obj)
    return s


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (N,) of points p to segments ab, all (N, 3)."""
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
