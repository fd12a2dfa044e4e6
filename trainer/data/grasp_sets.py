"""Ground-truth grasps of the synthetic generator: :class:`GraspSet` (hand parameters, the object's pose and
the ground truth's simulated stability), made and simulated by :func:`make_grasps`.

Frames: the camera frame (OpenCV, gravity +y), metres, radians.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from protocol import STATUS_OK, SimProfile

from ..labels.configs import Config, simulate_configs
from ..labels.jobs import stable_flags
from .synth import SynthGenerator

@dataclass
class GraspSet:
    """Ground-truth grasps: hand parameters in the camera frame, the object's pose, and the simulated
    stability of the ground truth. ``names[obj_index[i]]`` is sample i's object."""

    names: list[str]
    pose: np.ndarray  # (N, 48) axis-angle, joint 0 the global rotation
    betas: np.ndarray  # (N, n_shape)
    trans: np.ndarray  # (N, 3)
    obj_index: np.ndarray  # (N,)
    obj_rot: np.ndarray  # (N, 3, 3)
    obj_trans: np.ndarray  # (N, 3)
    gt_sd_m: np.ndarray  # (N,) simulated SD of the ground truth
    gt_stable: np.ndarray  # (N,)

    def __len__(self) -> int:
        return len(self.pose)

    def subset(self, idx) -> "GraspSet":
        idx = np.asarray(idx)
        return GraspSet(self.names, *(getattr(self, f.name)[idx] for f in fields(self) if f.name != "names"))

    def save(self, path: str | Path) -> None:
        from simworker.results import write_npz_atomic

        write_npz_atomic(path, {"names": np.array(self.names), **{f.name: getattr(self, f.name) for f in fields(self)
                                                                   if f.name != "names"}})

    @classmethod
    def load(cls, path: str | Path) -> "GraspSet":
        with np.load(path, allow_pickle=False) as d:
            return cls([str(n) for n in d["names"]], *(d[f.name] for f in fields(cls) if f.name != "names"))


def scene_arrays(scenes, names: list[str]) -> dict[str, np.ndarray]:
    """Ground-truth grasps (scenes of a SynthGenerator) as arrays, camera frame; ``obj_index`` into ``names``."""
    return {"pose": np.stack([s.pose for s in scenes]), "betas": np.stack([s.betas for s in scenes]),
            "trans": np.stack([s.trans for s in scenes]),
            "obj_index": np.array([names.index(s.obj.name) for s in scenes]),
            "obj_rot": np.stack([s.obj_rot for s in scenes]), "obj_trans": np.stack([s.obj_trans for s in scenes])}


def grasp_arrays(gen, indices, names: list[str]) -> dict[str, np.ndarray]:
    """Ground-truth grasps ``indices`` of a SynthGenerator as arrays, with their indices (``grasp``)."""
    return {**scene_arrays([gen.scene(int(i)) for i in indices], names), "grasp": np.asarray(indices)}


def make_grasps(num: int, seed: int, objects: list[str], hand, labels, profile: SimProfile, progress=None) -> GraspSet:
    """``num`` grasps of the synthetic generator (seed ``seed``: the same grasps every time), their
    ground truth simulated through ``labels`` (a pool or a CachedLabeller) with ``profile``."""
    gen = SynthGenerator(copy.deepcopy(hand), objects, seed, image_size=64)
    scenes = []
    for i in range(num):
        scenes.append(gen.scene(i))
        if progress:
            progress(1)
    names = sorted({s.obj.name for s in scenes})
    a = scene_arrays(scenes, names)
    g = GraspSet(names, a["pose"], a["betas"], a["trans"], a["obj_index"], a["obj_rot"], a["obj_trans"], np.zeros(num),
                 np.zeros(num, bool))
    objs = {s.obj.name: s.obj for s in scenes}
    cfg = Config.of_grasps(g, hand)
    results = simulate_configs(labels, cfg, [objs[n].as_asset() for n in names], hand.topology(), profile, "gt",
                               hand=hand)
    g.gt_sd_m = np.array([r.displacement_m if r.status == STATUS_OK else np.nan for r in results])
    g.gt_stable = stable_flags(results)
    return g
