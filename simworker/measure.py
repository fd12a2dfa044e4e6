"""Metrics of one configuration, from its rollout and its geometry. Units: metres.

- SD (``displacement_m``): distance the object's canonical origin moved during the run.
- contact: the simulator found hand-object contacts at the initial pose.
- PD (``penetration_m``): the deepest hand vertex inside the object mesh, as a true (not squared)
  distance, 0 when no vertex is inside. Computed with libigl's exact signed distance to the
  watertight object mesh (pseudonormal sign, negative inside), independent of MuJoCo's hulls.
"""

from __future__ import annotations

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
    # not depend on which others are queried, so culling gives the very PD of all vertices; when none
    # is left, libigl (about 2 ms per call to build its tree, whatever the number of points) is not called.
    inside_box = np.all((p >= obj.aabb_min_m) & (p <= obj.aabb_max_m), axis=1)
    if not inside_box.any():
        return 0.0
    cand = p[inside_box]
    in_hull = (cand @ obj.hull_normals.T + obj.hull_offsets_m <= HULL_SLACK_M).all(axis=1)
    if not in_hull.any():
        return 0.0
    sd, _, _, _ = igl.signed_distance(
        np.ascontiguousarray(cand[in_hull]), obj.verts, obj.faces,
        sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL,
    )
    return float(max(0.0, -sd.min()))
