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
    the pseudonormal sign gives it, without building libigl's tree per call (about 2 ms).

    The object's AABB tree is built once (:func:`_tree`); its squared distances and closest points are
    the very ones ``igl.signed_distance`` computes. Where the closest point lies inside its triangle,
    more than EDGE_CLEARANCE_M from every edge, libigl's pseudonormal test takes that triangle's normal,
    and the sign is that of (q - c) . n, which is +-|q - c| |n| there (q - c is along the normal): no
    rounding can flip it. Every other point (closest point on or near an edge or a vertex, or q on the
    surface) is given to ``igl.signed_distance`` itself."""
    v, f = obj.verts, obj.faces
    sqrd, face, c = _tree(obj).squared_distance(v, f, q)
    tri = v[f[face]]  # (N, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    dot = np.einsum("ij,ij->i", q - c, normal)
    edge = np.min([_segment_distance(c, tri[:, a], tri[:, b]) for a, b in ((0, 1), (1, 2), (2, 0))], axis=0)
    clear = (edge > EDGE_CLEARANCE_M) & (sqrd > 0.0) & (dot != 0.0)
    inside = clear & (dot < 0)
    depth = float(np.sqrt(sqrd[inside].max())) if inside.any() else 0.0
    if not clear.all():
        sd, _, _, _ = igl.signed_distance(np.ascontiguousarray(q[~clear]), v, f,
                                          sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        depth = max(depth, float(-sd.min()))
    return max(0.0, depth)


# libigl's pseudonormal test treats a closest point within 1e-12 of a vertex or an edge (or with a
# barycentric coordinate under 1e-12) as on it; this clearance is far above both.
EDGE_CLEARANCE_M = 1e-9
_TREES: "weakref.WeakKeyDictionary[PreparedObject, igl.AABB]" = weakref.WeakKeyDictionary()


def _tree(obj: PreparedObject) -> "igl.AABB":
    """The object's libigl AABB tree, built on first use and kept as long as the object is."""
    tree = _TREES.get(obj)
    if tree is None:
        tree = _TREES[obj] = igl.AABB()
        tree.init(obj.verts, obj.faces)
    return tree


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances (N,) of points p to segments ab, all (N, 3)."""
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)
