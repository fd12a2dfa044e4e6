"""The base hand-object pose network (DeepSimHO Section 3.1; Sun et al.'s integral regression).

image crop -> ResNet encoder -> deconvolutions -> 22 2.5D heatmaps (21 hand joints and the object
centre) -> soft-argmax (u, v in crop pixels, z relative to the hand root in [-R, R]) -> camera frame
with the crop intrinsics and the root depth -> IK network -> hand pose and shape -> hand mesh from the
hand model, placed at the root. The root depth comes from a head on the pooled features that predicts
it in units of the crop's focal length, z_root * S / sqrt(fx fy) (the metric width the crop spans at
the hand, RootNet's normalisation), which a network can read off a resized crop; solving it from a
reference bone's length (Iqbal et al. 2018) is ill-conditioned while the 2D joints are still poor.
With ``skips`` (the synthetic CPU configuration), each deconvolution's output also receives a 1x1
projection of the encoder stage at its resolution (layer3, layer2, layer1: a feature pyramid's lateral
connections), so the heatmaps see stride-4 features rather than only what the deconvolutions recover
from the stride-32 map; trained from scratch, that localises keypoints much sooner. Without it the
network is the paper's (Sun et al.'s) plain deconvolution head.
The object rotation comes from a 6D head on the pooled features; its translation is the lifted
object-centre keypoint, i.e. the hand root plus a predicted offset (the paper's "object translation
relative to the hand root from a heatmap").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import torchvision
from torch import nn

from ..training.config import ConfigError
from ..geometry import rot6d_to_matrix
from ..hand import HandModel
from .ik import IKNet

log = logging.getLogger("trainer.models")

N_HAND = 21
ROOT_DEPTH_PRIOR = 0.3  # z_root * S / f: the crop spans about 30 cm at the hand
N_KEYPOINTS = N_HAND + 1  # + object centre
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def resnet_encoder(name: str, weights_dir: str | None = None) -> tuple[nn.Module, int]:
    """A torchvision ResNet without its head. ImageNet weights are loaded when a file for them is
    found locally under torchvision's own file name (``resnet34-b627a593.pth``): in ``weights_dir``, else
    in torchvision's cache ($TORCH_HOME/hub/checkpoints, default ~/.cache/torch/hub/checkpoints);
    nothing is ever downloaded. A file there whose keys or shapes do not fit is a ValueError naming it."""
    ctor = getattr(torchvision.models, name)
    net = ctor(weights=None)
    enum = getattr(torchvision.models, f"ResNet{name[6:]}_Weights").IMAGENET1K_V1
    fname = Path(enum.url).name
    candidates = [Path(weights_dir) / fname] if weights_dir else []
    candidates.append(Path(torch.hub.get_dir()) / "checkpoints" / fname)
    for c in candidates:
        if c.is_file():
            state = torch.load(c, map_location="cpu", weights_only=True)
            own = net.state_dict()
            bad = sorted(set(own) ^ set(state)) if isinstance(state, dict) else ["(not a state dict)"]
            bad += [k for k in own if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
            if bad:
                raise ConfigError(f"ImageNet weights {c}: not torchvision's {name} weights ({len(bad)} keys do not "
                                 f"fit, e.g. {bad[0]}); remove the file or convert it (docs/training.md)")
            net.load_state_dict(state)
            log.info("loaded ImageNet weights %s", c)
            break
    else:
        log.info("no local ImageNet weights for %s (looked for %s): training from scratch", name,
                 ", ".join(map(str, candidates)))
    channels = net.fc.in_features
    net.fc = nn.Identity()
    net.avgpool = nn.Identity()
    return nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool, net.layer1, net.layer2, net.layer3,
                         net.layer4), channels


@dataclass
class BaseOutput:
    uvd: torch.Tensor  # (B, 22, 3): u, v crop pixels, z metres relative to the root
    root_depth_m: torch.Tensor  # (B,) absolute depth of the root joint
    prob_uv: torch.Tensor  # (B, 22, H, W) the heatmaps' image-plane marginals
    prob_z: torch.Tensor  # (B, 22, D) and depth marginals
    joints: torch.Tensor  # (B, 21, 3) camera frame
    root: torch.Tensor  # (B, 3)
    obj_trans: torch.Tensor  # (B, 3)
    obj_rot: torch.Tensor  # (B, 3, 3)
    hand_rot: torch.Tensor  # (B, 16, 3, 3) from the IK network
    betas: torch.Tensor  # (B, n_shape)
    verts: torch.Tensor  # (B, V, 3) camera frame
    mesh_joints: torch.Tensor  # (B, 21, 3) the hand model's joints of that mesh


class BaseNet(nn.Module):
    def __init__(self, hand: HandModel, backbone: str = "resnet18", image_size: int = 128,
                 depth_radius_m: float = 0.15, deconv_channels: int = 128,
                 weights_dir: str | None = None, root_depth_range_m: tuple[float, float] = (0.15, 3.0),
                 skips: bool = False):
        super().__init__()
        self.hand = hand
        self.root_depth_range_m = root_depth_range_m  # a guard for untrained networks
        self.image_size = image_size
        self.depth_radius_m = depth_radius_m
        self.encoder, c = resnet_encoder(backbone, weights_dir)
        enc_c = c
        layers = []
        for _ in range(3):  # stride 32 -> 4
            layers += [nn.ConvTranspose2d(c, deconv_channels, 4, 2, 1, bias=False), nn.BatchNorm2d(deconv_channels),
                       nn.ReLU(inplace=True)]
            c = deconv_channels
        self.deconv = nn.Sequential(*layers)
        # torchvision ResNets' stages have 1/8, 1/4 and 1/2 of the last stage's channels (layer1..layer3)
        self.laterals = nn.ModuleList(nn.Conv2d(enc_c // k, deconv_channels, 1) for k in (2, 4, 8)) if skips else None
        self.depth_bins = image_size // 4
        self.heatmaps = nn.Conv2d(c, N_KEYPOINTS * self.depth_bins, 1)
        self.obj_rot_head = nn.Sequential(nn.Linear(enc_c, 256), nn.ReLU(), nn.Linear(256, 6))
        self.root_depth_head = nn.Sequential(nn.Linear(enc_c, 128), nn.ReLU(), nn.Linear(128, 1))
        nn.init.zeros_(self.root_depth_head[-1].weight)
        nn.init.constant_(self.root_depth_head[-1].bias, float(np.log(ROOT_DEPTH_PRIOR)))
        self.ik = IKNet(hand.n_shape)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def encode(self, images: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, S, S) float images in [0, 1] -> the encoder's stage outputs [layer1, ..., layer4]."""
        x = (images - self.mean) / self.std
        stages = []
        for i, module in enumerate(self.encoder):
            x = module(x)
            if i >= 4:  # conv1, bn1, relu, maxpool, then the four stages
                stages.append(x)
        return stages

    def decode(self, stages: list[torch.Tensor]) -> torch.Tensor:
        x = stages[-1]
        for k in range(3):
            x = self.deconv[3 * k: 3 * k + 3](x)
            if self.laterals is not None:
                x = x + self.laterals[k](stages[2 - k])
        return x

    def forward(self, images: torch.Tensor, K: torch.Tensor, features: list[torch.Tensor] | None = None) -> BaseOutput:
        stages = self.encode(images) if features is None else features
        hm = self.heatmaps(self.decode(stages))  # (B, 22 * D, H, W)
        # Under autocast (train.amp) the convolutions above ran in bf16; the soft-argmax, the heads, the
        # IK network and the hand model run in fp32, as does everything that reads their output.
        with torch.autocast(hm.device.type, enabled=False):
            return self._lift(hm.float(), stages[-1].float(), K.float())

    def _lift(self, hm: torch.Tensor, feat: torch.Tensor, K: torch.Tensor) -> BaseOutput:
        b = feat.shape[0]
        d, h, w = self.depth_bins, hm.shape[-2], hm.shape[-1]
        prob = F.softmax(hm.reshape(b, N_KEYPOINTS, -1), dim=-1).reshape(b, N_KEYPOINTS, d, h, w)
        s = self.image_size
        grid = lambda n: (torch.arange(n, dtype=prob.dtype, device=prob.device) + 0.5) / n  # noqa: E731
        prob_uv, prob_z = prob.sum(2), prob.sum((3, 4))
        u = (prob_uv.sum(2) * grid(w)).sum(-1) * s
        v = (prob_uv.sum(3) * grid(h)).sum(-1) * s
        z = ((prob_z * grid(d)).sum(-1) * 2 - 1) * self.depth_radius_m
        uvd = torch.stack([u, v, z], dim=-1)
        # Lift with the crop intrinsics: x_n = K^-1 [u, v, 1], X = x_n (Z_root + z).
        ones = torch.ones_like(u)
        xn = torch.linalg.solve(K, torch.stack([u, v, ones], dim=-1).transpose(1, 2)).transpose(1, 2)
        xn = xn / xn[..., 2:3]
        pooled = feat.mean((2, 3))
        focal = torch.sqrt(K[:, 0, 0] * K[:, 1, 1])
        z_root = (torch.exp(self.root_depth_head(pooled)[:, 0]) * focal / s).clamp(*self.root_depth_range_m)
        pts = xn * (z_root[:, None, None] + z[..., None])
        joints, obj_trans = pts[:, :N_HAND], pts[:, N_HAND]
        root = joints[:, 0]
        obj_rot = rot6d_to_matrix(self.obj_rot_head(pooled))
        hand_rot, betas = self.ik(joints - root[:, None])
        out = self.hand(hand_rot, betas)
        offset = root - out.joints[:, 0]
        return BaseOutput(uvd, z_root, prob_uv, prob_z, joints, root, obj_trans, obj_rot, hand_rot, betas,
                          out.verts + offset[:, None], out.joints + offset[:, None])

    def object_parameters(self) -> list[tuple[nn.Parameter, slice | None]]:
        """The parameters that move the object's pose and nothing of the hand's, with the rows of each
        that do (None: all of it): the rotation head, and the object-centre keypoint's output channels of
        the last heatmap layer (the deconvolutions, the root depth and the IK network are shared with
        the hand). Channel k * depth_bins + d is depth bin d of keypoint k; the object is the last."""
        rows = slice(N_HAND * self.depth_bins, N_KEYPOINTS * self.depth_bins)
        return [(self.heatmaps.weight, rows), (self.heatmaps.bias, rows),
                *((p, None) for p in self.obj_rot_head.parameters())]

    def encoder_parameters(self):
        return self.encoder.parameters()

    def head_parameters(self):
        skip = {id(p) for p in self.encoder.parameters()} | {id(p) for p in self.hand.parameters()}
        return [p for p in self.parameters() if id(p) not in skip]
