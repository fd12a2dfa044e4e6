"""``RESULTS.npz``: one row per configuration, in order, plus what is needed to reproduce it.

Arrays: displacement (N,) SD in metres; stable (N,) bool; contact (N,) bool; penetration (N,) metres;
final_trans (N, 3); final_rot (N, 3, 3); trajectory (N, S, 3) object origin every
``trajectory_every_steps`` steps; status (N,) str; error (N,) str; and 0-d string arrays profile
(name), profile_hash, profile_json (every parameter) and simulator (e.g. "mujoco 4.0.1").

The file is written atomically and deterministically (fixed zip timestamps), so the same results give
the same bytes.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from protocol import SimProfile, SimResult

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


_UMASK = os.umask(0o022)  # read once, at import (os.umask only sets and returns it), and put back
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "wb"):
    """A file object to write ``path`` through: a temporary file in the same folder (its own name, so two
    writers never share one), flushed to disk and renamed over ``path`` when the block ends. Readers see
    the old file or the new one, never a part of it; a block that raises leaves the old file and no
    temporary one. The project's one way of writing a file that something else reads or resumes from."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # as open() would make it, not mkstemp's 0600: others may read it
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    """``data`` written to ``path`` through :func:`atomic_write`."""
    with atomic_write(path) as f:
        f.write(data)


def npz_bytes(arrays: dict[str, np.ndarray], compress: bool = False) -> bytes:
    """An .npz with fixed timestamps and sorted members: the same arrays give the same bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(arrays[name]), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE), member.getvalue(),
                        compress_type=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED)
    return buf.getvalue()


def write_npz_atomic(path: str | Path, arrays: dict[str, np.ndarray], compress: bool = False) -> None:
    """A deterministic .npz (see :func:`npz_bytes`), written atomically."""
    write_bytes_atomic(path, npz_bytes(arrays, compress))


def results_to_arrays(results: list[SimResult], profile: SimProfile) -> dict[str, np.ndarray]:
    s = profile.n_trajectory_samples
    traj = np.full((len(results), s, 3), np.nan)
    for i, r in enumerate(results):
        if len(r.trajectory) == s:
            traj[i] = r.trajectory
    simulators = sorted({r.simulator for r in results if r.simulator})
    return {
        "displacement": np.array([r.displacement_m for r in results], np.float64),
        "stable": np.array([r.stable for r in results], bool),
        "contact": np.array([r.contact for r in results], bool),
        "penetration": np.array([r.penetration_m for r in results], np.float64),
        "final_trans": np.array([r.final_trans for r in results], np.float64).reshape(-1, 3),
        "final_rot": np.array([r.final_rot for r in results], np.float64).reshape(-1, 3, 3),
        "trajectory": traj,
        "status": np.array([r.status for r in results], dtype="U8"),
        "error": np.array([r.error for r in results], dtype=str) if results else np.zeros(0, "U1"),
        "profile": np.array(profile.name),
        "profile_hash": np.array(profile.hash),
        "profile_json": np.array(profile.to_json()),
        "simulator": np.array(", ".join(simulators)),
    }


def save_results(path: str | Path, results: list[SimResult], profile: SimProfile) -> None:
    write_npz_atomic(path, results_to_arrays(results, profile))


def load_results(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}
