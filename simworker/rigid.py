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


class KabschFits:
    """Kabsch fits of K reference point sets onto posed copies of them, all at once: the sets padded to
    the largest with a mask. A padded row adds exact zeros to every sum, so each fit is the one-set fit's
    arithmetic."""

    def __init__(self, refs: list[np.ndarray]):
        k, n = len(refs), max(len(r) for r in refs)
        self.mask = np.zeros((k, n, 1))
        self.ref = np.zeros((k, n, 3))
        for j, r in enumerate(refs):
            self.ref[j, :len(r)], self.mask[j, :len(r)] = r, 1.0
        self.count = np.array([len(r) for r in refs], np.float64)[:, None]
        self.centre = self.ref.sum(axis=1) / self.count
        self.centred_t = np.swapaxes((self.ref - self.centre[:, None]) * self.mask, 1, 2)

    def pad(self, sets: list[np.ndarray]) -> np.ndarray:
        """(K, N, 3) of K point sets, each as long as its reference."""
        out = np.zeros_like(self.ref)
        for j, p in enumerate(sets):
            out[j, :len(p)] = p
        return out

    def fit(self, posed: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Rotations (K, 3, 3), translations (K, 3) and the largest vertex residual of the fits onto
        ``posed`` (K, N, 3, padded rows zero)."""
        cp = posed.sum(axis=1) / self.count
        rots = _kabsch_rotations(self.centred_t @ ((posed - cp[:, None]) * self.mask))
        ts = cp - np.einsum("kij,kj->ki", rots, self.centre)
        fitted = self.ref @ np.swapaxes(rots, 1, 2) + ts[:, None]
        return rots, ts, float((np.abs(fitted - posed) * self.mask).max())


def kabsch_many(refs: list[np.ndarray], poseds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch for many point sets at once: rotations (K, 3, 3) and translations (K, 3)."""
    fits = KabschFits(refs)
    rots, ts, _ = fits.fit(fits.pad(poseds))
    return rots, ts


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
        self.leaves = np.flatnonzero((self.child < 0).all(axis=1))
        self.leaves = self.leaves[np.argsort(self.geom[self.leaves], kind="stable")]
        self.leaf_geoms = self.geom[self.leaves]
        # Inner nodes grouped by depth, so that one level is refitted at once from the one below it.
        depth = np.zeros(num, int)
        for k in range(num):
            depth[self.child[k][self.child[k] >= 0]] = depth[k] + 1
        inner = np.flatnonzero((self.child >= 0).any(axis=1))
        self.levels = []
        for d in sorted(set(depth[inner].tolist()), reverse=True):
            nodes = inner[depth[inner] == d]
            a, b = self.child[nodes, 0].copy(), self.child[nodes, 1].copy()
            a[a < 0], b[b < 0] = b[a < 0], a[b < 0]
            self.levels.append((nodes, a, b))

    def refit(self, geom_rot: np.ndarray) -> None:
        """``geom_rot``: (G, 3, 3) rotation matrices in the body frame of the leaves' geoms, in the order of
        ``self.leaf_geoms`` (the geoms this body's tree holds, by geom id)."""
        m = self.model
        g = self.leaf_geoms
        # Each leaf: its geom's box (geom frame) in the inertial frame.
        rot = np.einsum("ji,kjl->kil", self.rot_i, geom_rot)
        centre = np.einsum("kij,kj->ki", rot, m.geom_aabb[g, :3]) + (m.geom_pos[g] - self.pos_i) @ self.rot_i
        half = np.einsum("kij,kj->ki", np.abs(rot), m.geom_aabb[g, 3:])
        lo, hi = np.empty((len(self.nodes), 3)), np.empty((len(self.nodes), 3))
        lo[self.leaves], hi[self.leaves] = centre - half, centre + half
        for nodes, a, b in self.levels:  # deepest inner nodes first; b is a where a node has one child
            lo[nodes] = np.minimum(lo[a], lo[b])
            hi[nodes] = np.maximum(hi[a], hi[b])
        m.bvh_aabb[self.nodes, :3] = (lo + hi) / 2
        m.bvh_aabb[self.nodes, 3:] = (hi - lo) / 2


def quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    return mat.reshape(3, 3)


class RigidHandScene:
    def __init__(self, profile: SimProfile, obj: PreparedObject, parts: HandParts, rest_verts: np.ndarray):
        self.parts = parts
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
        # the parts' rows of the tree's leaves, in the tree's order
        self.leaf_part = np.array([int(np.flatnonzero(self.geom_ids == g)[0]) for g in self.hand_bvh.leaf_geoms])
        # every part's fit at once: its vertices' indices padded as KabschFits pads the reference parts
        self.fits = KabschFits([np.asarray(rest_verts[idx], np.float64) for idx in parts.vert_index])
        self.pad_index = np.zeros(self.fits.mask.shape[:2], np.int64)
        for j, idx in enumerate(parts.vert_index):
            self.pad_index[j, :len(idx)] = idx

    def part_poses(self, hand_verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Where the part geoms (``geom_ids``) go for ``hand_verts``, in the hand body's frame:
        positions (K, 3), quaternions (K, 4), and the largest vertex fit residual in metres. Changes
        nothing (the Warp backend places the parts of many configurations at once with it)."""
        rots, ts, residual = self.fits.fit(np.asarray(hand_verts, np.float64)[self.pad_index] * self.fits.mask)
        pos = (rots @ self.ref_geom_pos[:, :, None])[:, :, 0] + ts  # as rots[k] @ pos[k], bit for bit
        quats = np.empty((len(self.geom_ids), 4))
        quat_r = np.zeros(4)
        for k in range(len(self.geom_ids)):
            mujoco.mju_mat2Quat(quat_r, rots[k].ravel())
            mujoco.mju_mulQuat(quats[k], quat_r, self.ref_geom_quat[k])
        return pos, quats, residual

    def pose(self, hand_verts: np.ndarray) -> float:
        """Move every part onto ``hand_verts``; return the largest vertex fit residual in metres."""
        pos, quats, residual = self.part_poses(hand_verts)
        self.model.geom_pos[self.geom_ids] = pos
        self.model.geom_quat[self.geom_ids] = quats
        self.hand_bvh.refit(np.stack([quat_to_mat(q) for q in quats[self.leaf_part]]))
        return residual


def _kabsch_rotations(h: np.ndarray) -> np.ndarray:
    """The proper rotations (K, 3, 3) of Kabsch's method from the cross-covariances ``h`` (K, 3, 3)."""
    u, _, vt = np.linalg.svd(h)
    v, ut = np.swapaxes(vt, 1, 2), np.swapaxes(u, 1, 2)
    d = np.sign(np.linalg.det(v @ ut))
    d[d == 0] = 1.0
    v[:, :, 2] *= d[:, None]
    return v @ ut
