"""DeepSim surrogates with the problem's physics in their shape: near-field contact features, the label's
symmetry, a two-headed output.

What the label depends on is the contact: which hand vertices touch or enter the object, where they are
relative to the object's origin and to gravity, and which way the surfaces face there. The paper's MLP
reads all 4V + 4P raw values at once and stays near a constant's error at 10^4 labels (docs/deepsim_learning.md).
These surrogates read the near field instead:

- :class:`NearFieldFeatures`: the ``k_hand`` hand vertices nearest the object (by the object's signed
  distance) and the ``k_obj`` object surface points nearest the hand, each with its position relative to
  the object's origin, its distance to the other surface (linear in the near field and a fine tanh code of
  the first millimetres), its outward surface normal and a flag (hand or object); plus per sample the hand
  root relative to the object, soft counts of the hand vertices within 5 mm and inside, and the object's
  extents and volume (no identity: a surrogate runs on objects it was not trained on). Positions stay
  in the camera frame's orientation, so gravity is +y for the network. Every
  value is differentiable in the hand vertices and the object pose (the choice of the nearest points is
  not: it is piecewise constant).
- The symmetry: SD does not change when the whole configuration turns about the gravity axis (or moves:
  positions are relative to the object already). Training turns every sample's features by a random
  angle about +y (``augment``): exact in physics, and in floats for the training profile to the
  stable side and to 1 mm for 98% of grasps (docs/facts.md, tests/test_surrogate.py).
- :class:`PointSD` (``point``): a PointNet over the near-field points (a shared per-point MLP, max and
  mean pooled) with the per-sample values, then a head with two outputs: the log of SD + 1 mm (L1, so the
  conditional median, which is what a per-sample absolute error rewards) and the logit of "stable"
  (binary cross-entropy with a class weight).
- :class:`SummarySD` (``summary``): a small MLP over about 40 summary values of the same near field (soft
  histograms of both distance sets, their soft minima, the penetration sums, contact-weighted centroids),
  the same two heads.

Both take the layout of :class:`NearFieldFeatures` as one flat tensor, so DeepSim's replay buffer and the
trainer's updates handle them like the paper's variants.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from protocol import DEEPSIMHO_V1

from ..geometry import vertex_fans
from .models import SD_CLAMP_M, SD_SOFTPLUS_BETA, DeepSimBase, ObjectGeometry, SimTargets

# The near-field features' own scales, not models.py's (DeepSim's features, the same values today): the shipped
# surrogates were fitted on these (the compiled pass reads them through KERNEL_CONSTANTS), so they change only
# with new surrogates, whatever DeepSim's features do.
POSITION_SCALE = 10.0  # metres -> decimetres: a hand spans about +-1
DISTANCE_CLIP_M = 0.05
DISTANCE_SCALE = 20.0  # the clipped distance -> [-1, 1]
FINE_DISTANCE_M = 0.003  # tanh(d / 3 mm): resolves the first millimetres of contact
CONTACT_BAND_M = 0.005  # "near" for the soft counts
POINT_CHANNELS = 9  # position (3), distance linear and fine (2), normal (3), is-hand (1)
SD_EPS_M = 0.001  # the regression head predicts log(SD + 1 mm)
STABLE_THRESHOLD_M = DEEPSIMHO_V1.stable_threshold_m  # the class head's label (every profile's threshold)
NEAR_CANDIDATES = 64  # hand vertices nearest the object that the object side measures against
N_GLOBAL = 10  # per-sample values after the points (NearFieldFeatures)
K_HAND = 48  # near-field hand vertices a surrogate reads
K_OBJ = 48  # near-field object points
KERNEL_CONSTANTS = {"position_scale": POSITION_SCALE, "clip_m": DISTANCE_CLIP_M, "distance_scale": DISTANCE_SCALE,
                    "fine_m": FINE_DISTANCE_M, "band_m": CONTACT_BAND_M}


def object_descriptor(geometry: ObjectGeometry) -> torch.Tensor:
    """(4,) what the object is, whatever its name: the extents of its surface sample in its own frame
    (decimetres) and its volume in litres (from the SDF grid's inside cells; the mass at the
    simulator's density of 1000 kg/m^3 is that many kilograms)."""
    p = geometry.points
    extents = (p.max(0).values - p.min(0).values) * POSITION_SCALE
    v = geometry.sdf.values
    cell = (geometry.sdf.hi - geometry.sdf.lo) / (torch.tensor(v.shape[::-1], dtype=v.dtype, device=v.device) - 1)
    litres = (v < 0).sum() * cell.prod() * 1000.0
    return torch.cat([extents.float(), litres.float()[None]])


def object_normals(geometry: ObjectGeometry) -> torch.Tensor:
    """(P, 3) outward unit normals at an object's surface sample, from its SDF grid's gradient."""
    p = geometry.points.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        d = geometry.sdf.query(p)
        (g,) = torch.autograd.grad(d.sum(), p)
    return F.normalize(g, dim=-1).detach()


class NearFieldFeatures:
    """The near-field layout: call with hand_verts (B, V, 3), root (B, 3), obj_rot (B, 3, 3), obj_trans
    (B, 3), obj_index (B,) (camera frame, metres) for (B, dim) features: ``k_hand + k_obj`` points of
    POINT_CHANNELS values, then N_GLOBAL per-sample values: the root's offset from the object (3), the
    soft counts of hand vertices within 5 mm and inside and the summed depth (3), and the object's
    :func:`object_descriptor` (4). Nothing in the layout depends on which objects a table holds, so a
    surrogate trained on one set of objects runs on another.

    ``hand_faces`` and ``n_hand_verts`` are the mesh the surrogate reads (its template's); with
    ``hand_points`` (trainer/deepsim/hand_points.py), the hands given to a call are another mesh of the
    same parts, read as the template's points found on it. Nothing in the layout then depends on the
    given mesh's vertex count or order either."""

    def __init__(self, objects: list[ObjectGeometry], hand_faces: torch.Tensor, n_hand_verts: int,
                 k_hand: int = K_HAND, k_obj: int = K_OBJ, hand_points=None):
        self.objects = objects
        self.hand_points = hand_points
        self.hand_faces = hand_faces
        self.n_hand_verts = n_hand_verts
        self.k_hand, self.k_obj = k_hand, k_obj
        self.normals = [object_normals(g) for g in objects]
        self.descriptors = torch.stack([object_descriptor(g) for g in objects])  # (n_objects, 4)
        # the objects' samples stacked once, when they are of one size (the procedural and YCB tables):
        # a batch of thousands of candidates indexes them instead of stacking per row
        same = len({len(g.points) for g in objects}) == 1
        self._points = torch.stack([g.points for g in objects]) if same else None
        self._normals = torch.stack(self.normals) if same else None
        self.fans = vertex_fans(hand_faces, n_hand_verts)  # (V, degree, 2), (v, v) padded
        self.floors = [g.sdf.boundary_min_m() for g in objects]  # per object, the least distance on its grid's boundary
        self._kernel_tables: dict | None = None
        self.use_kernel = True  # the compiled pass where it applies (without gradient, on the CPU)

    @property
    def n_points(self) -> int:
        return self.k_hand + self.k_obj

    @property
    def n_input_verts(self) -> int:
        """The vertex count of the hands a call takes."""
        return self.n_hand_verts if self.hand_points is None else self.hand_points.n_in

    @property
    def dim(self) -> int:
        return self.n_points * POINT_CHANNELS + N_GLOBAL

    def to(self, device) -> "NearFieldFeatures":
        self.normals = [n.to(device) for n in self.normals]
        self.descriptors = self.descriptors.to(device)
        self.hand_faces = self.hand_faces.to(device)
        self.fans = self.fans.to(device)
        if self._points is not None:
            self._points, self._normals = self._points.to(device), self._normals.to(device)
        return self

    def _object_samples(self, obj_index, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, P, 3) surface points and their normals of each row's object, in its own frame."""
        if self._points is not None:
            i = obj_index.to(self._points.device).long()
            return self._points[i].to(like), self._normals[i].to(like)
        return (torch.stack([self.objects[int(i)].points.to(like) for i in obj_index]),
                torch.stack([self.normals[int(i)].to(like) for i in obj_index]))

    @property
    def n_object_points(self) -> int:
        """The fewest surface points of any object (all of them, for the tables of one size)."""
        return min(len(g.points) for g in self.objects)

    def _object_samples_at(self, obj_index, idx: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, k, 3) the surface points ``idx`` (B, k) of each row's object and their normals, own frame."""
        if self._points is not None:
            i = obj_index.to(self._points.device).long()[:, None]
            return self._points[i, idx].to(like), self._normals[i, idx].to(like)
        p, n = self._object_samples(obj_index, like)
        return _take(p, idx), _take(n, idx)

    def _hand_normals(self, hand_verts: torch.Tensor, ih: torch.Tensor) -> torch.Tensor:
        """(B, k, 3) area-weighted vertex normals of the hand vertices ``ih`` (B, k) alone: the sum over each
        one's fan (geometry.vertex_fans), as geometry.vertex_normals sums the faces over the whole mesh."""
        b, n, k = hand_verts.shape[0], hand_verts.shape[1], ih.shape[1]
        fans = self.fans.to(ih.device)
        x = hand_verts.reshape(-1, 3)
        off = (torch.arange(b, device=ih.device) * n)[:, None]
        at = lambda i: x.index_select(0, i.reshape(-1))  # noqa: E731 - rows of the flattened batch
        v = at(ih + off).reshape(b, k, 1, 3)
        fan = fans[ih] + off[..., None, None]  # (B, k, degree, 2)
        u, w = (at(fan[..., j]).reshape(b, k, -1, 3) - v for j in (0, 1))
        u0, u1, u2 = u.unbind(-1)
        w0, w1, w2 = w.unbind(-1)
        nrm = torch.stack([(u1 * w2 - u2 * w1).sum(-1), (u2 * w0 - u0 * w2).sum(-1), (u0 * w1 - u1 * w0).sum(-1)], -1)
        return F.normalize(nrm, dim=-1)

    def _sdf_local(self, local: torch.Tensor, obj_index: torch.Tensor, n_exact: int) -> torch.Tensor:
        """(B, V) each row's object's signed distance at points (B, V, 3) in that object's own frame, the
        grid looked up inside its box only. Outside, the distance is at least the least value on the box's
        boundary (``floor``) plus the distance to the box: such a vertex adds below 1e-10 to the soft
        counts, and ranks after every vertex nearer than ``floor``. Where a row has ``n_exact`` vertices
        nearer than that (the nearest ones the features take), it gets that bound; the other rows are looked
        up everywhere."""
        sd = torch.empty(local.shape[:2], dtype=local.dtype, device=local.device)
        for k in torch.unique(obj_index).tolist():
            m = obj_index == k
            grid, p = self.objects[k].sdf, local[m]
            if torch.is_grad_enabled() and p.requires_grad:  # the masks' bookkeeping costs more than it saves here
                sd[m] = grid.query(p).to(local.dtype)
                continue
            lo, hi = grid.lo.to(p), grid.hi.to(p)
            outside = torch.linalg.norm(p - torch.max(torch.min(p, hi), lo), dim=-1)
            inb = outside == 0
            floor = self.floors[k]
            v = outside + floor
            v[inb] = grid.query(p[inb]).to(v.dtype)
            short = (v < floor).sum(1) < n_exact  # rows whose nearest vertices the bound does not settle
            if short.any():
                v[short] = grid.query(p[short]).to(v.dtype)
            sd[m] = v
        return sd

    def kernel_tables(self) -> dict | None:
        """The objects and the hand's fans as the compiled pass reads them (trainer/deepsim/nearfield_kernel.py),
        or None where it cannot (objects of different sample counts or grid sizes)."""
        if self._kernel_tables is None:
            shapes = {tuple(g.sdf.values.shape) for g in self.objects}
            if self._points is None or len(shapes) != 1:
                self._kernel_tables = {}
            else:
                f32 = lambda x: np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)  # noqa: E731
                self._kernel_tables = {
                    "values": f32(torch.stack([g.sdf.values for g in self.objects])),
                    "lo": f32(torch.stack([g.sdf.lo for g in self.objects])),
                    "hi": f32(torch.stack([g.sdf.hi for g in self.objects])),
                    "floors": np.array(self.floors, np.float32),
                    "points": f32(self._points), "points_t": f32(self._points.transpose(1, 2)), "normals": f32(self._normals), "descriptors": f32(self.descriptors),
                    "fans": np.ascontiguousarray(self.fans.cpu().numpy(), dtype=np.int64)}
        return self._kernel_tables or None

    def _kernel_applies(self, *tensors) -> bool:
        from . import nearfield_kernel

        return (self.use_kernel and nearfield_kernel.available() and self.n_object_points >= self.k_obj
                and tensors[0].shape[1] >= max(self.k_hand, NEAR_CANDIDATES)
                and all(t.device.type == "cpu" and not (torch.is_grad_enabled() and t.requires_grad) for t in tensors)
                and self.kernel_tables() is not None)

    def rigid(self, base_verts, base_index, hand_rot, hand_off, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
        """The features of configurations whose hands are rigid moves of a few rows' hands: configuration b's
        hand is ``base_verts[base_index[b]]`` (R, V, 3) turned by ``hand_rot[b]`` (3, 3) and shifted by
        ``hand_off[b]`` (3,), camera frame. The same values as calling with the moved vertices, without
        ever holding them (the compiled pass moves each as it reads it)."""
        if self.hand_points is not None:  # barycentric, so it commutes with the rigid move
            base_verts = self.hand_points(base_verts)
        if self._kernel_applies(base_verts, hand_rot, hand_off, root, obj_rot, obj_trans):
            return self._kernel(base_verts, base_index, hand_rot, hand_off, root, obj_rot, obj_trans, obj_index)
        verts = base_verts[base_index.long()] @ hand_rot.transpose(1, 2) + hand_off[:, None]
        return self._torch(verts, root, obj_rot, obj_trans, obj_index)

    def _kernel(self, base_verts, base_index, hand_rot, hand_off, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
        from . import nearfield_kernel

        a = lambda x: np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)  # noqa: E731
        i64 = lambda x: np.ascontiguousarray(np.asarray(x.cpu() if torch.is_tensor(x) else x), dtype=np.int64)  # noqa: E731
        x = nearfield_kernel.features(self.kernel_tables(), a(base_verts), i64(base_index), a(hand_rot), a(hand_off),
                                      a(root), a(obj_rot), a(obj_trans), i64(obj_index), self.k_hand, self.k_obj,
                                      NEAR_CANDIDATES, KERNEL_CONSTANTS)
        return torch.from_numpy(x).to(base_verts.dtype)

    def __call__(self, hand_verts, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
        if self.hand_points is not None:
            hand_verts = self.hand_points(hand_verts)
        if self._kernel_applies(hand_verts, root, obj_rot, obj_trans):
            b = hand_verts.shape[0]
            eye = torch.eye(3, dtype=hand_verts.dtype).expand(b, 3, 3)
            return self._kernel(hand_verts, torch.arange(b), eye, torch.zeros(b, 3), root, obj_rot, obj_trans,
                                obj_index)
        return self._torch(hand_verts, root, obj_rot, obj_trans, obj_index)

    def _torch(self, hand_verts, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
        """The batched torch implementation (gradients, other devices, mixed object tables), on the
        template's points already."""
        b = hand_verts.shape[0]
        dev = hand_verts.device
        obj_index = obj_index.to(dev).long()
        # everything about distances is measured in the object's own frame, where its samples sit still:
        # the hand's vertices are the only thing moved per configuration
        local = (hand_verts - obj_trans[:, None]) @ obj_rot  # (B, V, 3)
        # the hand vertices nearest the object, nearest first: the first k_hand are the hand's points, the
        # first NEAR_CANDIDATES what the object side measures against (an object point near the hand is
        # near one of those)
        n_order = min(max(self.k_hand, NEAR_CANDIDATES), hand_verts.shape[1])
        sd_h = self._sdf_local(local, obj_index, n_order)  # (B, V) the object's signed distance at every vertex
        order = sd_h.detach().topk(n_order, dim=1, largest=False).indices
        ih = order[:, :self.k_hand]
        h_pos, h_d, h_n = _take(hand_verts, ih), sd_h.gather(1, ih), self._hand_normals(hand_verts, ih)
        # object side: each surface point's distance to the nearest candidate, the k_obj nearest kept
        cand = _take(local, order[:, :NEAR_CANDIDATES])  # (B, C, 3) object frame
        ko = min(self.k_obj, self.n_object_points)
        io = _nearest_object_points(lambda s: self._object_samples(obj_index[s], local)[0], obj_index, cand, ko)
        o_local, o_n = self._object_samples_at(obj_index, io, local)  # (B, k_obj, 3) each
        o_d = _distance_to_nearest(o_local, cand)  # (B, k_obj), differentiable
        o_pos = o_local @ obj_rot.transpose(1, 2) + obj_trans[:, None]
        o_n = o_n @ obj_rot.transpose(1, 2)

        def block(pos, d, n, flag):
            rel = (pos - obj_trans[:, None]) * POSITION_SCALE
            lin = d.clamp(-DISTANCE_CLIP_M, DISTANCE_CLIP_M)[..., None] * DISTANCE_SCALE
            fine = torch.tanh(d / FINE_DISTANCE_M)[..., None]
            return torch.cat([rel, lin, fine, n, torch.full_like(lin, flag)], -1)

        pts = torch.cat([block(h_pos, h_d, h_n, 1.0), block(o_pos, o_d, o_n, 0.0)], 1)  # (B, K, C)
        near = torch.sigmoid((CONTACT_BAND_M - sd_h) / 0.001).sum(1) / 100.0  # soft count within 5 mm
        inside = torch.sigmoid(-sd_h / 0.0005).sum(1) / 100.0  # soft count inside
        depth = F.relu(-sd_h).sum(1) * 10.0  # metres of penetration summed, scaled
        glob = torch.cat([(root - obj_trans) * POSITION_SCALE, near[:, None], inside[:, None], depth[:, None],
                          self.descriptors.to(hand_verts)[obj_index]], 1)
        return torch.cat([pts.reshape(b, -1), glob], 1)


def _take(x: torch.Tensor, i: torch.Tensor) -> torch.Tensor:
    """x (B, N, C) at indices i (B, k): (B, k, C)."""
    return x.gather(1, i[..., None].expand(-1, -1, x.shape[-1]))


NEAREST_CHUNK = 16  # configurations per distance matrix: (16, C, P) floats stay in cache


def _nearest_candidate(q: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
    """(B, Q) the index of each point q (B, Q, 3)'s nearest candidate (B, C, 3)."""
    with torch.no_grad():
        return torch.cdist(q, cand).argmin(-1)


def _distance_to_nearest(q: torch.Tensor, cand: torch.Tensor) -> torch.Tensor:
    """(B, Q) each point's distance to its nearest candidate, differentiable in both."""
    return torch.linalg.norm(q - _take(cand, _nearest_candidate(q, cand)), dim=-1)


def _nearest_object_points(samples, obj_index: torch.Tensor, cand: torch.Tensor, k: int) -> torch.Tensor:
    """(B, k) the indices of each configuration's object points (``samples(rows)``: (b, P, 3), object frame)
    nearest its candidates (B, C, 3), every point measured: the squared distance to the nearest candidate
    as |q|^2 + min_c (|c|^2 - 2 q.c), by a batched product laid out (C, P) so that the minimum runs across
    rows, in chunks of configurations. Only which points: their distances are measured again, exactly and
    differentiably, once chosen. In the object's frame the coordinates are a few centimetres, so the
    squared form loses nothing that matters to the choice."""
    out = []
    with torch.no_grad():
        for lo in range(0, cand.shape[0], NEAREST_CHUNK):
            c, q = cand[lo:lo + NEAREST_CHUNK], samples(slice(lo, lo + NEAREST_CHUNK))
            # [-2c, |c|^2, 1] . [q, 1, |q|^2] = |q - c|^2: one product, no pass over the (C, P) matrix
            a = torch.cat([-2.0 * c, (c * c).sum(-1, keepdim=True), torch.ones_like(c[..., :1])], -1)
            bq = torch.cat([q, torch.ones_like(q[..., :1]), (q * q).sum(-1, keepdim=True)], -1)
            d2 = torch.bmm(a, bq.transpose(1, 2)).amin(1)  # (b, P)
            out.append(d2.topk(k, dim=1, largest=False).indices)
    return torch.cat(out) if out else torch.zeros((0, k), dtype=torch.long, device=cand.device)


def split_features(x: torch.Tensor, n_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, K, C) points and (B, G) per-sample values of a flat near-field feature tensor."""
    k = n_points * POINT_CHANNELS
    return x[:, :k].reshape(x.shape[0], n_points, POINT_CHANNELS), x[:, k:]


def turn_about_gravity(x: torch.Tensor, n_points: int, angle: torch.Tensor) -> torch.Tensor:
    """The features of the same configurations turned by ``angle`` (B,) radians about the gravity axis
    (+y): every position and normal, and the root's offset. SD is unchanged by such a turn."""
    pts, glob = split_features(x, n_points)
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]

    def turn(v):  # (B, N, 3) about y
        x_, y_, z_ = v.unbind(-1)
        return torch.stack([c * x_ + s * z_, y_, -s * x_ + c * z_], -1)

    pts = torch.cat([turn(pts[..., 0:3]), pts[..., 3:5], turn(pts[..., 5:8]), pts[..., 8:]], -1)
    glob = torch.cat([turn(glob[:, None, 0:3])[:, 0], glob[:, 3:]], 1)
    return torch.cat([pts.reshape(x.shape[0], -1), glob], 1)


class _TwoHeaded(DeepSimBase):
    """Two outputs: y[:, 0] = log(SD + SD_EPS_M), y[:, 1] = logit of stable. The loss is L1 on the first
    (targets clamped at SD_CLAMP_M) plus ``class_weight`` times the class head's cross-entropy, with the
    stable class weighted by ``pos_weight`` (about 1 in 5 noisy inputs is stable). ``augment``: turn each
    training sample by a random angle about gravity. ``heads="sd"``: the paper's single L1 output on SD
    (the ablation)."""

    def __init__(self, n_points: int, augment: bool = True, heads: str = "two", class_weight: float = 0.2,
                 pos_weight: float = 3.0):
        super().__init__()
        self.n_points, self.augment, self.heads = n_points, augment, heads
        self.class_weight, self.pos_weight = class_weight, pos_weight

    def outputs(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _start_outputs(self, last: nn.Linear) -> None:
        """Start the output layer at a typical noisy input (SD 2 cm, one in five stable), so the first
        steps are spent on the configuration's effect rather than on the overall level."""
        with torch.no_grad():
            if self.heads == "sd":
                last.bias[0] = 0.02
            else:
                last.bias[0] = math.log(0.02 + SD_EPS_M)
                last.bias[1] = math.log(0.2 / 0.8)

    def _sd(self, y: torch.Tensor) -> torch.Tensor:
        """SD (m, never negative) from the first output."""
        if self.heads == "sd":
            return F.softplus(y, beta=SD_SOFTPLUS_BETA)
        return (torch.exp(y.clamp(max=0.0)) - SD_EPS_M).clamp(min=0.0)  # at most 1 m

    def predict_sd(self, features):
        return self._sd(self.outputs(features)[:, 0])

    def stable_logit(self, features) -> torch.Tensor:
        """(B,) the class head's logit of "stable" (the SD head's side where heads="sd")."""
        y = self.outputs(features)
        if self.heads == "sd":
            return (STABLE_THRESHOLD_M - self._sd(y[:, 0])) * 1000.0
        return y[:, 1]

    def loss(self, features, targets: SimTargets):
        if self.training and self.augment:
            angle = torch.rand(features.shape[0], device=features.device) * (2 * math.pi)
            features = turn_about_gravity(features, self.n_points, angle)
        sd = targets.displacement_m.clamp(max=SD_CLAMP_M)
        y = self.outputs(features)
        if self.heads == "sd":
            return F.l1_loss(self._sd(y[:, 0]), sd)
        reg = F.l1_loss(y[:, 0], torch.log(sd + SD_EPS_M))
        stable = (sd < STABLE_THRESHOLD_M).to(y.dtype)
        cls = F.binary_cross_entropy_with_logits(y[:, 1], stable, pos_weight=torch.tensor(self.pos_weight, device=y.device))
        return reg + self.class_weight * cls


def _mlp(dims: list[int]) -> nn.Sequential:
    layers = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class PointSD(_TwoHeaded):
    """A PointNet over the near-field points: per-point MLP, max and mean pooling, the per-sample values,
    a head."""

    name = "point"

    def __init__(self, n_points: int, n_global: int, width: int = 64, augment: bool = True, heads: str = "two",
                 **kw):
        super().__init__(n_points, augment, heads, **kw)
        self.point = _mlp([POINT_CHANNELS, 32, width, width])
        self.glob = nn.Sequential(nn.Linear(n_global, 64), nn.ReLU())
        self.head = _mlp([2 * width + 64, 256, 128, 2])
        self._start_outputs(self.head[-1])

    def outputs(self, x):
        pts, glob = split_features(x, self.n_points)
        h = self.point(pts)
        pooled = torch.cat([h.max(1).values, h.mean(1), self.glob(glob)], 1)
        return self.head(F.relu(pooled))


SUMMARY_BINS_M = (-0.01, -0.005, -0.002, 0.0, 0.002, 0.005, 0.01, 0.02, 0.05)


def contact_summary(x: torch.Tensor, n_points: int, k_hand: int) -> torch.Tensor:
    """About 40 values per sample from the near field, all smooth in the features: for hand and object
    points, a soft histogram of their distances (SUMMARY_BINS_M), a soft minimum, the sum of the
    negative parts, and the contact-weighted centroid relative to the object; then the per-sample values."""
    pts, glob = split_features(x, n_points)
    out = []
    edges = torch.tensor(SUMMARY_BINS_M, dtype=x.dtype, device=x.device)
    for part in (pts[:, :k_hand], pts[:, k_hand:]):
        d = part[..., 3] / DISTANCE_SCALE  # metres, clipped at 5 cm
        below = torch.sigmoid((edges - d[..., None]) / 0.001)  # (B, K, E): soft "d below edge"
        hist = (below[..., 1:] - below[..., :-1]).mean(1)
        soft_min = -0.002 * torch.logsumexp(-d / 0.002, 1)
        neg = F.relu(-d).sum(1) * 10.0
        w = torch.softmax(-d / 0.003, 1)[..., None]
        centroid = (w * part[..., 0:3]).sum(1)
        out += [hist, (below[..., 3].mean(1))[:, None], soft_min[:, None] * DISTANCE_SCALE, neg[:, None], centroid]
    return torch.cat(out + [glob], 1)


class SummarySD(_TwoHeaded):
    """A small MLP over :func:`contact_summary`: the crude shape that already beat the paper's MLP."""

    name = "summary"

    def __init__(self, n_points: int, n_global: int, k_hand: int, hidden=(256, 256), augment: bool = True,
                 heads: str = "two", **kw):
        super().__init__(n_points, augment, heads, **kw)
        self.k_hand = k_hand
        n_in = 2 * (len(SUMMARY_BINS_M) - 1 + 1 + 1 + 1 + 3) + n_global
        self.mlp = _mlp([n_in, *hidden, 2])
        self._start_outputs(self.mlp[-1])

    def outputs(self, x):
        return self.mlp(contact_summary(x, self.n_points, self.k_hand))


NEAR_FIELD_VARIANTS = ("point", "summary")


def make_surrogate(variant: str, n_points: int = K_HAND + K_OBJ, k_hand: int = K_HAND, **kw) -> _TwoHeaded:
    """A near-field surrogate for ``n_points`` near-field points, the first ``k_hand`` of the hand."""
    if variant == "point":
        return PointSD(n_points, N_GLOBAL, **kw)
    if variant == "summary":
        return SummarySD(n_points, N_GLOBAL, k_hand, **kw)
    raise ValueError(f"unknown near-field surrogate {variant!r}; known: {', '.join(NEAR_FIELD_VARIANTS)}")


def build_deepsim(variant: str, n_hand_verts: int, hidden, n_obj_points: int = 1000) -> DeepSimBase:
    """Any DeepSim by its variant name: the paper's (models.deepsim.VARIANTS) or a near-field one."""
    from .models import feature_dim, make_deepsim

    if variant in NEAR_FIELD_VARIANTS:
        return make_surrogate(variant)
    return make_deepsim(variant, feature_dim(n_hand_verts, n_obj_points), hidden)


def deepsim_features(variant: str, objects: list[ObjectGeometry], hand_faces: torch.Tensor, n_hand_verts: int):
    """The input a DeepSim of ``variant`` reads: NearFieldFeatures or the paper's DeepSimFeatures."""
    from .models import DeepSimFeatures

    if variant in NEAR_FIELD_VARIANTS:
        return NearFieldFeatures(objects, hand_faces, n_hand_verts)
    return DeepSimFeatures(objects, hand_faces, n_hand_verts)


def load_deepsim_weights(model: DeepSimBase, path, variant: str) -> dict:
    """Put the DeepSim of a checkpoint into ``model``: a bank-trained surrogate
    (trainer.deepsim.fit.save_surrogate) or a ``trainer train`` checkpoint. The variant must match;
    anything else is a ConfigError naming the file. Returns the checkpoint's ``meta``."""
    from ..training.checkpoint_io import load_checkpoint_file
    from ..training.config import ConfigError

    d = load_checkpoint_file(path, map_location="cpu")
    if not isinstance(d, dict) or "deepsim" not in d:
        raise ConfigError(f"deepsim.init_checkpoint {path}: no DeepSim weights in this file")
    saved = d.get("variant") or (d.get("config", {}).get("deepsim", {}) or {}).get("variant")
    if saved is not None and saved != variant:
        raise ConfigError(f"deepsim.init_checkpoint {path}: a {saved} DeepSim, but deepsim.variant is {variant}")
    try:
        model.load_state_dict(d["deepsim"])
    except RuntimeError as e:
        raise ConfigError(f"deepsim.init_checkpoint {path}: its weights do not fit a {variant} DeepSim "
                          f"({str(e).splitlines()[0]})") from None
    return d.get("meta", {})
