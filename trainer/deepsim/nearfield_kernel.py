"""The near-field features of :class:`trainer.deepsim.nearfield.NearFieldFeatures` in one compiled pass per
configuration, for scoring many candidates without gradient on the CPU (the search's screen).

The torch implementation runs each step over the whole batch as its own operation (the vertices moved
into the object's frame, the grid looked up, the nearest chosen, the object's points measured against
them), and most of its time goes in writing and reading those intermediate arrays. Here every
configuration is done start to end while its vertices sit in cache, configurations in parallel
(``numba.prange``): the same values to float rounding (tests/test_nearfield_kernel.py), several times
faster. Gradients, other devices and object tables of mixed sizes stay with the torch implementation.

Numba compiles it at the first call of a process (a few seconds; the compiled code is cached beside
this file or in the user's cache directory). Without numba installed, :func:`available` is False and
the torch implementation runs.
"""

from __future__ import annotations

import math
import threading

import numpy as np

try:
    import numba
    from numba import njit, prange
except ImportError:  # pragma: no cover - numba is a dependency of the trainer; the torch path still works
    numba = None

SOFT_COUNT_REACH_M = 0.05  # beyond it a vertex's share of the soft counts is below 1e-20 (nearfield.py's sigmoids)
_LOCK = threading.Lock()  # numba's default threading layer takes one parallel launch at a time


def available() -> bool:
    return numba is not None


if numba is not None:

    @njit(cache=True, fastmath=False, inline="always")
    def _sdf(values, lo, hi, floor, x, y, z, exact):
        """The grid's trilinear value at (x, y, z) plus the distance to its box (as SDFGrid.query); with
        ``exact`` False, outside the box only the bound ``floor`` + that distance (see _sdf_local)."""
        cx = min(max(x, lo[0]), hi[0])
        cy = min(max(y, lo[1]), hi[1])
        cz = min(max(z, lo[2]), hi[2])
        out = math.sqrt((x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2)
        if out > 0.0 and not exact:
            return floor + out
        nz, ny, nx = values.shape
        # grid_sample's align_corners=True: -1..1 onto node 0..n-1
        gx = ((2.0 * (cx - lo[0]) / (hi[0] - lo[0]) - 1.0) + 1.0) * 0.5 * (nx - 1)
        gy = ((2.0 * (cy - lo[1]) / (hi[1] - lo[1]) - 1.0) + 1.0) * 0.5 * (ny - 1)
        gz = ((2.0 * (cz - lo[2]) / (hi[2] - lo[2]) - 1.0) + 1.0) * 0.5 * (nz - 1)
        x0 = min(max(int(math.floor(gx)), 0), nx - 1)
        y0 = min(max(int(math.floor(gy)), 0), ny - 1)
        z0 = min(max(int(math.floor(gz)), 0), nz - 1)
        x1, y1, z1 = min(x0 + 1, nx - 1), min(y0 + 1, ny - 1), min(z0 + 1, nz - 1)
        fx, fy, fz = gx - x0, gy - y0, gz - z0
        c00 = values[z0, y0, x0] * (1 - fx) + values[z0, y0, x1] * fx
        c01 = values[z0, y1, x0] * (1 - fx) + values[z0, y1, x1] * fx
        c10 = values[z1, y0, x0] * (1 - fx) + values[z1, y0, x1] * fx
        c11 = values[z1, y1, x0] * (1 - fx) + values[z1, y1, x1] * fx
        c0 = c00 * (1 - fy) + c01 * fy
        c1 = c10 * (1 - fy) + c11 * fy
        return c0 * (1 - fz) + c1 * fz + out

    @njit(cache=True, fastmath=True, inline="always")
    def _fold_nearest(d2, px, py, pz, cx, cy, cz):
        """d2 = min(d2, |p - c|^2) for the points (px, py, pz) (rows of coordinates) and one point c."""
        for p in range(d2.shape[0]):
            ex, ey, ez = px[p] - cx, py[p] - cy, pz[p] - cz
            d2[p] = min(d2[p], ex * ex + ey * ey + ez * ez)

    @njit(cache=True)
    def _smallest(x, k):
        """The indices of the k smallest values of x, smallest first (a partition, then a sort of k)."""
        thr = np.partition(x, k - 1)[k - 1]
        idx = np.empty(k, np.int64)
        n = 0
        for i in range(x.shape[0]):
            if x[i] < thr:
                idx[n] = i
                n += 1
        for i in range(x.shape[0]):
            if n >= k:
                break
            if x[i] == thr:
                idx[n] = i
                n += 1
        return idx[np.argsort(x[idx], kind="mergesort")]

    @njit(cache=True, parallel=True)
    def _features(base, hand_row, hand_rot, hand_off, root, rot, trans, obj_index, values, lo, hi, floors, points, points_t, normals, descriptors,
                  fans, k_hand, k_obj, n_cand, position_scale, clip_m, distance_scale, fine_m, band_m, out):
        b_all, n_verts = hand_row.shape[0], base.shape[1]
        n_points = points.shape[1]
        n_order = max(k_hand, n_cand)
        for b in prange(b_all):
            o = obj_index[b]
            r, t = rot[b], trans[b]
            # the configuration's hand: its row's vertices turned and shifted (camera frame)
            hand = np.empty((n_verts, 3), np.float32)
            hr, ho, src = hand_rot[b], hand_off[b], base[hand_row[b]]
            for v in range(n_verts):
                for j in range(3):
                    hand[v, j] = hr[j, 0] * src[v, 0] + hr[j, 1] * src[v, 1] + hr[j, 2] * src[v, 2] + ho[j]
            local = np.empty((n_verts, 3), np.float32)
            for v in range(n_verts):
                dx, dy, dz = hand[v, 0] - t[0], hand[v, 1] - t[1], hand[v, 2] - t[2]
                for j in range(3):
                    local[v, j] = dx * r[0, j] + dy * r[1, j] + dz * r[2, j]
            sd = np.empty(n_verts, np.float32)
            below = 0
            for v in range(n_verts):
                sd[v] = _sdf(values[o], lo[o], hi[o], floors[o], local[v, 0], local[v, 1], local[v, 2], False)
                if sd[v] < floors[o]:
                    below += 1
            if below < n_order:  # the bound does not settle the nearest: every vertex looked up
                for v in range(n_verts):
                    sd[v] = _sdf(values[o], lo[o], hi[o], floors[o], local[v, 0], local[v, 1], local[v, 2], True)
            order = _smallest(sd, n_order)
            f = out[b]
            # hand points: position relative to the object (camera axes), distance, normal, flag 1
            for i in range(k_hand):
                v = order[i]
                nx_ = ny_ = nz_ = 0.0
                for j in range(fans.shape[1]):
                    p, q = fans[v, j, 0], fans[v, j, 1]
                    ux, uy, uz = hand[p, 0] - hand[v, 0], hand[p, 1] - hand[v, 1], hand[p, 2] - hand[v, 2]
                    wx, wy, wz = hand[q, 0] - hand[v, 0], hand[q, 1] - hand[v, 1], hand[q, 2] - hand[v, 2]
                    nx_ += uy * wz - uz * wy
                    ny_ += uz * wx - ux * wz
                    nz_ += ux * wy - uy * wx
                norm = max(math.sqrt(nx_ * nx_ + ny_ * ny_ + nz_ * nz_), 1e-12)
                d = sd[v]
                c = i * 9
                for j in range(3):
                    f[c + j] = (hand[v, j] - t[j]) * position_scale
                f[c + 3] = min(max(d, -clip_m), clip_m) * distance_scale
                f[c + 4] = math.tanh(d / fine_m)
                f[c + 5], f[c + 6], f[c + 7] = nx_ / norm, ny_ / norm, nz_ / norm
                f[c + 8] = 1.0
            # object points: squared distance to the nearest of the n_cand nearest vertices (object frame),
            # candidate by candidate over the points' coordinate rows (a loop the compiler vectorises)
            d2 = np.full(n_points, np.inf, np.float32)
            for i in range(n_cand):
                _fold_nearest(d2, points_t[o, 0], points_t[o, 1], points_t[o, 2], local[order[i], 0],
                              local[order[i], 1], local[order[i], 2])
            near_o = _smallest(d2, k_obj)
            for i in range(k_obj):
                p = near_o[i]
                d = math.sqrt(d2[p])
                c = (k_hand + i) * 9
                for j in range(3):
                    f[c + j] = (r[j, 0] * points[o, p, 0] + r[j, 1] * points[o, p, 1] + r[j, 2] * points[o, p, 2]) * position_scale
                    f[c + 5 + j] = r[j, 0] * normals[o, p, 0] + r[j, 1] * normals[o, p, 1] + r[j, 2] * normals[o, p, 2]
                f[c + 3] = min(max(d, -clip_m), clip_m) * distance_scale
                f[c + 4] = math.tanh(d / fine_m)
                f[c + 8] = 0.0
            # per sample: the root's offset, the soft counts, the summed depth, the object's descriptor
            near = inside = depth = 0.0
            for v in range(n_verts):
                if sd[v] > SOFT_COUNT_REACH_M:  # adds below 1e-20 to either count
                    continue
                near += 1.0 / (1.0 + math.exp(-(band_m - sd[v]) / 0.001))
                inside += 1.0 / (1.0 + math.exp(sd[v] / 0.0005))
                depth += max(-sd[v], 0.0)
            g = (k_hand + k_obj) * 9
            for j in range(3):
                f[g + j] = (root[b, j] - t[j]) * position_scale
            f[g + 3], f[g + 4], f[g + 5] = near / 100.0, inside / 100.0, depth * 10.0
            for j in range(4):
                f[g + 6 + j] = descriptors[o, j]


def features(tables: dict, base: np.ndarray, hand_row: np.ndarray, hand_rot: np.ndarray, hand_off: np.ndarray,
             root: np.ndarray, rot: np.ndarray, trans: np.ndarray, obj_index: np.ndarray, k_hand: int, k_obj: int,
             n_cand: int, constants: dict) -> np.ndarray:
    """(B, dim) float32 features of B configurations (camera frame, metres, float32 arrays): configuration b's
    hand is ``hand_rot[b] @ base[hand_row[b]] + hand_off[b]`` (the rows' hands, turned and shifted: a rigid
    move costs no array of moved vertices), its object pose (``rot``, ``trans``) and ``obj_index`` into the
    objects' ``tables`` (NearFieldFeatures.kernel_tables)."""
    b = hand_row.shape[0]
    out = np.zeros((b, (k_hand + k_obj) * 9 + 10), np.float32)
    if b == 0:
        return out
    with _LOCK:
        _features(base, hand_row, hand_rot, hand_off, root, rot, trans, obj_index, tables["values"], tables["lo"],
                  tables["hi"], tables["floors"], tables["points"], tables["points_t"], tables["normals"],
                  tables["descriptors"], tables["fans"], k_hand, k_obj, n_cand, constants["position_scale"],
                  constants["clip_m"], constants["distance_scale"], constants["fine_m"], constants["band_m"], out)
    return out
