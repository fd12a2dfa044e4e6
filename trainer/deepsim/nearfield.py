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

import torch
import torch.nn.functional as F
from torch import nn

from protocol import DEEPSIMHO_V1

from ..geometry import vertex_faces
from .models import SD_CLAMP_M, SD_SOFTPLUS_BETA, DeepSimBase, ObjectGeometry, SimTargets, object_sdf_at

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
        self.vert_faces = vertex_faces(hand_faces, n_hand_verts)  # (V, degree), -1 padded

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
        self.vert_faces = self.vert_faces.to(device)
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

    def _hand_normals(self, hand_verts: torch.Tensor, ih: torch.Tensor) -> torch.Tensor:
        """(B, k, 3) area-weighted vertex normals of the hand vertices ``ih`` (B, k) alone: the faces
        around each, as geometry.vertex_normals sums them over the whole mesh."""
        vf = self.vert_faces.to(ih.device)[ih]  # (B, k, degree)
        tri = self.hand_faces.to(ih.device)[vf.clamp(min=0)]  # (B, k, degree, 3) vertex indices
        b = hand_verts.shape[0]
        corners = hand_verts.gather(1, tri.reshape(b, -1, 1).expand(-1, -1, 3)).reshape(*tri.shape, 3)
        fn = torch.cross(corners[..., 1, :] - corners[..., 0, :], corners[..., 2, :] - corners[..., 0, :], dim=-1)
        return F.normalize((fn * (vf >= 0)[..., None]).sum(2), dim=-1)

    def __call__(self, hand_verts, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
        if self.hand_points is not None:
            hand_verts = self.hand_points(hand_verts)
        b = hand_verts.shape[0]
        dev = hand_verts.device
        points, normals = self._object_samples(obj_index, hand_verts)  # (B, P, 3) each
        obj_posed = points @ obj_rot.transpose(1, 2) + obj_trans[:, None]
        obj_n = normals @ obj_rot.transpose(1, 2)
        # hand side: the object's signed distance at every vertex, the k nearest kept
        sd_h = object_sdf_at(hand_verts, obj_rot, obj_trans, obj_index, self.objects)  # (B, V)
        # the hand vertices nearest the object, nearest first: the first k_hand are the hand's points, the
        # first NEAR_CANDIDATES what the object side measures against (an object point near the hand is
        # near one of those)
        order = sd_h.detach().topk(min(max(self.k_hand, NEAR_CANDIDATES), hand_verts.shape[1]), dim=1,
                                   largest=False).indices
        ih = order[:, :self.k_hand]
        take = lambda x, i: x.gather(1, i[..., None].expand(-1, -1, x.shape[-1]))  # noqa: E731
        h_pos, h_d, h_n = take(hand_verts, ih), sd_h.gather(1, ih), self._hand_normals(hand_verts, ih)
        # object side: each surface point's distance to the nearest candidate, the k_obj nearest kept
        cand = take(hand_verts, order[:, :NEAR_CANDIDATES])
        with torch.no_grad():  # which candidate is nearest: |q|^2 - 2 q.c + |c|^2 by one batched product
            d2 = (cand ** 2).sum(-1)[:, None] - 2 * obj_posed @ cand.transpose(1, 2)
            nearest = d2.argmin(-1)  # (B, P)
        d_o = torch.linalg.norm(obj_posed - take(cand, nearest), dim=-1)  # (B, P), differentiable
        ko = min(self.k_obj, points.shape[1])
        io = d_o.detach().topk(ko, dim=1, largest=False).indices
        o_pos, o_d, o_n = take(obj_posed, io), d_o.gather(1, io), take(obj_n, io)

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
                          self.descriptors.to(hand_verts)[obj_index.to(dev).long()]], 1)
        return torch.cat([pts.reshape(b, -1), glob], 1)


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
    from ..checkpoint_io import load_checkpoint_file
    from ..config import ConfigError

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
