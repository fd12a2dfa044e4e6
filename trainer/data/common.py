"""What the DexYCB and HO3D loaders share: file checks with clear errors, images, projection and
boxes, OBJ vertices, the MANO model they decode with, and a JSON cache of the filtered frame index.

Units: metres for 3D points, pixels for 2D; ``K`` is an OpenCV intrinsics matrix (x right, y down,
z forward).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..hand.mano import load_mano
from ..hand.model import HandModel


def require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise FileNotFoundError(f"{what} not found: expected the directory {path}")
    return path


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: expected {path}")
    return path


def load_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB, whatever the file's mode (JPEG, PNG with alpha, palette)."""
    require_file(path, "image")
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


def project(K: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) pixels. Points must have z > 0."""
    uvw = pts_cam @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:3]


def in_image(K: np.ndarray, pts_cam: np.ndarray, width: int, height: int) -> bool:
    """All (N, 3) camera-frame points in front of the camera and projecting into [0, width) x [0, height)."""
    if not np.all(pts_cam[:, 2] > 0):
        return False
    uv = project(K, pts_cam)
    return bool(np.all((uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)))


def bbox_around(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(4,) x0, y0, x1, y1 around the points, clipped to the image (objects may reach past its edge)."""
    lo = np.clip(uv.min(axis=0), 0, [width, height])
    hi = np.clip(uv.max(axis=0), 0, [width, height])
    return np.array([lo[0], lo[1], hi[0], hi[1]], dtype=np.float64)


def read_obj_vertices(path: Path) -> np.ndarray:
    """(V, 3) vertex positions of an OBJ file (only ``v`` lines: faces and textures are not needed for boxes)."""
    require_file(path, "object model")
    verts = []
    with open(path, "r", errors="replace") as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
    if not verts:
        raise ValueError(f"{path}: no vertices")
    return np.asarray(verts, dtype=np.float64)


def right_mano(mano_dir: str | os.PathLike) -> HandModel:
    """The right MANO model in float64, poses as 48 absolute axis-angle values (no PCA, so the zero
    pose is the flat hand). Its PCA basis and mean (MANO's ``hands_mean``, since flat_hand_mean is
    False) stay available through ``pca_to_axis_angle`` for DexYCB's PCA poses."""
    return load_mano(mano_dir, "right", use_pca=False, flat_hand_mean=False, dtype=torch.float64)


def run_mano(model: HandModel, pose_aa: np.ndarray, betas: np.ndarray, trans: np.ndarray):
    """(verts (V, 3), joints (21, 3) OpenPose order) in metres for one hand."""
    with torch.no_grad():
        out = model(torch.as_tensor(pose_aa, dtype=torch.float64)[None],
                    torch.as_tensor(betas, dtype=torch.float64)[None],
                    torch.as_tensor(trans, dtype=torch.float64)[None])
    return out.verts[0].numpy(), out.joints[0].numpy()


def root_joint(model: HandModel, betas: np.ndarray) -> np.ndarray:
    """(3,) MANO's root joint for these betas, before any translation: the point the global rotation
    turns about (it does not depend on the pose)."""
    with torch.no_grad():
        return model.rest(torch.as_tensor(betas, dtype=torch.float64)[None]).joints16[0, 0].numpy()


def cached_index(cache_path: str | os.PathLike | None, key: dict, build) -> list:
    """The frame index from ``cache_path`` when it was built with the same ``key`` (root, split and
    filter settings), else ``build()``, written there for next time. Scanning every label file of a
    full data set takes minutes; the cache makes later runs start at once."""
    if cache_path is None:
        return build()
    path = Path(cache_path)
    if path.is_file():
        with open(path) as f:
            stored = json.load(f)
        if stored.get("key") == key:
            return [tuple(x) for x in stored["frames"]]
    frames = build()
    from simworker.results import atomic_write

    with atomic_write(path, "w") as f:  # a reader never sees half a file
        json.dump({"key": key, "frames": [list(x) for x in frames]}, f)
    return frames
