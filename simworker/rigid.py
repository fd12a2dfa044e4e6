"""The fast mode: compile a scene once per (hand topology, object, profile) and move rigid parts.

Each hand part's shape is taken once from the topology's reference pose (``rest_verts``); for a
configuration we fit the rigid motion (Kabsch) that takes the reference part onto the posed part and
move the part's geom there. This is exact when parts move rigidly and approximate where skinning
deforms a part near a joint; ``fit_residual_m`` says by how much, and benchmarks/sim_throughput.py
measures the disagreement with the exact mode.

MuJoCo builds a bounding-volume hierarchy of each body's geoms at compile time, in the body's
inertial frame, and its midphase prunes geom pairs with it. Moving geoms inside the static hand body
leaves that hierarchy stale (contacts are silently missed), so after every move we refit the hand
body's boxes bottom-up from the moved geoms' boxes: same tree, boxes that bound the geoms again.
MuJoCo sorts the contacts it finds by geom pair, so the tree's shape never changes the results.
"""

from __future__ import annotations

import mujoco
import numpy as np

from protocol import SimProfile

from .hand import HandParts
from .objects import PreparedObject
from .scene import HAND_BODY, build_scene, part_mesh_name


def kabsch_many(refs: list[np.ndarray], poseds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch for many point sets at once: rotations (K, 3, 3) and translations (K, 3)."""
    cr = np.stack([r.mean(axis=0) for r in refs])
    cp = np.stack([p.mean(axis=0) for p in poseds])
    h = np.stack([(r - a).T @ (p - b) for r, p, a, b in zip(refs, poseds, cr, cp)])
    u, _, vt = np.linalg.svd(h)
    v, ut = np.swapaxes(vt, 1, 2), np.swapaxes(u, 1, 2)
    d = np.sign(np.linalg.det(v @ ut))
    d[d == 0] = 1.0
    v[:, :, 2] *= d[:, None]
    rot = v @ ut
    return rot, cp - np.einsum("kij,kj->ki", rot, cr)


class BodyBVH:
    """Refit one body's compiled bounding-volume hierarchy after its geoms moved in the body frame.

    Node boxes are (centre, half-size) in the body's inertial frame (``body_ipos``/``body_iquat``),
    the frame MuJoCo's midphase tests them in; a leaf bounds its geom's local box, an inner node the
    union of its children."""

    def __init__(self, model: mujoco.MjModel, body: int):
        self.model, self.body = model, body
        adr, num = int(model.body_bvhadr[body]), int(model.body_bvhnum[body])
        self.nodes = np.arange(adr, adr + num)
        self.child = model.bvh_child[adr:adr + num]  # indices relative to adr, -1 for none
        self.geom = model.bvh_nodeid[adr:adr + num]
        if np.any((self.child >= 0) & (self.child <= np.arange(num)[:, None])):
            raise RuntimeError("unexpected BVH layout: a child precedes its parent")
        self.rot_i = quat_to_mat(model.body_iquat[body])
        self.pos_i = model.body_ipos[body].copy()

    def refit(self, geom_rot: dict[int, np.ndarray]) -> None:
        """``geom_rot``: geom id -> its rotation matrix in the body frame (all leaf geoms)."""
        m = self.model
        n = len(self.nodes)
        lo, hi = np.empty((n, 3)), np.empty((n, 3))
        leaves = np.flatnonzero((self.child < 0).all(axis=1))
        g = self.geom[leaves]
        # Each leaf: its geom's box (geom frame) in the inertial frame.
        rot = np.einsum("ji,kjl->kil", self.rot_i, np.stack([geom_rot[int(x)] for x in g]))
        centre = np.einsum("kij,kj->ki", rot, m.geom_aabb[g, :3]) + (m.geom_pos[g] - self.pos_i) @ self.rot_i
        half = np.einsum("kij,kj->ki", np.abs(rot), m.geom_aabb[g, 3:])
        lo[leaves], hi[leaves] = centre - half, centre + half
        for k in range(n - 1, -1, -1):  # children come after their parents
            kids = [c for c in self.child[k] if c >= 0]
            if kids:
                lo[k] = lo[kids].min(axis=0)
                hi[k] = hi[kids].max(axis=0)
        m.bvh_aabb[self.nodes, :3] = (lo + hi) / 2
        m.bvh_aabb[self.nodes, 3:] = (hi - lo) / 2


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    return mat.reshape(3, 3)


class RigidHandScene:
    def __init__(self, profile: SimProfile, obj: PreparedObject, parts: HandParts, rest_verts: np.ndarray):
        self.parts = parts
        self.ref_part_verts = [np.asarray(rest_verts[idx], np.float64) for idx in parts.vert_index]
        meshes = [(label, rest_verts[idx], f) for label, idx, f in zip(parts.labels, parts.vert_index, parts.faces)]
        self.scene = build_scene(profile, obj, meshes)
        self.model = self.scene.compile()
        self.data = mujoco.MjData(self.model)
        self.hand_bvh = BodyBVH(self.model, mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, HAND_BODY))
        self.geom_ids = np.array(
            [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, part_mesh_name(lb)) for lb in parts.labels]
        )
        self.ref_geom_pos = self.model.geom_pos[self.geom_ids].copy()
        self.ref_geom_quat = self.model.geom_quat[self.geom_ids].copy()

    def part_poses(self, hand_verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Where the part geoms (``geom_ids``) go for ``hand_verts``, in the hand body's frame:
        positions (K, 3), quaternions (K, 4), and the largest vertex fit residual in metres. Changes
        nothing (the Warp backend places the parts of many configurations at once with it)."""
        posed = [hand_verts[idx] for idx in self.parts.vert_index]
        rots, ts = kabsch_many(self.ref_part_verts, posed)
        residual = max(float(np.abs(r @ rot.T + t - p).max())
                       for r, rot, t, p in zip(self.ref_part_verts, rots, ts, posed))
        pos, quats = np.empty((len(self.geom_ids), 3)), np.empty((len(self.geom_ids), 4))
        quat_r = np.zeros(4)
        for k in range(len(self.geom_ids)):
            pos[k] = rots[k] @ self.ref_geom_pos[k] + ts[k]
            mujoco.mju_mat2Quat(quat_r, rots[k].ravel())
            mujoco.mju_mulQuat(quats[k], quat_r, self.ref_geom_quat[k])
        return pos, quats, residual

    def pose(self, hand_verts: np.ndarray) -> float:
        """Move every part onto ``hand_verts``; return the largest vertex fit residual in metres."""
        pos, quats, residual = self.part_poses(hand_verts)
        self.model.geom_pos[self.geom_ids] = pos
        self.model.geom_quat[self.geom_ids] = quats
        self.hand_bvh.refit({int(g): quat_to_mat(q) for g, q in zip(self.geom_ids, quats)})
        return residual
