"""``CONFIGS.npz``: a batch of configurations of one hand topology and one object (docs/protocol.md).

Arrays (metres; simulation frame = camera frame):
  hand_verts (N, V, 3) float; hand_faces (F, 3) int; hand_parts (V,) int, or hand_weights (V, J) float
  (parts = argmax); obj_verts (M, 3) float and obj_faces (K, 3) int in the object's canonical frame;
  obj_rot (N, 3, 3) and obj_trans (N, 3) float with x_sim = R @ x_obj + t; optional gravity (3,);
  optional hand_rest_verts (V, 3): the reference pose of the rigid-part mode (default: the first row
  whose values are all finite).

A file that cannot be used as a whole (missing array, wrong dtype or shape, an object mesh that is not
watertight) raises :class:`ConfigFileError` with one line; bad values in one row do not: that row is
answered ``invalid`` by the simulator.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import HandTopology, ObjectMesh, ProtocolError, SimJob, SimProfile
from protocol.messages import check_array, check_mesh_indices

from .hand import parts_from_weights
from .objects import ObjectMeshError, check_object_mesh


class ConfigFileError(ValueError):
    """The whole file is unusable; the message is one line naming the array and the problem."""


@dataclass(eq=False)
class ConfigBatch:
    topology: HandTopology
    object: ObjectMesh
    hand_verts: np.ndarray  # (N, V, 3) float64
    obj_rot: np.ndarray  # (N, 3, 3)
    obj_trans: np.ndarray  # (N, 3)
    gravity_mps2: np.ndarray | None = None  # (3,)

    def __len__(self) -> int:
        return len(self.hand_verts)

    def job(self, i: int, profile: SimProfile, job_id: str | None = None) -> SimJob:
        return SimJob.of(str(i) if job_id is None else job_id, hand_verts=self.hand_verts[i], hand=self.topology,
                         obj=self.object, obj_rot=self.obj_rot[i], obj_trans=self.obj_trans[i], profile=profile,
                         gravity_mps2=self.gravity_mps2)

    def jobs(self, profile: SimProfile) -> list[SimJob]:
        return [self.job(i, profile) for i in range(len(self))]


def _arr(d, key: str, *, kinds: str, shape: tuple, dtype) -> np.ndarray:
    if key not in d:
        raise ConfigFileError(f"missing array {key!r}")
    try:
        return check_array(d[key], key, kinds=kinds, shape=shape, dtype=dtype)
    except ProtocolError as exc:
        raise ConfigFileError(str(exc)) from None


def first_finite_row(hand_verts: np.ndarray) -> int | None:
    ok = np.isfinite(hand_verts).all(axis=(1, 2))
    return int(np.argmax(ok)) if ok.any() else None


def load_configs(path: str | Path) -> ConfigBatch:
    path = Path(path)
    try:
        npz = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ConfigFileError("no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ConfigFileError(f"not a readable .npz file ({exc.__class__.__name__})") from None
    try:
        d = {}
        for k in npz.files:
            try:
                d[k] = npz[k]
            except ValueError as exc:  # object arrays need pickle, which we refuse
                raise ConfigFileError(f"array {k!r} cannot be read without pickle ({exc})") from None
    finally:
        npz.close()

    hv = _arr(d, "hand_verts", kinds="f", shape=(None, None, 3), dtype=np.float64)
    n, v = hv.shape[:2]
    if n == 0:
        raise ConfigFileError("hand_verts: no configurations (N = 0)")
    faces = _arr(d, "hand_faces", kinds="iu", shape=(None, 3), dtype=np.int64)
    if "hand_parts" in d:
        parts = _arr(d, "hand_parts", kinds="iu", shape=(v,), dtype=np.int64)
    elif "hand_weights" in d:
        weights = _arr(d, "hand_weights", kinds="f", shape=(v, None), dtype=np.float64)
        if not np.isfinite(weights).all():
            raise ConfigFileError("hand_weights: contains NaN or Inf")
        parts = parts_from_weights(weights)
    else:
        raise ConfigFileError("missing array 'hand_parts' (or 'hand_weights')")
    obj_verts = _arr(d, "obj_verts", kinds="f", shape=(None, 3), dtype=np.float64)
    obj_faces = _arr(d, "obj_faces", kinds="iu", shape=(None, 3), dtype=np.int64)
    rot = _arr(d, "obj_rot", kinds="f", shape=(n, 3, 3), dtype=np.float64)
    trans = _arr(d, "obj_trans", kinds="f", shape=(n, 3), dtype=np.float64)
    gravity = None
    if "gravity" in d:
        gravity = _arr(d, "gravity", kinds="f", shape=(3,), dtype=np.float64)
        if not np.isfinite(gravity).all():
            raise ConfigFileError("gravity: contains NaN or Inf")
    try:
        check_mesh_indices(faces, v, "hand_faces")
        check_mesh_indices(obj_faces, len(obj_verts), "obj_faces")
    except ProtocolError as exc:
        raise ConfigFileError(str(exc)) from None
    if parts.min() < 0:
        raise ConfigFileError("hand_parts: part labels must be >= 0")
    try:
        check_object_mesh(obj_verts, obj_faces, "obj_verts/obj_faces")
    except ObjectMeshError as exc:
        raise ConfigFileError(str(exc)) from None

    if "hand_rest_verts" in d:
        rest = _arr(d, "hand_rest_verts", kinds="f", shape=(v, 3), dtype=np.float64)
        if not np.isfinite(rest).all():
            raise ConfigFileError("hand_rest_verts: contains NaN or Inf")
    else:
        row = first_finite_row(hv)
        rest = None if row is None else hv[row]
    return ConfigBatch(HandTopology(faces, parts, rest), ObjectMesh(obj_verts, obj_faces), hv, rot, trans, gravity)


def save_configs(path: str | Path, batch: ConfigBatch) -> None:
    arrays = dict(
        hand_verts=batch.hand_verts, hand_faces=batch.topology.faces, hand_parts=batch.topology.parts,
        obj_verts=batch.object.verts, obj_faces=batch.object.faces, obj_rot=batch.obj_rot, obj_trans=batch.obj_trans,
    )
    if batch.gravity_mps2 is not None:
        arrays["gravity"] = batch.gravity_mps2
    if batch.topology.rest_verts is not None:
        arrays["hand_rest_verts"] = batch.topology.rest_verts
    from .results import write_npz_atomic

    write_npz_atomic(path, arrays)
