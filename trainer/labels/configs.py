"""Configurations as tensors: batches of hand-object configurations (:class:`Config`, of a
trainer.data.grasp_sets.GraspSet or any arrays), sent to the simulator by :func:`submit_configs`.

Frames: the camera frame (OpenCV, gravity +y), metres, radians.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from protocol import SimProfile

from ..hand.lbs import axis_angle_to_matrix
from .jobs import jobs_of

# ------------------------------------------------------------------------------------------ configurations


@dataclass
class Config:
    """A batch of hand-object configurations: per-joint rotation matrices (joint 0 global), shape, hand
    translation, object pose and identity; ``hand(...)`` gives the mesh."""

    rot: torch.Tensor  # (B, 16, 3, 3)
    betas: torch.Tensor  # (B, n_shape)
    trans: torch.Tensor  # (B, 3)
    obj_rot: torch.Tensor  # (B, 3, 3)
    obj_trans: torch.Tensor  # (B, 3)
    obj_index: torch.Tensor  # (B,)

    def __len__(self) -> int:
        return len(self.rot)

    @classmethod
    def of_grasps(cls, g, hand, idx=None) -> "Config":
        idx = np.arange(len(g)) if idx is None else np.asarray(idx)
        t = lambda a: torch.tensor(a[idx], dtype=torch.float32)  # noqa: E731
        return cls(axis_angle_to_matrix(hand.axis_angle(t(g.pose))), t(g.betas), t(g.trans), t(g.obj_rot),
                   t(g.obj_trans), torch.tensor(g.obj_index[idx]))

    def detach(self) -> "Config":
        return Config(*(x.detach() for x in (self.rot, self.betas, self.trans, self.obj_rot, self.obj_trans)),
                      self.obj_index)

    def select(self, idx) -> "Config":
        """The configurations ``idx`` (a slice, indices or a boolean mask)."""
        return Config(*(getattr(self, f.name)[idx] for f in fields(self)))

    @classmethod
    def cat(cls, parts: list["Config"]) -> "Config":
        return cls(*(torch.cat([getattr(p, f.name) for p in parts]) for f in fields(cls)))


def simulate_configs(labels, cfg: Config, objects: list, topology, profile: SimProfile, tag: str,
                     hand=None, verts: torch.Tensor | None = None, gradient: bool = False):
    """The simulator's results for every configuration of ``cfg`` (``objects[i]`` the asset of object
    index i), in order; ``verts`` if already computed, else from ``hand``."""
    return [f.result() for f in submit_configs(labels, cfg, objects, topology, profile, tag, hand, verts, gradient)]


def submit_configs(labels, cfg: Config, objects: list, topology, profile: SimProfile, tag: str,
                   hand=None, verts: torch.Tensor | None = None, gradient: bool = False) -> list:
    """:func:`simulate_configs` without waiting: the futures of the results, in order."""
    if verts is None:
        with torch.no_grad():
            verts = hand(cfg.rot, cfg.betas, cfg.trans).verts
    labels.add_assets(topology, *objects)
    jobs = jobs_of([f"{tag}-{i}" for i in range(len(cfg))], verts, topology,
                   [objects[int(k)].hash for k in cfg.obj_index], cfg.obj_rot, cfg.obj_trans, profile, gradient)
    return labels.submit_many(jobs)
