"""The PREDICTIONS.npz file (docs/protocol.md): reading it and checking it, once, for every command that
takes one (``trainer evaluate --predictions``, ``trainer refine``).

Arrays, camera frame, metres: ``hand_verts`` (N, V, 3), ``hand_faces`` (F, 3) indices into the V vertices,
``hand_parts`` (V,), ``obj_name`` (N,) strings, ``obj_rot`` (N, 3, 3) rotations, ``obj_trans`` (N, 3);
optional ``joints3d`` (N, 21, 3), ``hand_rest_verts`` (V, 3) (the hand's rest pose, from which the fast
rigid-part profile compiles its part shapes), the ground truth ``gt_joints3d`` (N, 21, 3), ``gt_obj_rot`` (N, 3, 3),
``gt_obj_trans`` (N, 3), ``data_kind`` (a string), and the hand's articulation, all four or none:
``hand_model`` (a string: procedural, mano-right, mano-left), ``hand_pose`` (N, 16, 3) axis-angle per joint
(joint 0 the global rotation about the root), ``hand_betas`` (N, S) and ``hand_trans`` (N, 3), such that
the hand model's mesh of them is ``hand_verts`` (what ``trainer refine --moves ...fingers`` bends the fingers
through). Anything else in the file is carried along.

:func:`load_predictions` raises :class:`PredictionsError` (a ValueError) with one line that names the
file, the key and, for a bad value, the first row that has it: a file numpy cannot read as an npz, a
missing key, a wrong shape or type, a vertex count other than the topology's, a non-finite value, an
``obj_rot`` that is not a rotation. :func:`check_objects` names the first row whose object is unknown.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

REQUIRED = ("hand_verts", "hand_faces", "hand_parts", "obj_name", "obj_rot", "obj_trans")
# per-row arrays: key -> shape after the row axis (V: the topology's vertex count)
PER_ROW = {"hand_verts": ("V", 3), "obj_rot": (3, 3), "obj_trans": (3,), "joints3d": (21, 3),
           "gt_joints3d": (21, 3), "gt_obj_rot": (3, 3), "gt_obj_trans": (3,), "hand_pose": (16, 3),
           "hand_betas": ("S",), "hand_trans": (3,)}
ARTICULATION = ("hand_model", "hand_pose", "hand_betas", "hand_trans")  # all four or none
SHARED = ("hand_faces", "hand_parts", "hand_rest_verts", "hand_model", "data_kind")  # one for all the rows
ROTATION_TOL = 1e-3  # |R^T R - I| and |det R - 1|: float32 round trips stay far below, a wrong layout far above


class PredictionsError(ValueError):
    """What is wrong with a PREDICTIONS file, in one line."""


def _read(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise PredictionsError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        raise PredictionsError(f"{path}: not an .npz file (write it with numpy.savez)")
    try:
        with np.load(path, allow_pickle=False) as d:
            return {k: d[k] for k in d.files}
    except ValueError as exc:  # an object array: numpy would need pickle to read it
        raise PredictionsError(f"{path}: an array holds Python objects (save strings and numbers, not objects): "
                               f"{exc}") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise PredictionsError(f"{path}: unreadable npz ({exc})") from None


def _first_bad_row(bad: np.ndarray) -> int:
    return int(np.flatnonzero(bad.reshape(len(bad), -1).any(1))[0])


def check_predictions(pred: dict[str, np.ndarray], where: str = "predictions") -> dict[str, np.ndarray]:
    """``pred`` checked (see the module docstring), with ``obj_name`` as strings; PredictionsError if not."""
    for k in REQUIRED:
        if k not in pred:
            raise PredictionsError(f"{where}: missing array {k!r} (needs {', '.join(REQUIRED)})")
    faces, parts = pred["hand_faces"], pred["hand_parts"]
    if parts.ndim != 1 or len(parts) == 0 or not np.issubdtype(parts.dtype, np.integer):
        raise PredictionsError(f"{where}: 'hand_parts' must be integers of shape (V,), got {parts.dtype} {parts.shape}")
    n_verts = len(parts)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or not np.issubdtype(faces.dtype, np.integer):
        raise PredictionsError(f"{where}: 'hand_faces' must be integers of shape (F, 3), got {faces.dtype} "
                               f"{faces.shape}")
    if faces.min() < 0 or faces.max() >= n_verts:
        raise PredictionsError(f"{where}: 'hand_faces' indexes vertex {int(faces.max())} of a {n_verts}-vertex "
                               "topology ('hand_parts' has one entry per vertex)")
    names = pred["obj_name"]
    if names.ndim != 1 or names.dtype.kind not in "US":
        raise PredictionsError(f"{where}: 'obj_name' must be strings of shape (N,), got {names.dtype} {names.shape}")
    n = len(names)
    if n == 0:
        raise PredictionsError(f"{where}: no predictions ('obj_name' is empty)")
    if "gt_joints3d" in pred and "joints3d" not in pred:
        raise PredictionsError(f"{where}: 'gt_joints3d' without 'joints3d' (the predicted joints MJE compares)")
    have = [k for k in ARTICULATION if k in pred]
    if have and len(have) < len(ARTICULATION):
        missing = [k for k in ARTICULATION if k not in pred]
        raise PredictionsError(f"{where}: the hand's articulation is {', '.join(ARTICULATION)} together; "
                               f"{', '.join(map(repr, missing))} missing")
    if have and (pred["hand_model"].ndim != 0 or pred["hand_model"].dtype.kind not in "US"):
        raise PredictionsError(f"{where}: 'hand_model' must be one string (procedural, mano-right, mano-left)")
    for k, tail in PER_ROW.items():
        if k not in pred:
            continue
        a = pred[k]
        n_shape = a.shape[1] if a.ndim == 2 else -1
        want = (n, *(n_verts if t == "V" else n_shape if t == "S" else t for t in tail))
        if a.shape != want:
            hint = (f" (the topology has {n_verts} vertices)" if k == "hand_verts" and a.ndim == 3
                    and a.shape[0] == n and a.shape[2] == 3 else "")
            raise PredictionsError(f"{where}: {k!r} has shape {a.shape}, expected {want}{hint}")
        if not np.issubdtype(a.dtype, np.floating):
            raise PredictionsError(f"{where}: {k!r} must be floating point, got {a.dtype}")
        bad = ~np.isfinite(a)
        if bad.any():
            raise PredictionsError(f"{where}: {k!r} row {_first_bad_row(bad)} is not finite (NaN or inf)")
    for k in ("obj_rot", "gt_obj_rot"):
        if k in pred:
            r = pred[k].astype(np.float64)
            ortho = np.abs(np.swapaxes(r, 1, 2) @ r - np.eye(3)).max(axis=(1, 2))
            det = np.abs(np.linalg.det(r) - 1.0)
            bad = (ortho > ROTATION_TOL) | (det > ROTATION_TOL)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise PredictionsError(f"{where}: {k!r} row {i} is not a rotation matrix (|R^T R - I| = "
                                       f"{ortho[i]:.3g}, det {np.linalg.det(r[i]):.4g})")
    if "hand_rest_verts" in pred:
        rest = pred["hand_rest_verts"]
        if rest.shape != (n_verts, 3) or not np.issubdtype(rest.dtype, np.floating) or not np.isfinite(rest).all():
            raise PredictionsError(f"{where}: 'hand_rest_verts' must be finite floats of shape ({n_verts}, 3), got "
                                   f"{rest.dtype} {rest.shape}")
    out = dict(pred)
    out["obj_name"] = names.astype(str)
    return out


def load_predictions(path: str | Path) -> dict[str, np.ndarray]:
    """A PREDICTIONS.npz file's arrays, checked (:func:`check_predictions`)."""
    path = Path(path)
    return check_predictions(_read(path), str(path))


def check_objects(pred: dict[str, np.ndarray], where: str = "predictions") -> None:
    """PredictionsError naming the first row whose ``obj_name`` is not a YCB object of the catalog
    (trainer/objects/ids.py)."""
    from ..objects.ids import resolve_name

    for name in sorted(set(pred["obj_name"])):
        try:
            resolve_name(str(name))
        except KeyError as exc:
            i = int(np.flatnonzero(pred["obj_name"] == name)[0])
            raise PredictionsError(f"{where}: 'obj_name' row {i}: {exc.args[0]}") from None


def object_table(pred: dict[str, np.ndarray], ycb_root: str | None, where: str = "predictions"):
    """The predictions' objects as an :class:`~trainer.training.batches.ObjectTable` (the real models under
    ``ycb_root``, else the procedural ones), after :func:`check_objects`; a missing model file is a
    PredictionsError naming it."""
    from ..training.batches import ObjectTable

    check_objects(pred, where)
    try:
        return ObjectTable(sorted(set(pred["obj_name"])), ycb_root)
    except FileNotFoundError as exc:
        raise PredictionsError(f"{where}: {exc}") from None


def topology(pred: dict[str, np.ndarray]):
    """The predictions' hand topology (with its rest pose when the file has one)."""
    from protocol import HandTopology

    return HandTopology(pred["hand_faces"], pred["hand_parts"], pred.get("hand_rest_verts"))


REST_FROM_FILE, REST_FROM_FIRST_ROW = "the file", "the first row"


def known_hand(pred: dict, mano_dir=None):
    """The hand model of the file's mesh when the project knows it, else None: the procedural hand when
    its faces and parts are the file's; MANO (from ``mano_dir``) when the file names it (``hand_model``)
    or when ``mano_dir`` is given and MANO's faces and parts are the file's."""
    from ..hand import load_hand

    name = str(pred["hand_model"]) if "hand_model" in pred else None
    same = lambda h: (h.n_verts == len(pred["hand_parts"]) and np.array_equal(h.faces.numpy(), pred["hand_faces"])  # noqa: E731
                      and np.array_equal(h.parts.numpy(), pred["hand_parts"]))
    if name in (None, "procedural"):
        h = load_hand("procedural")
        if same(h):
            return h
    if mano_dir is not None and (name is None or name.startswith("mano")):
        side = "left" if name is not None and name.endswith("left") else "right"
        h = load_hand("mano", mano_dir, side=side)
        if same(h):
            return h
    return None


def with_rest_pose(pred: dict, mano_dir=None) -> tuple[dict, str]:
    """(``pred`` with ``hand_rest_verts``, where that pose came from): the file's own; else the rest pose of
    the hand model of its mesh where the project knows it (:func:`known_hand`: the procedural hand, MANO
    with ``mano_dir``); else the first row's vertices (every row is finite once checked). The fast
    profile compiles the hand's rigid parts from that pose."""
    if "hand_rest_verts" in pred:
        return pred, REST_FROM_FILE
    out = dict(pred)
    hand = known_hand(pred, mano_dir)
    if hand is not None:
        import torch

        with torch.no_grad():
            out["hand_rest_verts"] = hand.rest().verts[0].double().numpy()
        return out, f"the {hand.name} hand's rest pose"
    out["hand_rest_verts"] = np.asarray(pred["hand_verts"][0], np.float64)
    return out, REST_FROM_FIRST_ROW


def data_kind(pred: dict) -> str | None:
    """The data set kind a predictions file names (``data_kind``), or None."""
    return str(pred["data_kind"]) if "data_kind" in pred else None


def is_real_data(kind: str | None, obj_names) -> bool:
    """Whether predictions are of a real data set (its objects the YCB models): by the data set kind
    where known, else by the objects, real when every one is a YCB object of the catalog."""
    from ..training.config import REAL_DATA_KINDS
    from ..objects.ids import resolve_name

    if kind is not None:
        return str(kind) in REAL_DATA_KINDS
    try:
        for n in obj_names:
            resolve_name(str(n))
    except (KeyError, TypeError):
        return False  # not a catalog object: ObjectTable names it
    return True


def predictions_of_configs(hand, names: list[str], noisy, gt=None, articulation: bool = False) -> dict:
    """A PREDICTIONS dict of configurations (trainer.labels.configs.Config) of ``hand``, objects by index into
    ``names``; with ``gt`` (Config of the same rows) the ground truth's joints and object pose too; with
    ``articulation`` the hand's (``hand_model``, ``hand_pose``, ``hand_betas``, ``hand_trans``: what the
    search needs to move the fingers)."""
    import torch
    from scipy.spatial.transform import Rotation

    with torch.no_grad():
        out = hand(noisy.rot, noisy.betas, noisy.trans)
        g = None if gt is None else hand(gt.rot, gt.betas, gt.trans)
    topo = hand.topology()
    pred = dict(hand_verts=out.verts.double().numpy(), joints3d=out.joints.double().numpy(), hand_faces=topo.faces,
                hand_parts=topo.parts, hand_rest_verts=topo.rest_verts,
                obj_name=np.array(names)[noisy.obj_index.numpy()], obj_rot=noisy.obj_rot.double().numpy(),
                obj_trans=noisy.obj_trans.double().numpy())
    if g is not None:
        pred.update(gt_joints3d=g.joints.double().numpy(), gt_obj_rot=gt.obj_rot.double().numpy(),
                    gt_obj_trans=gt.obj_trans.double().numpy())
    if articulation:
        n = len(noisy)
        pred["hand_model"] = np.array(hand.name)
        pred["hand_pose"] = Rotation.from_matrix(noisy.rot.double().numpy().reshape(-1, 3, 3)).as_rotvec().reshape(n, 16, 3)
        pred["hand_betas"], pred["hand_trans"] = noisy.betas.double().numpy(), noisy.trans.double().numpy()
    return pred
