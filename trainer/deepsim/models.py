"""DeepSim: a network that imitates the simulator, so that its smooth gradient can refine poses.

Input features (DeepSimHO, Section 3.3): the hand vertices and the posed object points (the 1000-point
surface sample), both relative to the hand root joint, plus the signed distances hand -> object (from
the object's SDF grid) and object -> hand (point-to-triangle distances to the hand mesh), all
differentiable in the hand mesh and the object pose. For a 778-vertex hand that is 3*778 + 3*1000 +
778 + 1000 = 7112 values (the paper's "7172" is an arithmetic slip).

Variants (the paper's Table 3), by name in :data:`VARIANTS`:
- ``mlp_s``: MLP predicting the scalar SD (the paper's default)
- ``mlp_t``: MLP predicting the final displacement of the object centre (SD is its norm)
- ``mlp_rt``: MLP predicting the final displacement and rotation
- ``lstm_t``: LSTM predicting the residual displacement every 10 steps (SD: norm of their sum)

All predict SD in metres, and never a negative one (a stability loss could otherwise be driven below
zero, which no configuration can reach): ``mlp_s`` passes its output through a softplus, the others
predict SD as a norm. Targets are clamped to ``SD_CLAMP_M`` as in the reference (0.2 m is about a free
fall over the 0.2 s run).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..geometry import ObjectGeometry, matrix_to_rot6d, points_to_mesh_signed_distance, vertex_faces

SD_CLAMP_M = 0.2
# Features are metres; scale them to O(1) for the MLP, and clip distances to the near field.
POSITION_SCALE = 10.0
DISTANCE_CLIP_M = 0.05
DISTANCE_SCALE = 20.0
HIDDEN = [1024, 1024, 1024, 512, 256, 128]
# mlp_s's output is softplus(beta x) / beta: positive, smooth, and within 0.07 mm of x above 5 cm (1/m)
SD_SOFTPLUS_BETA = 100.0


def feature_dim(n_hand_verts: int, n_obj_points: int = 1000) -> int:
    return 4 * n_hand_verts + 4 * n_obj_points


def object_sdf_at(points: torch.Tensor, obj_rot: torch.Tensor, obj_trans: torch.Tensor, obj_index: torch.Tensor,
                  objects: list[ObjectGeometry]) -> torch.Tensor:
    """(B, N) signed distance (m, negative inside) of each sample's posed object at camera-frame points
    (B, N, 3), from the object's SDF grid in its own frame; differentiable to the points and the pose."""
    local = (points - obj_trans[:, None]) @ obj_rot
    sd = torch.empty(points.shape[:2], dtype=points.dtype, device=points.device)
    for k in torch.unique(obj_index).tolist():
        m = obj_index == k
        sd[m] = objects[k].sdf.query(local[m]).to(points.dtype)
    return sd


def deepsim_features(hand_verts: torch.Tensor, root: torch.Tensor, obj_rot: torch.Tensor, obj_trans: torch.Tensor,
                     obj_index: torch.Tensor, objects: list[ObjectGeometry], hand_faces: torch.Tensor,
                     vert_faces: torch.Tensor) -> torch.Tensor:
    """(B, 4V + 4P) features, camera frame inputs: hand_verts (B, V, 3), root (B, 3) hand root joint,
    obj_rot (B, 3, 3), obj_trans (B, 3), obj_index (B,) into ``objects``."""
    b = hand_verts.shape[0]
    points = torch.stack([objects[int(i)].points.to(hand_verts) for i in obj_index])  # (B, P, 3)
    obj_posed = points @ obj_rot.transpose(1, 2) + obj_trans[:, None]
    sd_h2o = object_sdf_at(hand_verts, obj_rot, obj_trans, obj_index, objects)
    # Distances beyond the clip are clipped anyway: only the near field needs the exact computation.
    sd_o2h = points_to_mesh_signed_distance(obj_posed, hand_verts, hand_faces, vert_faces,
                                            max_dist=DISTANCE_CLIP_M + 0.01)
    clip = lambda d: d.clamp(-DISTANCE_CLIP_M, DISTANCE_CLIP_M) * DISTANCE_SCALE  # noqa: E731
    return torch.cat([
        ((hand_verts - root[:, None]) * POSITION_SCALE).reshape(b, -1),
        ((obj_posed - root[:, None]) * POSITION_SCALE).reshape(b, -1),
        clip(sd_h2o),
        clip(sd_o2h),
    ], dim=1)


class DeepSimFeatures:
    """DeepSim's input for configurations of one hand mesh topology and a table of objects: call it with
    hand_verts (B, V, 3), root (B, 3), obj_rot (B, 3, 3), obj_trans (B, 3), obj_index (B,) (camera frame,
    metres) for the (B, 4V + 4P) features of :func:`deepsim_features`. The one adapter that training,
    evaluation and the benchmarks share."""

    def __init__(self, objects: list[ObjectGeometry], hand_faces: torch.Tensor, n_hand_verts: int):
        self.objects = objects
        self.hand_faces = hand_faces
        self.vert_faces = vertex_faces(hand_faces, n_hand_verts)

    def __call__(self, hand_verts, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
        return deepsim_features(hand_verts, root, obj_rot, obj_trans, obj_index, self.objects, self.hand_faces,
                                self.vert_faces)


@dataclass
class SimTargets:
    """What the simulator said, as tensors: (B,) SD, (B, 3) displacement, (B, 3, 3) final rotation
    relative to the initial one, (B, S, 3) displacement residuals every ``trajectory_every_steps``."""

    displacement_m: torch.Tensor
    delta_trans_m: torch.Tensor
    delta_rot: torch.Tensor
    traj_residual_m: torch.Tensor

    @classmethod
    def from_results(cls, results, obj_rot0, obj_trans0) -> "SimTargets":
        import numpy as np

        sd = torch.tensor([r.displacement_m for r in results], dtype=torch.float32)
        final_t = torch.tensor(np.array([r.final_trans for r in results]), dtype=torch.float32)
        final_r = torch.tensor(np.array([r.final_rot for r in results]), dtype=torch.float32)
        traj = torch.tensor(np.array([r.trajectory for r in results]), dtype=torch.float32)
        t0 = torch.as_tensor(obj_trans0, dtype=torch.float32)
        r0 = torch.as_tensor(obj_rot0, dtype=torch.float32)
        prev = torch.cat([t0[:, None], traj[:, :-1]], dim=1)
        return cls(sd, final_t - t0, final_r @ r0.transpose(1, 2), traj - prev)

    def to(self, device) -> "SimTargets":
        return SimTargets(*(t.to(device) for t in (self.displacement_m, self.delta_trans_m, self.delta_rot,
                                                   self.traj_residual_m)))


class ReplayBuffer:
    """The last ``capacity`` labelled configurations DeepSim has seen, as (features, targets), so that each
    simulated label trains DeepSim more than once (the paper updates DeepSim once per fresh batch and
    then forgets it; on a CPU budget of a few hundred batches that leaves DeepSim's error well above the
    1 cm threshold). A ring buffer: the newest rows replace the oldest, so it follows the base network's
    predictions as they move. Sampling uses the caller's generator (deterministic resume)."""

    def __init__(self, capacity: int):
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        self.capacity = capacity
        self.size = 0
        self.next = 0
        self.features: torch.Tensor | None = None
        self.targets: SimTargets | None = None

    def __len__(self) -> int:
        return self.size

    def add(self, features: torch.Tensor, targets: SimTargets) -> None:
        fields = (targets.displacement_m, targets.delta_trans_m, targets.delta_rot, targets.traj_residual_m)
        if self.features is None:
            dev = features.device  # kept where DeepSim trains
            self.features = torch.zeros(self.capacity, features.shape[1], dtype=features.dtype, device=dev)
            self.targets = SimTargets(*(torch.zeros((self.capacity, *t.shape[1:]), dtype=t.dtype, device=dev)
                                        for t in fields))
        rows = (self.next + torch.arange(features.shape[0], device=self.features.device)) % self.capacity
        self.features[rows] = features.detach()
        for store, t in zip(self._fields(), fields):
            store[rows] = t.detach()
        self.next = int((self.next + features.shape[0]) % self.capacity)
        self.size = min(self.capacity, self.size + features.shape[0])

    def _fields(self):
        t = self.targets
        return (t.displacement_m, t.delta_trans_m, t.delta_rot, t.traj_residual_m)

    def sample(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, SimTargets]:
        idx = torch.randint(0, self.size, (n,), generator=generator).to(self.features.device)  # CPU draws: any device
        return self.features[idx], SimTargets(*(f[idx] for f in self._fields()))

    def state_dict(self) -> dict:
        n = self.size
        return {"capacity": self.capacity, "size": n, "next": self.next,
                "features": None if self.features is None else self.features[:n].clone(),
                "targets": None if self.targets is None else [f[:n].clone() for f in self._fields()]}

    def load_state_dict(self, d: dict, device=None) -> None:
        """Restore a :meth:`state_dict`, onto ``device`` (default: where it was saved from)."""
        self.__init__(d["capacity"])
        if d["features"] is not None:
            n = d["size"]
            # re-create the storage and put the rows back where they were
            device = device if device is not None else d["features"].device
            self.add(d["features"].to(device), SimTargets(*d["targets"]).to(device))
            self.size, self.next = n, d["next"]


def _clamp_norm(v: torch.Tensor, max_norm: float) -> torch.Tensor:
    n = torch.linalg.norm(v, dim=-1, keepdim=True).clamp(min=1e-12)
    return v * torch.clamp(max_norm / n, max=1.0)


class _MLP(nn.Module):
    """The paper's 6 linear layers [1024, 1024, 1024, 512, 256, 128] with ReLU, then the output layer;
    the reference adds a residual connection around the second 1024 layer, kept here."""

    def __init__(self, in_dim: int, out_dim: int, hidden=HIDDEN):
        super().__init__()
        dims = [in_dim] + list(hidden)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.out = nn.Linear(dims[-1], out_dim)

    def forward(self, x):
        h = F.relu(self.layers[0](x))
        h = h + F.relu(self.layers[1](h))
        for layer in self.layers[2:]:
            h = F.relu(layer(h))
        return self.out(h)


class DeepSimBase(nn.Module):
    name = "base"

    def predict_sd(self, features: torch.Tensor) -> torch.Tensor:
        """(B,) predicted SD in metres (what the stability loss minimises)."""
        raise NotImplementedError

    def loss(self, features: torch.Tensor, targets: SimTargets) -> torch.Tensor:
        raise NotImplementedError


class MLPS(DeepSimBase):
    name = "mlp_s"

    def __init__(self, in_dim: int, hidden=HIDDEN):
        super().__init__()
        self.mlp = _MLP(in_dim, 1, hidden)

    def predict_sd(self, features):
        return F.softplus(self.mlp(features)[:, 0], beta=SD_SOFTPLUS_BETA)

    def loss(self, features, targets):
        return F.l1_loss(self.predict_sd(features), targets.displacement_m.clamp(max=SD_CLAMP_M))


class MLPT(DeepSimBase):
    name = "mlp_t"

    def __init__(self, in_dim: int, hidden=HIDDEN):
        super().__init__()
        self.mlp = _MLP(in_dim, 3, hidden)

    def predict_sd(self, features):
        return torch.linalg.norm(self.mlp(features), dim=-1)

    def loss(self, features, targets):
        return F.l1_loss(self.mlp(features), _clamp_norm(targets.delta_trans_m, SD_CLAMP_M))


class MLPRT(DeepSimBase):
    name = "mlp_rt"

    def __init__(self, in_dim: int, hidden=HIDDEN):
        super().__init__()
        self.mlp = _MLP(in_dim, 9, hidden)

    def predict_sd(self, features):
        return torch.linalg.norm(self.mlp(features)[:, :3], dim=-1)

    def loss(self, features, targets):
        out = self.mlp(features)
        return (F.l1_loss(out[:, :3], _clamp_norm(targets.delta_trans_m, SD_CLAMP_M))
                + 0.1 * F.l1_loss(out[:, 3:], matrix_to_rot6d(targets.delta_rot)))


class LSTMT(DeepSimBase):
    """h_1 = LSTM(F, 0); h_i = LSTM(MLP_e(h_{i-1}), h_{i-1}); dt_i = MLP_d(h_i); SD = |sum dt_i|
    (the paper's supplement); the features are first projected to the LSTM width."""

    name = "lstm_t"

    def __init__(self, in_dim: int, hidden=HIDDEN, steps: int = 10):
        super().__init__()
        width = hidden[0]  # 1024 in the paper: hidden state and encoder width
        dec = hidden[-3:]  # [512, 256, 128] in the paper
        self.steps = steps
        self.project = nn.Linear(in_dim, width)
        self.cell = nn.LSTMCell(width, width)
        self.encode = nn.Sequential(nn.Linear(width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                    nn.Linear(width, width))
        self.decode = nn.Sequential(nn.Linear(width, dec[0]), nn.ReLU(), nn.Linear(dec[0], dec[1]), nn.ReLU(),
                                    nn.Linear(dec[1], dec[2]), nn.ReLU(), nn.Linear(dec[2], 3))

    def residuals(self, features):
        x = F.relu(self.project(features))
        h = c = torch.zeros_like(x)
        out = []
        for i in range(self.steps):
            h, c = self.cell(x if i == 0 else self.encode(h), (h, c))
            out.append(self.decode(h))
        return torch.stack(out, dim=1)

    def predict_sd(self, features):
        return torch.linalg.norm(self.residuals(features).sum(1), dim=-1)

    def loss(self, features, targets):
        res = self.residuals(features)
        total = _clamp_norm(targets.traj_residual_m.sum(1), SD_CLAMP_M)
        scale = (total.norm(dim=-1, keepdim=True) / targets.traj_residual_m.sum(1).norm(dim=-1, keepdim=True)
                 .clamp(min=1e-12))[:, None]
        return F.l1_loss(res, targets.traj_residual_m * scale) + F.l1_loss(res.sum(1), total)


VARIANTS: dict[str, type[DeepSimBase]] = {cls.name: cls for cls in (MLPS, MLPT, MLPRT, LSTMT)}


def make_deepsim(variant: str, in_dim: int, hidden=HIDDEN) -> DeepSimBase:
    """The named variant; ``hidden`` widths default to the paper's [1024, 1024, 1024, 512, 256, 128]."""
    try:
        return VARIANTS[variant](in_dim, hidden=list(hidden))
    except KeyError:
        raise ValueError(f"unknown DeepSim variant {variant!r}; known: {', '.join(VARIANTS)}") from None


def approximation_error_m(pred_sd, sd) -> float:
    """The paper's AE, per sample: mean |predicted SD - simulated SD| (m), the target clamped at
    SD_CLAMP_M as in training; targets that are NaN (no label) are left out. Tensors or arrays."""
    p = np.asarray(pred_sd.detach().cpu() if isinstance(pred_sd, torch.Tensor) else pred_sd, np.float64)
    t = np.asarray(sd.detach().cpu() if isinstance(sd, torch.Tensor) else sd, np.float64)
    ok = np.isfinite(t)
    return float(np.abs(p[ok] - np.minimum(t[ok], SD_CLAMP_M)).mean()) if ok.any() else float("nan")