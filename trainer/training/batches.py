"""Deterministic batches for training and evaluation: the same (seed, step) always gives the same samples,
crops and augmentation, so training can stop anywhere and resume exactly.

Everything a batch needs about its objects (canonical corners, symmetries, the surface sample and SDF
grid for DeepSim, the simulation asset) comes from one :class:`ObjectTable` built for the data set.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from ..data.crop import training_arrays
from ..data.sample import HandObjectSample
from ..geometry import ObjectGeometry, SDFGrid
from ..objects import ObjectModel, load_object


class ObjectTable:
    """The objects of a data set by index, with everything derived from them."""

    def __init__(self, names: list[str], ycb_root: str | None = None, sdf_resolution: int = 48):
        self.names = sorted(set(names))
        self.sdf_resolution = sdf_resolution
        self.index = {n: i for i, n in enumerate(self.names)}
        self.models: list[ObjectModel] = [load_object(n, ycb_root) for n in self.names]
        self.geometry = [ObjectGeometry(m.name, torch.tensor(m.surface_points, dtype=torch.float32),
                                        SDFGrid.from_mesh(m.verts, m.faces, sdf_resolution)) for m in self.models]
        s = max(len(m.symmetries) for m in self.models)
        sym = np.tile(np.eye(3), (len(self.models), s, 1, 1))  # padded with identities
        for i, m in enumerate(self.models):
            sym[i, : len(m.symmetries)] = m.symmetries
        self.symmetries = torch.tensor(sym, dtype=torch.float32)
        self.corners = torch.tensor(np.stack([m.corners for m in self.models]), dtype=torch.float32)

    def to(self, device) -> "ObjectTable":
        """Move the tensors the losses and DeepSim's features read (surface samples, SDF grids, corners,
        symmetries) to ``device``, in place; the meshes stay numpy arrays."""
        self.geometry = [ObjectGeometry(g.name, g.points.to(device), g.sdf.to(device)) for g in self.geometry]
        self.symmetries, self.corners = self.symmetries.to(device), self.corners.to(device)
        return self

    def assets(self) -> list:
        """The objects' meshes as simulation assets (``protocol.ObjectMesh``), to serve to workers."""
        return [m.as_asset() for m in self.models]

    def model_of(self, name: str) -> ObjectModel:
        return self.models[self.index[str(name)]]


@dataclass
class Batch:
    indices: list[int]
    images: torch.Tensor  # (B, 3, S, S) in [0, 1]
    K: torch.Tensor  # (B, 3, 3) crop intrinsics
    joints: torch.Tensor  # (B, 21, 3)
    uvd: torch.Tensor  # (B, 22, 3)
    verts: torch.Tensor | None  # (B, V, 3) or None
    obj_rot: torch.Tensor
    obj_trans: torch.Tensor
    obj_index: torch.Tensor  # (B,) into the ObjectTable
    gt_stable: list[bool | None]
    gt_displacement_m: list[float | None]

    def __len__(self) -> int:
        return len(self.indices)

    TENSORS = ("images", "K", "joints", "uvd", "verts", "obj_rot", "obj_trans", "obj_index")

    def _map(self, fn) -> "Batch":
        return dataclasses.replace(self, **{k: None if getattr(self, k) is None else fn(getattr(self, k))
                                            for k in self.TENSORS})

    def to(self, device, non_blocking: bool = False) -> "Batch":
        """The batch with its tensors on ``device`` (from pinned memory, ``non_blocking`` copies overlap)."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "Batch":
        """Page-locked copies of the tensors (a DataLoader with ``pin_memory`` calls this)."""
        return self._map(lambda t: t.pin_memory())


def make_batch(samples: list[HandObjectSample], indices: list[int], table: ObjectTable, image_size: int,
               jitter: float, rng: np.random.Generator | None) -> Batch:
    arrays = [training_arrays(samples[i], image_size, jitter, rng) for i in indices]
    f = lambda k: torch.tensor(np.stack([a[k] for a in arrays]), dtype=torch.float32)  # noqa: E731
    verts = f("verts") if all("verts" in a for a in arrays) else None
    return Batch(
        indices=list(indices),
        images=torch.tensor(np.stack([a["image"] for a in arrays])).permute(0, 3, 1, 2).float() / 255.0,
        K=f("K"), joints=f("joints3d"), uvd=f("uvd"), verts=verts, obj_rot=f("obj_rot"), obj_trans=f("obj_trans"),
        obj_index=torch.tensor([table.index[samples[i].obj_name] for i in indices]),
        gt_stable=[samples[i].gt_stable for i in indices],
        gt_displacement_m=[samples[i].gt_displacement_m for i in indices],
    )


class Batcher:
    """Epochs are permutations drawn from (seed, epoch); a step's crop jitter from (seed, step)."""

    def __init__(self, samples: list[HandObjectSample], table: ObjectTable, batch_size: int, image_size: int,
                 seed: int, jitter: float):
        if len(samples) < batch_size:
            raise ValueError(f"{len(samples)} training samples, fewer than the batch size {batch_size}")
        self.samples, self.table = samples, table
        self.batch_size, self.image_size, self.seed, self.jitter = batch_size, image_size, seed, jitter
        self.per_epoch = len(samples) // batch_size
        self._perm_epoch, self._perm = -1, None

    def indices(self, step: int) -> list[int]:
        epoch, k = divmod(step, self.per_epoch)
        if epoch != self._perm_epoch:
            self._perm = np.random.default_rng([self.seed, epoch, 7]).permutation(len(self.samples))
            self._perm_epoch = epoch
        return self._perm[k * self.batch_size:(k + 1) * self.batch_size].tolist()

    def batch(self, step: int, augment: bool = True) -> Batch:
        rng = np.random.default_rng([self.seed, step, 11])
        return make_batch(self.samples, self.indices(step), self.table, self.image_size,
                          self.jitter if augment else 0.0, rng)
