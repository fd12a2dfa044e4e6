"""Message types of the contract: assets, a simulation job, its result, and their batches.

Frames and units: ``hand_verts`` are metres in the simulation frame (the OpenCV camera frame);
an object's ``verts`` are metres in its canonical frame; a pose maps canonical to simulation
coordinates, ``x_sim = obj_rot @ x_obj + obj_trans``.

``from_wire`` checks structure (types, dtypes, shapes, sizes) and raises :class:`ProtocolError`
naming the field. Values that are well-formed but physically unusable (NaN, a degenerate hand part)
are not a protocol error: the worker answers them with ``status="invalid"`` for that job alone.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field

import numpy as np

from .errors import ProtocolError
from .limits import DEFAULT_LIMITS, Limits

PROTOCOL_VERSION = 1

STATUS_OK = "ok"
STATUS_INVALID = "invalid"  # bad input for this job (NaN, degenerate part, non-rotation, ...)
STATUS_DIVERGED = "diverged"  # the simulation blew up (NaN state, MuJoCo warnings)
STATUS_ERROR = "error"  # the job could not be run here (unknown asset, profile mismatch, internal)
STATUSES = (STATUS_OK, STATUS_INVALID, STATUS_DIVERGED, STATUS_ERROR)

_FLOAT_KINDS = "f"
_INT_KINDS = "iu"
_HASH_HEX_DIGITS = 32


# --------------------------------------------------------------------------- field checks


def _require(d: dict, key: str, path: str):
    if key not in d:
        raise ProtocolError(f"{path}{key}", "missing")
    return d[key]


def check_str(v, path: str, *, max_len: int = 256, allow_empty: bool = False) -> str:
    if not isinstance(v, str):
        raise ProtocolError(path, f"expected a string, got {type(v).__name__}")
    if not allow_empty and not v:
        raise ProtocolError(path, "must not be empty")
    if len(v) > max_len:
        raise ProtocolError(path, f"string of {len(v)} characters, at most {max_len} allowed")
    return v


def check_hash(v, path: str) -> str:
    v = check_str(v, path, max_len=_HASH_HEX_DIGITS)
    if len(v) != _HASH_HEX_DIGITS or any(c not in "0123456789abcdef" for c in v):
        raise ProtocolError(path, f"expected {_HASH_HEX_DIGITS} lowercase hex digits, got {v!r}")
    return v


def check_array(
    v,
    path: str,
    *,
    kinds: str,
    shape: tuple,
    dtype=None,
    max_rows: int | None = None,
) -> np.ndarray:
    """Check an array's dtype kind and shape (``None`` = any length); return it cast to ``dtype``."""
    if not isinstance(v, np.ndarray):
        raise ProtocolError(path, f"expected an array, got {type(v).__name__}")
    if v.dtype.kind not in kinds:
        want = {"f": "float", "iu": "integer", "b": "bool"}.get(kinds, kinds)
        raise ProtocolError(path, f"expected {want} dtype, got {v.dtype}")
    if v.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, v.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ProtocolError(path, f"expected shape {want}, got {tuple(v.shape)}")
    if max_rows is not None and v.ndim and v.shape[0] > max_rows:
        raise ProtocolError(path, f"{v.shape[0]} rows, at most {max_rows} allowed")
    if dtype is not None:
        v = np.ascontiguousarray(v, dtype=dtype)
    return v


def _float_array(d, key, path, shape, max_rows=None):
    return check_array(_require(d, key, path), f"{path}{key}", kinds=_FLOAT_KINDS, shape=shape,
                       dtype=np.float64, max_rows=max_rows)


def _int_array(d, key, path, shape, max_rows=None):
    return check_array(_require(d, key, path), f"{path}{key}", kinds=_INT_KINDS, shape=shape,
                       dtype=np.int64, max_rows=max_rows)


def _flag(d: dict, key: str, path: str, default: bool) -> bool:
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise ProtocolError(f"{path}{key}", f"expected a bool, got {type(v).__name__}")
    return v


def _check_dict(v, path: str) -> dict:
    if not isinstance(v, dict):
        raise ProtocolError(path or "message", f"expected a map, got {type(v).__name__}")
    return v


def content_hash(tag: str, *arrays: np.ndarray) -> str:
    """sha256 over a type tag and each array's dtype, shape and bytes; 32 hex digits."""
    h = hashlib.sha256(tag.encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:_HASH_HEX_DIGITS]


# --------------------------------------------------------------------------- assets


@dataclass(frozen=True, eq=False)
class ObjectMesh:
    """A rigid object's watertight triangle mesh in its canonical frame (metres)."""

    verts: np.ndarray  # (M, 3) float64
    faces: np.ndarray  # (K, 3) int64
    name: str = ""  # informational; not part of the hash

    def __post_init__(self) -> None:
        object.__setattr__(self, "verts", np.ascontiguousarray(self.verts, dtype=np.float64))
        object.__setattr__(self, "faces", np.ascontiguousarray(self.faces, dtype=np.int64))

    @functools.cached_property
    def hash(self) -> str:
        """Computed once: an asset is immutable (a job of thousands names it by this hash)."""
        return content_hash("object-mesh-v1", self.verts, self.faces.astype(np.int32))

    def to_wire(self) -> dict:
        return {"kind": "object_mesh", "name": self.name, "verts": self.verts,
                "faces": self.faces.astype(np.int32)}

    @classmethod
    def from_wire(cls, d, path: str = "", limits: Limits = DEFAULT_LIMITS) -> "ObjectMesh":
        d = _check_dict(d, path)
        verts = _float_array(d, "verts", path, (None, 3), limits.max_object_vertices)
        faces = _int_array(d, "faces", path, (None, 3), limits.max_object_faces)
        check_mesh_indices(faces, len(verts), f"{path}faces")
        name = check_str(d.get("name", ""), f"{path}name", allow_empty=True)
        return cls(verts, faces, name)


@dataclass(frozen=True, eq=False)
class HandTopology:
    """What a hand mesh is, independent of its pose: faces, a part label per vertex, and optionally
    a reference pose (``rest_verts``, metres) that the rigid-part mode compiles its part shapes from."""

    faces: np.ndarray  # (F, 3) int64
    parts: np.ndarray  # (V,) int64, 0..P-1
    rest_verts: np.ndarray | None = None  # (V, 3) float64

    def __post_init__(self) -> None:
        object.__setattr__(self, "faces", np.ascontiguousarray(self.faces, dtype=np.int64))
        object.__setattr__(self, "parts", np.ascontiguousarray(self.parts, dtype=np.int64))
        if self.rest_verts is not None:
            object.__setattr__(self, "rest_verts", np.ascontiguousarray(self.rest_verts, dtype=np.float64))

    @property
    def n_verts(self) -> int:
        return len(self.parts)

    @functools.cached_property
    def hash(self) -> str:
        """Computed once (hashing 60 kB per job held the GIL of a client submitting thousands)."""
        arrays = [self.faces.astype(np.int32), self.parts.astype(np.int32)]
        if self.rest_verts is not None:
            arrays.append(self.rest_verts)
        return content_hash("hand-topology-v1", *arrays)

    def to_wire(self) -> dict:
        d = {"kind": "hand_topology", "faces": self.faces.astype(np.int32), "parts": self.parts.astype(np.int32)}
        if self.rest_verts is not None:
            d["rest_verts"] = self.rest_verts
        return d

    @classmethod
    def from_wire(cls, d, path: str = "", limits: Limits = DEFAULT_LIMITS) -> "HandTopology":
        d = _check_dict(d, path)
        parts = _int_array(d, "parts", path, (None,), limits.max_hand_vertices)
        faces = _int_array(d, "faces", path, (None, 3), 4 * limits.max_hand_vertices)
        check_mesh_indices(faces, len(parts), f"{path}faces")
        if len(parts) and parts.min() < 0:
            raise ProtocolError(f"{path}parts", "part labels must be >= 0")
        rest = None
        if d.get("rest_verts") is not None:
            rest = _float_array(d, "rest_verts", path, (len(parts), 3))
        return cls(faces, parts, rest)


def check_mesh_indices(faces: np.ndarray, n_verts: int, path: str) -> None:
    if len(faces) == 0:
        raise ProtocolError(path, "no faces")
    lo, hi = int(faces.min()), int(faces.max())
    if lo < 0 or hi >= n_verts:
        raise ProtocolError(path, f"face indices must lie in [0, {n_verts - 1}], found [{lo}, {hi}]")


# --------------------------------------------------------------------------- jobs and results


@dataclass(eq=False)
class SimJob:
    """One configuration to simulate: a posed hand mesh and an object pose, assets by content hash."""

    job_id: str
    hand_verts: np.ndarray  # (V, 3) float64, metres, simulation frame
    hand_topology: str  # HandTopology.hash
    object: str  # ObjectMesh.hash
    obj_rot: np.ndarray  # (3, 3) float64, canonical -> simulation
    obj_trans: np.ndarray  # (3,) float64, metres
    profile: str  # profile name
    profile_hash: str  # SimProfile.hash: guards against workers with another version of the profile
    gravity_mps2: np.ndarray | None = None  # (3,) override of the profile's gravity, simulation frame
    # Also return d SD / d (initial object position, rotation) by MuJoCo's finite differences
    # (mjd_transitionFD chained over the run): DeepSimHO's "direct gradient" ablation. Slow.
    gradient: bool = False

    def __post_init__(self) -> None:
        self.hand_verts = np.ascontiguousarray(self.hand_verts, dtype=np.float64)
        self.obj_rot = np.ascontiguousarray(self.obj_rot, dtype=np.float64)
        self.obj_trans = np.ascontiguousarray(self.obj_trans, dtype=np.float64)
        if self.gravity_mps2 is not None:
            self.gravity_mps2 = np.ascontiguousarray(self.gravity_mps2, dtype=np.float64)

    @classmethod
    def of(cls, job_id: str, *, hand_verts, hand: "HandTopology | str", obj: "ObjectMesh | str", obj_rot, obj_trans,
           profile, gravity_mps2=None, gradient: bool = False) -> "SimJob":
        """A job from its assets and its profile, by name: the content hashes and the profile's name and
        hash are filled in (``hand`` and ``obj`` may also be given as their hashes). ``profile`` is a
        :class:`~protocol.profile.SimProfile`."""
        return cls(job_id=job_id, hand_verts=hand_verts, hand_topology=hand if isinstance(hand, str) else hand.hash,
                   object=obj if isinstance(obj, str) else obj.hash, obj_rot=obj_rot, obj_trans=obj_trans,
                   profile=profile.name, profile_hash=profile.hash, gravity_mps2=gravity_mps2, gradient=gradient)

    def to_wire(self) -> dict:
        d = {
            "job_id": self.job_id,
            "hand_verts": self.hand_verts,
            "hand_topology": self.hand_topology,
            "object": self.object,
            "obj_rot": self.obj_rot,
            "obj_trans": self.obj_trans,
            "profile": self.profile,
            "profile_hash": self.profile_hash,
        }
        if self.gravity_mps2 is not None:
            d["gravity_mps2"] = self.gravity_mps2
        if self.gradient:
            d["gradient"] = True
        return d

    @classmethod
    def from_wire(cls, d, path: str = "", limits: Limits = DEFAULT_LIMITS) -> "SimJob":
        d = _check_dict(d, path)
        gravity = None
        if d.get("gravity_mps2") is not None:
            gravity = _float_array(d, "gravity_mps2", path, (3,))
        return cls(
            job_id=check_str(_require(d, "job_id", path), f"{path}job_id"),
            hand_verts=_float_array(d, "hand_verts", path, (None, 3), limits.max_hand_vertices),
            hand_topology=check_hash(_require(d, "hand_topology", path), f"{path}hand_topology"),
            object=check_hash(_require(d, "object", path), f"{path}object"),
            obj_rot=_float_array(d, "obj_rot", path, (3, 3)),
            obj_trans=_float_array(d, "obj_trans", path, (3,)),
            profile=check_str(_require(d, "profile", path), f"{path}profile"),
            profile_hash=check_str(_require(d, "profile_hash", path), f"{path}profile_hash"),
            gravity_mps2=gravity,
            gradient=_flag(d, "gradient", path, default=False),
        )


@dataclass(eq=False)
class SimResult:
    """The simulator's answer for one job. Metric fields are NaN (or False) unless status is ok."""

    job_id: str
    status: str
    error: str = ""
    displacement_m: float = float("nan")  # SD: |object origin after the run - before|
    stable: bool = False  # displacement_m < profile.stable_threshold_m
    contact: bool = False  # hand and object touch at the initial pose
    penetration_m: float = float("nan")  # deepest hand vertex inside the object mesh, >= 0
    final_trans: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    final_rot: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    trajectory: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (S, 3) object origin
    profile: str = ""
    profile_hash: str = ""
    simulator: str = ""  # e.g. "mujoco 4.0.1"
    timing_s: dict = field(default_factory=dict)  # build/compile/step/measure; not part of the label
    # d SD / d initial object state, (6,): position (3), rotation tangent (3); only when the job asked.
    grad_obj: np.ndarray | None = None
    # Which worker answered, as the client that queried it knows it (the key it queried; the label cache
    # keeps it). Filled in by the client, never read from the wire: a worker's word about itself is no proof.
    worker_id: str = ""

    @property
    def worker_s(self) -> float:
        """The worker seconds this label cost: the sum of its timings (``timing_s`` also carries the
        rigid fit's residual, in metres, which is not a time)."""
        return float(sum(v for k, v in self.timing_s.items() if k != "rigid_fit_residual_m"))

    def to_wire(self) -> dict:
        return {
            "job_id": self.job_id,
            "status": self.status,
            "error": self.error,
            "displacement_m": float(self.displacement_m),
            "stable": bool(self.stable),
            "contact": bool(self.contact),
            "penetration_m": float(self.penetration_m),
            "final_trans": np.asarray(self.final_trans, dtype=np.float64),
            "final_rot": np.asarray(self.final_rot, dtype=np.float64),
            "trajectory": np.asarray(self.trajectory, dtype=np.float64),
            "profile": self.profile,
            "profile_hash": self.profile_hash,
            "simulator": self.simulator,
            "timing_s": {k: float(v) for k, v in self.timing_s.items()},
            **({"grad_obj": np.asarray(self.grad_obj, dtype=np.float64)} if self.grad_obj is not None else {}),
        }

    @classmethod
    def from_wire(cls, d, path: str = "", limits: Limits = DEFAULT_LIMITS) -> "SimResult":
        d = _check_dict(d, path)
        status = check_str(_require(d, "status", path), f"{path}status")
        if status not in STATUSES:
            raise ProtocolError(f"{path}status", f"unknown status {status!r}; expected one of {STATUSES}")

        def num(key):
            v = _require(d, key, path)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ProtocolError(f"{path}{key}", f"expected a number, got {type(v).__name__}")
            return float(v)

        def flag(key):
            v = _require(d, key, path)
            if not isinstance(v, bool):
                raise ProtocolError(f"{path}{key}", f"expected a bool, got {type(v).__name__}")
            return v

        timing = _check_dict(d.get("timing_s", {}), f"{path}timing_s")
        return cls(
            # Empty when the job's own id could not be read (a malformed job in a batch).
            job_id=check_str(_require(d, "job_id", path), f"{path}job_id", allow_empty=True),
            status=status,
            error=check_str(d.get("error", ""), f"{path}error", max_len=limits.max_string_chars, allow_empty=True),
            displacement_m=num("displacement_m"),
            stable=flag("stable"),
            contact=flag("contact"),
            penetration_m=num("penetration_m"),
            final_trans=_float_array(d, "final_trans", path, (3,)),
            final_rot=_float_array(d, "final_rot", path, (3, 3)),
            trajectory=_float_array(d, "trajectory", path, (None, 3), 100_000),
            profile=check_str(d.get("profile", ""), f"{path}profile", allow_empty=True),
            profile_hash=check_str(d.get("profile_hash", ""), f"{path}profile_hash", allow_empty=True),
            simulator=check_str(d.get("simulator", ""), f"{path}simulator", allow_empty=True),
            timing_s={str(k): float(v) for k, v in timing.items() if isinstance(v, (int, float))},
            grad_obj=_float_array(d, "grad_obj", path, (6,)) if d.get("grad_obj") is not None else None,
        )


def check_envelope(d, kind: str) -> dict:
    """Check a top-level message's protocol version and kind."""
    d = _check_dict(d, "")
    v = _require(d, "v", "")
    if v != PROTOCOL_VERSION:
        raise ProtocolError("v", f"protocol version {v!r} is not supported; this side speaks {PROTOCOL_VERSION}")
    k = _require(d, "kind", "")
    if k != kind:
        raise ProtocolError("kind", f"expected {kind!r}, got {k!r}")
    return d


def job_batch_to_wire(jobs: list[SimJob]) -> dict:
    return {"v": PROTOCOL_VERSION, "kind": "jobs", "jobs": [j.to_wire() for j in jobs]}


def result_batch_to_wire(results: list[SimResult], timing_s: dict | None = None) -> dict:
    """``timing_s``: optional worker-side times of the whole batch, ``queued`` (arrival to start) and
    ``handle`` (start to reply), so that a client can tell transport from queueing and work."""
    d = {"v": PROTOCOL_VERSION, "kind": "results", "results": [r.to_wire() for r in results]}
    if timing_s:
        d["timing_s"] = {k: float(v) for k, v in timing_s.items()}
    return d


def results_from_wire(d, limits: Limits = DEFAULT_LIMITS) -> list[SimResult]:
    d = check_envelope(d, "results")
    items = _require(d, "results", "")
    if not isinstance(items, list):
        raise ProtocolError("results", f"expected a list, got {type(items).__name__}")
    return [SimResult.from_wire(r, f"results[{i}].", limits) for i, r in enumerate(items)]


# --------------------------------------------------------------------------- batches and errors


@dataclass(eq=False)
class JobProblem:
    """A job in a batch that could not be read; ``job_id`` is what could be recovered of it."""

    index: int
    job_id: str
    error: ProtocolError


def jobs_from_wire(d, limits: Limits = DEFAULT_LIMITS) -> list["SimJob | JobProblem"]:
    """Decode a job batch. The envelope must be valid (else ProtocolError); each malformed job
    becomes a :class:`JobProblem` so that the rest of the batch is still answered."""
    d = check_envelope(d, "jobs")
    items = _require(d, "jobs", "")
    if not isinstance(items, list):
        raise ProtocolError("jobs", f"expected a list, got {type(items).__name__}")
    if len(items) > limits.max_jobs_per_batch:
        raise ProtocolError("jobs", f"{len(items)} jobs in one batch, at most {limits.max_jobs_per_batch} allowed")
    out: list[SimJob | JobProblem] = []
    for i, item in enumerate(items):
        try:
            out.append(SimJob.from_wire(item, f"jobs[{i}].", limits))
        except ProtocolError as exc:
            jid = item.get("job_id") if isinstance(item, dict) else None
            out.append(JobProblem(i, jid if isinstance(jid, str) and 0 < len(jid) <= 256 else "", exc))
    return out


def error_to_wire(error: str, retry: bool = False) -> dict:
    """An error reply: the request was not handled. ``retry``: another worker may succeed."""
    return {"v": PROTOCOL_VERSION, "kind": "error", "error": error, "retry": bool(retry)}


def error_from_wire(d) -> tuple[str, bool]:
    d = check_envelope(d, "error")
    return check_str(_require(d, "error", ""), "error", max_len=DEFAULT_LIMITS.max_string_chars), bool(
        d.get("retry", False))


def asset_from_wire(d, limits: Limits = DEFAULT_LIMITS) -> "ObjectMesh | HandTopology":
    d = _check_dict(d, "asset")
    kind = d.get("kind")
    if kind == "object_mesh":
        return ObjectMesh.from_wire(d, "asset.", limits)
    if kind == "hand_topology":
        return HandTopology.from_wire(d, "asset.", limits)
    raise ProtocolError("asset.kind", f"expected 'object_mesh' or 'hand_topology', got {kind!r}")


@dataclass(frozen=True, eq=False)
class Decomposition:
    """An object's convex pieces, named by the decomposition cache key (mesh hash, parameters and
    CoACD version). Served like an asset so that a cluster decomposes each object once."""

    key: str
    verts: np.ndarray  # (sum n_verts, 3) float64, object frame
    faces: np.ndarray  # (sum n_faces, 3) int64, indices within each piece
    n_verts: np.ndarray  # (P,) int64
    n_faces: np.ndarray  # (P,) int64

    def to_wire(self) -> dict:
        return {"kind": "decomposition", "key": self.key, "verts": self.verts, "faces": self.faces.astype(np.int32),
                "n_verts": self.n_verts.astype(np.int32), "n_faces": self.n_faces.astype(np.int32)}

    @classmethod
    def from_wire(cls, d, path: str = "", limits: Limits = DEFAULT_LIMITS) -> "Decomposition":
        d = _check_dict(d, path)
        if d.get("kind") != "decomposition":
            raise ProtocolError(f"{path}kind", f"expected 'decomposition', got {d.get('kind')!r}")
        key = check_hash(_require(d, "key", path), f"{path}key")
        verts = _float_array(d, "verts", path, (None, 3), limits.max_object_vertices)
        faces = _int_array(d, "faces", path, (None, 3), limits.max_object_faces)
        nv = _int_array(d, "n_verts", path, (None,), 10_000)
        nf = _int_array(d, "n_faces", path, (len(nv),))
        if len(nv) == 0 or nv.min() < 4 or nf.min() < 4:
            raise ProtocolError(f"{path}n_verts", "every piece needs at least 4 vertices and 4 faces")
        if nv.sum() != len(verts) or nf.sum() != len(faces):
            raise ProtocolError(f"{path}n_verts", "piece sizes do not add up to the vertex and face counts")
        if not np.isfinite(verts).all():
            raise ProtocolError(f"{path}verts", "contains NaN or Inf")
        limit = np.repeat(nv, nf)[:, None]
        if faces.min() < 0 or (faces >= limit).any():
            raise ProtocolError(f"{path}faces", "face indices out of range of their piece")
        return cls(key, verts, faces, nv, nf)
