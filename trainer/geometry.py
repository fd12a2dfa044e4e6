"""Differentiable geometry for the learning side: rotations, an object's signed distance grid, and
signed distances from points to a (deforming) hand mesh.

Units are metres; frames are named in each function. Signed distances are negative inside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


# ----------------------------------------------------------------------------------- rotations


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on two columns (Zhou et al. 2019), columns a1, a2."""
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def random_rotations(n: int, generator: torch.Generator | None = None, dtype=torch.float32) -> torch.Tensor:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = F.normalize(torch.randn(n, 4, generator=generator, dtype=dtype), dim=1)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=1).reshape(n, 3, 3)


# ----------------------------------------------------------------------------------- object SDF


@dataclass
class SDFGrid:
    """Signed distance of a rigid object on a regular grid in its canonical frame.

    ``values`` (D, H, W) with D along z, H along y, W along x, between ``lo`` and ``hi`` (metres).
    Queried with trilinear interpolation (differentiable in the query points); outside the grid the
    distance to the grid box is added, so far points stay positive and grow with distance."""

    values: torch.Tensor
    lo: torch.Tensor  # (3,) x, y, z
    hi: torch.Tensor

    @classmethod
    def from_mesh(cls, verts: np.ndarray, faces: np.ndarray, resolution: int = 64, margin_m: float = 0.03):
        import igl

        verts = np.asarray(verts, np.float64)
        lo = verts.min(0) - margin_m
        hi = verts.max(0) + margin_m
        axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
        zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        pts = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
        sd, _, _, _ = igl.signed_distance(pts, verts, np.asarray(faces, np.int64),
                                          sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
        values = torch.tensor(sd.reshape(resolution, resolution, resolution), dtype=torch.float32)
        return cls(values, torch.tensor(lo, dtype=torch.float32), torch.tensor(hi, dtype=torch.float32))

    def to(self, device) -> "SDFGrid":
        return SDFGrid(self.values.to(device), self.lo.to(device), self.hi.to(device))

    def boundary_min_m(self) -> float:
        """The least distance on the grid box's boundary (its faces' nodes: trilinear interpolation on a
        face stays above them): any point outside the box is at least this plus its distance to the box."""
        v = self.values
        faces = [v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1]]
        return float(min(f.min() for f in faces))

    @property
    def spacing_m(self) -> float:
        return float(((self.hi - self.lo) / (torch.tensor(self.values.shape[::-1]) - 1)).max())

    def query(self, points_obj: torch.Tensor) -> torch.Tensor:
        """(..., 3) points in the object frame -> (...) signed distances."""
        shape = points_obj.shape[:-1]
        p = points_obj.reshape(1, -1, 1, 1, 3)
        lo, hi = self.lo.to(p), self.hi.to(p)
        clamped = torch.max(torch.min(p, hi), lo)
        outside = torch.linalg.norm(p - clamped, dim=-1).reshape(shape)
        grid = 2 * (clamped - lo) / (hi - lo) - 1  # grid_sample wants x, y, z in [-1, 1] for W, H, D
        vol = self.values.to(p)[None, None]
        d = F.grid_sample(vol, grid, mode="bilinear", align_corners=True).reshape(shape)
        return d + outside


@dataclass
class ObjectGeometry:
    """What DeepSim knows about one rigid object: its surface sample and SDF grid (canonical frame)."""

    name: str
    points: torch.Tensor  # (P, 3)
    sdf: SDFGrid


# ----------------------------------------------------------------------------------- points to a hand mesh


def vertex_faces(faces: torch.Tensor, n_verts: int) -> torch.Tensor:
    """(V, max_degree) indices of the faces around each vertex, -1 padded."""
    f = faces.cpu().numpy()
    lists = [[] for _ in range(n_verts)]
    for fi, tri in enumerate(f):
        for v in tri:
            lists[v].append(fi)
    deg = max(len(x) for x in lists)
    out = np.full((n_verts, deg), -1, np.int64)
    for v, x in enumerate(lists):
        out[v, : len(x)] = x
    return torch.as_tensor(out, device=faces.device)


def vertex_fans(faces: torch.Tensor, n_verts: int) -> torch.Tensor:
    """(V, max_degree, 2) the fan of each vertex v: for every face (v, p, q) around it (corners turned so
    that v comes first, winding kept), the pair (p, q), padded with (v, v). The vertex's area-weighted
    normal is then the sum of cross(p - v, q - v) over its fan, the padding adding zeros."""
    f = faces.cpu().numpy()
    fans = [[] for _ in range(n_verts)]
    for a, b, c in f:
        fans[a].append((b, c))
        fans[b].append((c, a))
        fans[c].append((a, b))
    out = np.repeat(np.arange(n_verts)[:, None, None], max(len(x) for x in fans), 1).repeat(2, 2)
    for v, x in enumerate(fans):
        if x:  # a vertex of no face keeps its padding: a zero normal
            out[v, : len(x)] = x
    return torch.as_tensor(out, dtype=torch.long, device=faces.device)


def closest_point_on_triangles(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor):
    """Closest points on triangles (a, b, c) to points p, all (..., 3) broadcast (Ericson, Real-Time
    Collision Detection 5.1.5); returns the points and their barycentric weights (..., 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    eps = 1e-20
    denom = va + vb + vc
    v_f = vb / (denom + eps)
    w_f = vc / (denom + eps)
    bary = torch.stack([1 - v_f - w_f, v_f, w_f], -1)
    # Regions outside the face: vertices then edges (masks are disjoint in the order they are applied).
    t_ab = d1 / (d1 - d3 + eps)
    t_ac = d2 / (d2 - d6 + eps)
    t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6) + eps)
    one, zero = torch.ones_like(d1), torch.zeros_like(d1)
    cases = [
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), torch.stack([1 - t_ab, t_ab, zero], -1)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), torch.stack([1 - t_ac, zero, t_ac], -1)),
        ((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), torch.stack([zero, 1 - t_bc, t_bc], -1)),
        ((d1 <= 0) & (d2 <= 0), torch.stack([one, zero, zero], -1)),
        ((d3 >= 0) & (d4 <= d3), torch.stack([zero, one, zero], -1)),
        ((d6 >= 0) & (d5 <= d6), torch.stack([zero, zero, one], -1)),
    ]
    for mask, value in cases:
        bary = torch.where(mask[..., None], value, bary)
    q = bary[..., :1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
    return q, bary


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B, V, 3) area-weighted vertex normals of (B, V, 3) meshes."""
    tri = verts[:, faces]  # (B, F, 3, 3)
    fn = torch.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
    vn = torch.zeros_like(verts)
    idx = faces.reshape(-1)
    vn.index_add_(1, idx, fn.repeat_interleave(3, dim=1))
    return F.normalize(vn, dim=-1)


def nearest_vertices(points: torch.Tensor, verts: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Distances and indices (B, P, k) of the k nearest of verts (B, V, 3) to points (B, P, 3), nearest
    first. On the CPU a k-d tree per mesh (SciPy), about 2x faster than the full (P, V) distance matrix
    and top-k (30 against 61 ms for 16 batches of 1000 object points and a 1102-vertex hand, 2 cores);
    elsewhere the distance matrix and top-k."""
    if points.device.type != "cpu":
        return torch.cdist(points, verts).topk(k, dim=-1, largest=False)
    from scipy.spatial import cKDTree

    pts, vs = points.detach().double().numpy(), verts.detach().double().numpy()
    d = np.empty((*pts.shape[:2], k))
    idx = np.empty((*pts.shape[:2], k), dtype=np.int64)
    for i in range(len(pts)):
        di, ii = cKDTree(vs[i]).query(pts[i], k=k)
        d[i], idx[i] = di.reshape(-1, k), ii.reshape(-1, k)
    return torch.as_tensor(d, dtype=points.dtype), torch.as_tensor(idx)


def points_to_mesh_signed_distance(points: torch.Tensor, verts: torch.Tensor, faces: torch.Tensor,
                                   vert_faces: torch.Tensor, k: int = 4, max_dist: float | None = None) -> torch.Tensor:
    """Signed distances (B, P) from points (B, P, 3) to closed meshes (B, V, 3) with shared faces.

    The exact point-to-triangle distance is taken over the faces around the ``k`` nearest vertices
    (the nearest face of a closed, reasonably fine mesh is among them), so the cost is O(P k) per
    mesh instead of O(P F). The sign comes from the interpolated vertex normal at the closest point
    (negative inside). With ``max_dist``, points whose nearest vertex is farther than that are given
    +max_dist without the exact computation (callers that clip the distance there lose nothing).
    Differentiable in the points and the vertices."""
    b, p_n = points.shape[:2]
    with torch.no_grad():
        nearest_d, nearest = nearest_vertices(points, verts, k)  # (B, P, k)
        near = nearest_d[..., 0] <= max_dist if max_dist is not None else torch.ones_like(nearest_d[..., 0], dtype=bool)
        bi, pi = torch.nonzero(near, as_tuple=True)
    out = torch.full((b, p_n), float(max_dist) if max_dist is not None else float("inf"),
                     dtype=points.dtype, device=points.device)
    if len(bi) == 0:
        return out
    # Which candidate face is nearest, without autograd: the distance's gradient flows through the chosen
    # face alone, so only that face is computed again with the graph below (the same values and gradients as
    # differentiating all k * deg candidates, in about half the time: docs/benchmarks.md).
    p = points[bi, pi]  # (N, 3)
    with torch.no_grad():
        cand = vert_faces[nearest[bi, pi]].flatten(1)  # (N, k * deg), -1 padded
        valid = cand >= 0
        tri = faces[cand.clamp(min=0)]  # (N, C, 3) vertex ids
        corners = verts[bi[:, None, None], tri]  # (N, C, 3, 3)
        p_c = p[:, None, :]  # (N, 1, 3)
        q, _ = closest_point_on_triangles(p_c, corners[..., 0, :], corners[..., 1, :], corners[..., 2, :])
        best = ((p_c - q) ** 2).sum(-1).masked_fill(~valid, float("inf")).argmin(dim=-1)  # (N,)
        tri_best = tri[torch.arange(len(best), device=points.device), best]  # (N, 3)
    c = verts[bi[:, None], tri_best]  # (N, 3, 3)
    q_best, bary_best = closest_point_on_triangles(p, c[:, 0], c[:, 1], c[:, 2])
    with torch.no_grad():
        vn = vertex_normals(verts, faces)
        n = (vn[bi[:, None], tri_best] * bary_best[..., None]).sum(-2)
        sign = torch.where(((p - q_best) * n).sum(-1) < 0, -1.0, 1.0)
    dist = torch.sqrt(((p - q_best) ** 2).sum(-1) + 1e-12)
    out = out.index_put((bi, pi), (sign * dist).to(out.dtype))
    return out
