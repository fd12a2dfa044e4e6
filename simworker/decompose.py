"""Convex decomposition of object meshes with CoACD, cached on disk by content hash and parameters.

CoACD takes seconds per object (docs/facts.md, CoACD), while a training run simulates the same few
objects millions of times, so every decomposition is computed once per (mesh, parameters, CoACD
version) and then read back from ``<cache dir>/coacd/<key>.npz``. A mesh that is already convex
needs no decomposition: it is its own single piece.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from protocol import Decomposition, DecompositionParams

from . import meshio
from .results import write_npz_atomic

CACHE_ENV = "DEEPSIMHO_CACHE_DIR"


def default_cache_dir() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "deepsimho"


def _coacd_version() -> str:
    from importlib.metadata import version

    return version("coacd")


def decomposition_key(mesh_hash: str, params: DecompositionParams) -> str:
    payload = json.dumps(
        {"mesh": mesh_hash, "params": dataclasses.asdict(params), "coacd": _coacd_version()}, sort_keys=True
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


Pieces = list[tuple[np.ndarray, np.ndarray]]  # (verts (n, 3) float64, faces (m, 3) int64) per piece
# Ask the network for a decomposition by key before computing it (None: nobody has it).
PiecesFetcher = Callable[[str], "Pieces | None"]


def _pack(pieces: Pieces) -> dict[str, np.ndarray]:
    return {
        "verts": np.concatenate([v for v, _ in pieces]).astype(np.float64),
        "faces": np.concatenate([f for _, f in pieces]).astype(np.int64),
        "n_verts": np.array([len(v) for v, _ in pieces], np.int64),
        "n_faces": np.array([len(f) for _, f in pieces], np.int64),
    }


def _unpack(d) -> Pieces:
    vs = np.split(d["verts"], np.cumsum(d["n_verts"])[:-1])
    fs = np.split(d["faces"], np.cumsum(d["n_faces"])[:-1])
    return list(zip(vs, fs))


def run_coacd(verts: np.ndarray, faces: np.ndarray, params: DecompositionParams) -> Pieces:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(verts, np.float64), np.asarray(faces, np.int32)),
        threshold=params.threshold,
        max_convex_hull=params.max_convex_hull,
        preprocess_mode=params.preprocess_mode,
        preprocess_resolution=params.preprocess_resolution,
        resolution=params.resolution,
        mcts_nodes=params.mcts_nodes,
        mcts_iterations=params.mcts_iterations,
        mcts_max_depth=params.mcts_max_depth,
        merge=params.merge,
        max_ch_vertex=params.max_ch_vertex,
        seed=params.seed,
    )
    return [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in parts]


def to_decomposition(key: str, pieces: Pieces) -> Decomposition:
    d = _pack(pieces)
    return Decomposition(key, d["verts"], d["faces"], d["n_verts"], d["n_faces"])


def from_decomposition(dec: Decomposition) -> Pieces:
    return _unpack({"verts": dec.verts, "faces": dec.faces, "n_verts": dec.n_verts, "n_faces": dec.n_faces})


def cache_path(key: str, cache_dir: Path | None = None) -> Path:
    cache_dir = default_cache_dir() if cache_dir is None else Path(cache_dir)
    return cache_dir / "coacd" / f"{key}.npz"


def cached_pieces(key: str, cache_dir: Path | None = None) -> Pieces | None:
    path = cache_path(key, cache_dir)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as d:
            return _unpack(d)
    except (OSError, ValueError, KeyError):
        return None  # a damaged entry is recomputed and overwritten


def convex_pieces(
    verts: np.ndarray,
    faces: np.ndarray,
    mesh_hash: str,
    params: DecompositionParams,
    cache_dir: Path | None = None,
    fetch: PiecesFetcher | None = None,
) -> tuple[Pieces, str]:
    """The object's convex pieces and where they came from: ``"convex"``, ``"cache"``, ``"network"``
    (``fetch`` found them) or ``"coacd"``. Processes sharing a cache directory decompose an object
    once: the first takes a lock, the others wait for it and read its result."""
    if meshio.is_convex(verts, faces):
        return [(np.asarray(verts, np.float64), np.asarray(faces, np.int64))], "convex"
    key = decomposition_key(mesh_hash, params)
    path = cache_path(key, cache_dir)
    pieces = cached_pieces(key, cache_dir)
    if pieces is not None:
        return pieces, "cache"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        pieces = cached_pieces(key, cache_dir)
        if pieces is not None:
            return pieces, "cache"
        if fetch is not None:
            pieces = fetch(key)
            if pieces is not None:
                write_npz_atomic(path, _pack(pieces))
                return pieces, "network"
        pieces = run_coacd(verts, faces, params)
        write_npz_atomic(path, _pack(pieces))
        return pieces, "coacd"
