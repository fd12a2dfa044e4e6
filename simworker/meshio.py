"""Mesh helpers: MuJoCo's binary ``.msh`` format and checks on triangle meshes.

``.msh`` (MuJoCo's legacy binary mesh) is four int32 counts (vertices, normals, texture
coordinates, faces) followed by float32 vertex coordinates and int32 face indices. Compiling from
it is about twice as fast as from vertex text (docs/facts.md, MuJoCo), and the float32 values are
exactly those MuJoCo stores, so an exported scene reproduces a run bit for bit.
"""

from __future__ import annotations

import struct

import numpy as np
import trimesh


def to_msh(verts: np.ndarray, faces: np.ndarray | None = None) -> bytes:
    v = np.ascontiguousarray(verts, dtype="<f4")
    f = np.zeros((0, 3), "<i4") if faces is None else np.ascontiguousarray(faces, dtype="<i4")
    return struct.pack("<4i", len(v), 0, 0, len(f)) + v.tobytes() + f.tobytes()


def from_msh(data: bytes) -> tuple[np.ndarray, np.ndarray]:
    nv, nn, nt, nf = struct.unpack_from("<4i", data)
    off = 16
    v = np.frombuffer(data, "<f4", 3 * nv, off).reshape(nv, 3)
    off += 4 * (3 * nv + 3 * nn + 2 * nt)
    f = np.frombuffer(data, "<i4", 3 * nf, off).reshape(nf, 3)
    return v.astype(np.float64), f.astype(np.int64)


def open_edge_count(faces: np.ndarray) -> int:
    """Edges not shared by exactly two faces (0 for a closed, edge-manifold mesh)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.count_nonzero(counts != 2))


def as_trimesh(verts: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    return trimesh.Trimesh(np.asarray(verts, np.float64), np.asarray(faces, np.int64), process=False)


def is_convex(verts: np.ndarray, faces: np.ndarray, rel_tol: float = 1e-6) -> bool:
    """A closed mesh is convex when its volume equals its convex hull's."""
    mesh = as_trimesh(verts, faces)
    hull_volume = mesh.convex_hull.volume
    return hull_volume > 0 and abs(hull_volume - abs(mesh.volume)) <= rel_tol * hull_volume
