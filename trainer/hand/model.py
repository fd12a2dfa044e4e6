"""One hand-model interface for MANO and the procedural hand: an ``nn.Module`` from pose, shape and
translation to vertices and 21 joints, batched and differentiable.

Units are metres. Joint order of the 16 skeleton joints is MANO's (0 wrist; 1-3 index, 4-6 middle,
7-9 little, 10-12 ring, 13-15 thumb); the 21 keypoints add the five fingertip vertices and follow the
DexYCB/OpenPose order (wrist, then thumb, index, middle, ring, little from base to tip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from protocol import HandTopology

from .lbs import lbs

MANO_PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
MANO_JOINT_NAMES = [
    "wrist", "index1", "index2", "index3", "middle1", "middle2", "middle3", "little1", "little2", "little3",
    "ring1", "ring2", "ring3", "thumb1", "thumb2", "thumb3",
]
# 16 joints + fingertips (thumb, index, middle, ring, little) -> DexYCB/OpenPose order.
TO_OPENPOSE = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
OPENPOSE_JOINT_NAMES = [
    "wrist", "thumb1", "thumb2", "thumb3", "thumb_tip", "index1", "index2", "index3", "index_tip",
    "middle1", "middle2", "middle3", "middle_tip", "ring1", "ring2", "ring3", "ring_tip",
    "little1", "little2", "little3", "little_tip",
]
ROOT_JOINT = 0
N_JOINTS = 16
N_KEYPOINTS = 21


@dataclass
class HandOutput:
    verts: torch.Tensor  # (B, V, 3) metres
    joints: torch.Tensor  # (B, 21, 3) metres, DexYCB/OpenPose order
    joints16: torch.Tensor  # (B, 16, 3) metres, MANO order (the skeleton)


def _t(a, dtype=torch.float32) -> torch.Tensor:
    return torch.tensor(np.array(a), dtype=dtype)  # a copy: never share (or warn about) the caller's memory


class HandModel(nn.Module):
    """A skinned hand: ``forward(pose, betas, trans)``.

    ``pose``: (B, 48) or (B, 16, 3) axis-angle, joint 0 being the global rotation about the root joint;
    (B, 16, 3, 3) rotation matrices; or, when the model was made with ``use_pca=True``,
    (B, 3 + num_pca_comps): global axis-angle then PCA coefficients of the 45 finger values. ``betas``: (B, n_shape), default zeros. ``trans``: (B, 3)
    metres, default zeros.
    """

    def __init__(
        self,
        *,
        name: str,
        v_template,
        faces,
        weights,
        shapedirs,
        j_regressor,
        tip_vertices,
        parents=MANO_PARENTS,
        posedirs=None,
        pca_components=None,
        pca_mean=None,
        use_pca: bool = False,
        num_pca_comps: int = 45,
        flat_hand_mean: bool = False,
        joint_limits=None,
        side: str = "right",
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        self.name = name
        self.side = side
        self.parents = list(parents)
        self.root_index = ROOT_JOINT
        self.register_buffer("v_template", _t(v_template, dtype))
        self.register_buffer("shapedirs", _t(shapedirs, dtype))
        self.register_buffer("posedirs", None if posedirs is None else _t(posedirs, dtype))
        self.register_buffer("j_regressor", _t(j_regressor, dtype))
        self.register_buffer("weights", _t(weights, dtype))
        self.register_buffer("faces", _t(faces, torch.long))
        self.register_buffer("tip_vertices", _t(tip_vertices, torch.long))
        self.register_buffer("parts", self.weights.argmax(dim=1))
        self.use_pca = use_pca
        if use_pca and pca_components is None:
            raise ValueError(f"{name} has no PCA pose space")
        if pca_components is not None:
            if not 1 <= num_pca_comps <= 45:
                raise ValueError(f"num_pca_comps must be 1..45, got {num_pca_comps}")
            self.num_pca_comps = num_pca_comps
            self.register_buffer("pca_components", _t(pca_components, dtype)[:num_pca_comps])
            mean = np.zeros(45) if flat_hand_mean or pca_mean is None else np.asarray(pca_mean)
            self.register_buffer("pca_mean", _t(mean, dtype))
        else:
            self.num_pca_comps = 0
            self.pca_components = None
            self.register_buffer("pca_mean", torch.zeros(45, dtype=dtype))
        # (15, 3, 2): per finger joint and axis of its axis-angle, [low, high] radians; None: unlimited.
        self.register_buffer("joint_limits", None if joint_limits is None else _t(joint_limits, dtype))

    # ------------------------------------------------------------------ sizes

    @property
    def n_verts(self) -> int:
        return self.v_template.shape[0]

    @property
    def n_shape(self) -> int:
        return self.shapedirs.shape[-1]

    @property
    def pose_dim(self) -> int:
        return 3 + self.num_pca_comps if self.use_pca else 48

    # ------------------------------------------------------------------ pose spaces

    def pca_to_axis_angle(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, 3 + k) global + PCA coefficients -> (B, 48) axis-angle (PCA mean added)."""
        if self.pca_components is None:
            raise ValueError(f"{self.name} has no PCA pose space")
        fingers = pose[:, 3:] @ self.pca_components[: pose.shape[1] - 3] + self.pca_mean
        return torch.cat([pose[:, :3], fingers], dim=1)

    def axis_angle(self, pose: torch.Tensor) -> torch.Tensor:
        """Any accepted pose -> (B, 16, 3) axis-angle."""
        if pose.dim() == 3:
            pose = pose.reshape(pose.shape[0], -1)
        if self.use_pca:
            if pose.shape[1] != self.pose_dim:
                raise ValueError(f"pose: expected (B, {self.pose_dim}) global + PCA, got {tuple(pose.shape)}")
            pose = self.pca_to_axis_angle(pose)
        elif pose.shape[1] != 48:
            raise ValueError(f"pose: expected (B, 48) or (B, 16, 3) axis-angle, got {tuple(pose.shape)}")
        return pose.reshape(pose.shape[0], 16, 3)

    # ------------------------------------------------------------------ forward

    def forward(self, pose: torch.Tensor, betas: torch.Tensor | None = None,
                trans: torch.Tensor | None = None) -> HandOutput:
        pose = pose.to(self.v_template.dtype)
        aa = pose if pose.dim() == 4 and pose.shape[1:] == (16, 3, 3) else self.axis_angle(pose)
        b = aa.shape[0]
        if betas is None:
            betas = aa.new_zeros(b, self.n_shape)
        if betas.shape != (b, self.n_shape):
            raise ValueError(f"betas: expected ({b}, {self.n_shape}), got {tuple(betas.shape)}")
        verts, joints16 = lbs(aa, betas.to(aa.dtype), self.v_template, self.shapedirs, self.posedirs,
                              self.j_regressor, self.parents, self.weights)
        if trans is not None:
            if trans.shape != (b, 3):
                raise ValueError(f"trans: expected ({b}, 3), got {tuple(trans.shape)}")
            verts = verts + trans[:, None].to(aa.dtype)
            joints16 = joints16 + trans[:, None].to(aa.dtype)
        tips = verts[:, self.tip_vertices]
        joints = torch.cat([joints16, tips], dim=1)[:, TO_OPENPOSE]
        return HandOutput(verts=verts, joints=joints, joints16=joints16)

    # ------------------------------------------------------------------ helpers

    def rest(self, betas: torch.Tensor | None = None) -> HandOutput:
        dev = self.v_template.device
        return self.forward(torch.zeros(1, 48 if not self.use_pca else self.pose_dim, device=dev), betas)

    def topology(self) -> HandTopology:
        """The simulator's view of this hand: faces, parts (argmax of the skinning weights) and the
        rest pose as the reference shape of the rigid-part mode."""
        with torch.no_grad():
            rest = self.rest().verts[0].double().cpu().numpy()
        return HandTopology(self.faces.cpu().numpy(), self.parts.cpu().numpy(), rest)

    def random_pose(self, n: int, generator: torch.Generator | None = None, global_rot: bool = True) -> torch.Tensor:
        """(n, 48) axis-angle poses that look like hands: finger joints uniform within the model's
        joint limits (or a PCA pose space sample when it has no limits), any global rotation."""
        g = generator  # a CPU generator; the pose is moved to the model's device at the end
        dev, dt = self.v_template.device, self.v_template.dtype
        if self.joint_limits is not None:
            lo, hi = self.joint_limits[..., 0].cpu(), self.joint_limits[..., 1].cpu()
            fingers = (lo + (hi - lo) * torch.rand(n, 15, 3, generator=g, dtype=dt)).reshape(n, 45)
        elif self.pca_components is not None:
            coeffs = torch.randn(n, self.pca_components.shape[0], generator=g, dtype=dt) * 0.8
            fingers = coeffs @ self.pca_components.cpu() + self.pca_mean.cpu()
        else:
            raise ValueError(f"{self.name} has neither joint limits nor a PCA pose space")
        glob = torch.zeros(n, 3, dtype=dt)
        if global_rot:
            axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=dt), dim=1)
            glob = axis * (torch.rand(n, 1, generator=g, dtype=dt) * np.pi)
        return torch.cat([glob, fingers], dim=1).to(dev)

    def clamp_pose(self, pose_aa: torch.Tensor) -> torch.Tensor:
        """Clamp (B, 48) axis-angle finger values into the joint limits (global rotation untouched)."""
        if self.joint_limits is None:
            return pose_aa
        fingers = pose_aa[:, 3:].reshape(-1, 15, 3)
        fingers = torch.max(torch.min(fingers, self.joint_limits[..., 1]), self.joint_limits[..., 0])
        return torch.cat([pose_aa[:, :3], fingers.reshape(-1, 45)], dim=1)
