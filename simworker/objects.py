"""An object mesh made ready for simulation: checked, decomposed, with explicit inertial properties.

The object body gets an explicit inertial computed from the watertight mesh at the profile's
density, never from its collision geoms: CoACD pieces overlap, and summing their volumes inflates
the mass (a defect of the reference implementation, docs/facts.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from protocol import ObjectMesh, SimProfile

from . import meshio
from .decompose import PiecesFetcher, convex_pieces


class ObjectMeshError(ValueError):
    """The object mesh cannot be simulated (not finite, not closed, no volume)."""


@dataclass(frozen=True, eq=False)
class PreparedObject:
    hash: str
    name: str
    verts: np.ndarray  # (M, 3) float64, canonical frame, metres
    faces: np.ndarray  # (K, 3) int64, outward-facing
    mass_kg: float
    com_m: np.ndarray  # (3,) canonical frame
    inertia_kgm2: np.ndarray  # (3, 3) about the centre of mass, canonical axes
    pieces: tuple[tuple[np.ndarray, np.ndarray], ...]  # convex pieces (verts, faces)
    piece_msh: tuple[bytes, ...]
    pieces_source: str  # "convex", "cache" or "coacd"
    aabb_min_m: np.ndarray
    aabb_max_m: np.ndarray
    # The convex hull of the mesh as half-spaces n . x + d <= 0 (canonical frame): a point outside it
    # cannot be inside the object (simworker.measure's culling).
    hull_normals: np.ndarray  # (H, 3) unit outward normals
    hull_offsets_m: np.ndarray  # (H,)

    @property
    def n_pieces(self) -> int:
        return len(self.pieces)


def check_object_mesh(verts: np.ndarray, faces: np.ndarray, what: str = "object mesh") -> np.ndarray:
    """Raise ObjectMeshError unless the mesh is finite, closed and consistently wound; return faces
    oriented outwards (flipped when the mesh was wound inwards)."""
    if len(verts) < 4 or len(faces) < 4:
        raise ObjectMeshError(f"{what}: needs at least 4 vertices and 4 faces, got {len(verts)} and {len(faces)}")
    if not np.isfinite(verts).all():
        raise ObjectMeshError(f"{what}: vertices contain NaN or Inf")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ObjectMeshError(f"{what}: face indices out of range [0, {len(verts) - 1}]")
    open_edges = meshio.open_edge_count(faces)
    if open_edges:
        raise ObjectMeshError(
            f"{what}: not watertight ({open_edges} edges not shared by exactly two faces); "
            "repair it first, e.g. with trimesh.repair or manifold3d"
        )
    mesh = meshio.as_trimesh(verts, faces)
    if not mesh.is_winding_consistent:
        raise ObjectMeshError(f"{what}: faces are not consistently wound")
    volume = mesh.volume
    if not abs(volume) > 1e-12:
        raise ObjectMeshError(f"{what}: encloses no volume")
    return faces[:, ::-1].copy() if volume < 0 else faces


def prepare_object(mesh: ObjectMesh, profile: SimProfile, cache_dir: Path | None = None,
                   fetch: PiecesFetcher | None = None) -> PreparedObject:
    faces = check_object_mesh(mesh.verts, mesh.faces)
    verts = mesh.verts
    mp = trimesh.triangles.mass_properties(verts[faces], density=profile.object_density_kgpm3)
    pieces, source = convex_pieces(verts, faces, mesh.hash, profile.decomposition, cache_dir, fetch)
    return PreparedObject(
        hash=mesh.hash,
        name=mesh.name,
        verts=verts,
        faces=faces,
        mass_kg=float(mp["mass"]),
        com_m=np.asarray(mp["center_mass"], np.float64),
        inertia_kgm2=np.asarray(mp["inertia"], np.float64),
        pieces=tuple(pieces),
        piece_msh=tuple(meshio.to_msh(v, f) for v, f in pieces),
        pieces_source=source,
        aabb_min_m=verts.min(axis=0),
        aabb_max_m=verts.max(axis=0),
        **hull_halfspaces(verts),
    )


def hull_halfspaces(verts: np.ndarray) -> dict[str, np.ndarray]:
    """The convex hull's facets as unit normals and offsets (Qhull, via SciPy)."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(np.asarray(verts, np.float64)).equations
    return {"hull_normals": np.ascontiguousarray(eq[:, :3]), "hull_offsets_m": np.ascontiguousarray(eq[:, 3])}
