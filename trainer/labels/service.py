"""The label service from any Python program: hand meshes and object poses in, stability labels out.

For another training codebase (its own PyTorch loop, its own hand model) that wants DeepSimHO's labels
without this trainer::

    from trainer.labels.service import LabelService

    with LabelService(local_workers=2) as service:         # or LabelService(connect=["tcp/router:7447"])
        labels = service.label(hand_verts, hand_faces, hand_parts, obj_verts, obj_faces, obj_rot, obj_trans)
        labels.stable, labels.displacement_m                 # numpy arrays, one row per configuration
        future = service.submit(...)                         # the same, without waiting: future.result()

Arguments are numpy arrays or torch tensors (on any device), in the simulation frame (the OpenCV camera
frame, gravity +y) and metres: ``hand_verts`` (N, V, 3); ``hand_faces`` (F, 3) and ``hand_parts`` (V,)
(a part label per vertex, e.g. the argmax of the skinning weights); the object's mesh ``obj_verts``
(M, 3) and ``obj_faces`` (K, 3) in its canonical frame; its poses ``obj_rot`` (N, 3, 3) and
``obj_trans`` (N, 3), ``x_sim = obj_rot @ x_obj + obj_trans``. One object per call; calls may overlap.
The hand topology and the object mesh are sent to the workers once (by content hash), the profile's
name and hash and the job ids are filled in, and the answers come back in the rows' order.

The audit's repairs reach the caller. ``label()`` returns once the audit's work on its rows is done, with
every row the audit replaced replaced (``labels.relabelled``: those rows; a row of a quarantined worker
that could not be simulated again is marked error, ``labels.unrepaired``). ``submit(...).result()`` does
not wait for the audit: it replaces what is known by then, and a row replaced later, when the caller
may have used it already, is reported: ``service.on_relabel(fn)`` calls ``fn(call, row, result)``
(``call`` is ``labels.call``), and ``service.settle(labels)`` waits for the repairs still running and
returns the labels as they stand, so a training loop can replace what it used::

    service.on_relabel(lambda call, row, r: fixes.append((call, row, r.displacement_m)))
    labels = service.settle(labels)                      # before writing them anywhere
    labels.relabelled, labels.unrepaired                 # row indices
"""

from __future__ import annotations

import itertools
import logging
import re
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import DEFAULT_NAMESPACE, DEFAULT_PROFILE_NAME, HandTopology, ObjectMesh, SimJob, SimResult, get_profile

log = logging.getLogger("trainer.labels.service")
_ROW_ID = re.compile(r"^(\d+)-(\d+)$")  # the job ids this service gives: "<call>-<row>"


def as_array(x, name: str, shape: tuple, dtype=np.float64) -> np.ndarray:
    """``x`` (a numpy array, a torch tensor on any device, or nested lists) as a numpy array of ``shape``
    (None: any length), or a ValueError naming the argument."""
    if hasattr(x, "detach"):  # a torch tensor: no torch import needed here
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=dtype)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = str(tuple("N" if s is None else s for s in shape)).replace("'", "")
        raise ValueError(f"{name}: expected shape {want}, got {tuple(a.shape)}")
    return a


@dataclass
class Labels:
    """The simulator's answers for N configurations, row by row (NaN where a row's status is not ok)."""

    displacement_m: np.ndarray  # (N,) SD: how far the object's canonical origin moved in the run
    stable: np.ndarray  # (N,) bool: displacement_m < the profile's stable_threshold_m
    contact: np.ndarray  # (N,) bool: hand and object touch at the initial pose
    penetration_m: np.ndarray  # (N,) deepest hand vertex inside the object (0 when none)
    final_trans_m: np.ndarray  # (N, 3) the object's final position
    final_rot: np.ndarray  # (N, 3, 3) and rotation
    trajectory_m: np.ndarray  # (N, S, 3) the object's origin every trajectory_every_steps steps
    status: np.ndarray  # (N,) ok, invalid, diverged or error
    error: np.ndarray  # (N,) why, when the status is not ok
    results: list[SimResult]  # the messages themselves
    arrays: dict[str, np.ndarray]  # the same as RESULTS.npz arrays (docs/protocol.md)
    call: int = -1  # which submit() of the service these are (on_relabel's first argument)
    relabelled: np.ndarray = None  # rows whose label the audit replaced since the workers first answered
    unrepaired: np.ndarray = None  # rows a quarantined worker answered that could not be simulated again
    jobs: list[SimJob] = None  # the jobs they answer (for settle)

    @classmethod
    def from_results(cls, results: list[SimResult], profile, call: int = -1, relabelled=(), unrepaired=(),
                     jobs=None) -> "Labels":
        from simworker.results import results_to_arrays

        a = results_to_arrays(results, profile)
        return cls(a["displacement"], a["stable"], a["contact"], a["penetration"], a["final_trans"], a["final_rot"],
                   a["trajectory"], a["status"], a["error"], results, a, call, np.asarray(relabelled, np.int64),
                   np.asarray(unrepaired, np.int64), jobs)

    def __len__(self) -> int:
        return len(self.results)

    def save(self, path: str | Path) -> None:
        """Write them as a RESULTS.npz, the file ``simworker simulate`` writes."""
        from simworker.results import write_npz_atomic

        write_npz_atomic(path, self.arrays)

    def as_tensors(self, device=None) -> dict:
        """The numeric labels as torch tensors on ``device`` (float32, stable and contact as bool)."""
        import torch

        out = {k: torch.as_tensor(np.asarray(getattr(self, k), np.float32), device=device)
               for k in ("displacement_m", "penetration_m", "final_trans_m", "final_rot", "trajectory_m")}
        out.update(stable=torch.as_tensor(self.stable, device=device), contact=torch.as_tensor(self.contact,
                                                                                                device=device))
        return out


class LabelsFuture:
    """The labels of one :meth:`LabelService.submit` call, when they are in."""

    def __init__(self, futures: list[Future], profile, jobs: list[SimJob] | None = None, call: int = -1,
                 labeller=None):
        self._futures, self._profile, self._jobs, self.call, self._labeller = futures, profile, jobs, call, labeller

    def done(self) -> bool:
        return all(f.done() for f in self._futures)

    def result(self, timeout: float | None = None) -> Labels:
        """Wait for every row (``timeout`` seconds per row at most); raises the pool's error if a row
        could not be simulated at all (no worker, every attempt failed). Rows the audit has replaced by
        now are replaced (``relabelled``), a quarantined worker's simulated again (see the module)."""
        results = [f.result(timeout) for f in self._futures]
        if self._labeller is None or self._jobs is None:
            return Labels.from_results(results, self._profile, self.call)
        s = self._labeller.settle(self._jobs, results, 0.0, timeout)
        return Labels.from_results(s.results, self._profile, self.call, s.changed, s.unrepaired, self._jobs)


class LabelService:
    """A client of the simulation pool: local worker processes (``local_workers=N``, no router needed)
    or the workers behind a Zenoh router (``connect=[endpoint, ...]``). ``label_cache``: a SQLite file
    that answers configurations seen before without simulating them again. ``pool_options``: further
    ``trainer.labels.pool.PoolOptions`` fields (``batch_size``, ``query_timeout_s``, ...)."""

    def __init__(self, local_workers: int = 0, connect: Sequence[str] = (), *, namespace: str = DEFAULT_NAMESPACE,
                 zenoh_config: str | None = None, profile: str = DEFAULT_PROFILE_NAME,
                 label_cache: str | Path | None = None, **pool_options):
        from .cache import CachedLabeller, LabelCache
        from .pool import PoolOptions, SimPool

        if not local_workers and not connect:
            raise ValueError("LabelService needs local_workers=N or connect=[router endpoint, ...]")
        self.profile = get_profile(profile)
        self.pool = SimPool(PoolOptions(namespace=namespace, connect=list(connect), zenoh_config=zenoh_config,
                                        local_workers=0 if connect else local_workers, **pool_options))
        try:
            if local_workers and not connect:  # spread the first batch over all of them
                self.pool.wait_for_workers(local_workers, self.pool.options.no_worker_timeout_s)
        except BaseException:
            self.pool.close()
            raise
        self._labels = CachedLabeller(self.pool, LabelCache(label_cache) if label_cache else None)
        self._calls = itertools.count()
        self._relabel_fns: list = []
        self.pool.add_relabel_listener(self._relabelled)

    def _relabelled(self, job: SimJob, result: SimResult) -> None:
        m = _ROW_ID.match(job.job_id)
        if m is None:
            return
        for fn in list(self._relabel_fns):
            try:
                fn(int(m.group(1)), int(m.group(2)), result)
            except Exception:  # noqa: BLE001 - the caller's callback must not stop the pool
                log.exception("on_relabel callback %r failed", fn)

    def on_relabel(self, fn) -> None:
        """Call ``fn(call, row, result)`` (on a pool thread) whenever the audit replaces a label this
        service already returned: row ``row`` of the labels whose ``call`` is ``call``."""
        self._relabel_fns.append(fn)

    def settle(self, labels: Labels, wait_s: float | None = None) -> Labels:
        """``labels`` as they stand after the audit's repairs: waits up to ``wait_s`` (default: the pool's
        ``close_wait_s``) for those still running, then replaces the rows the audit corrected and
        simulates again those of a quarantined worker (``relabelled``, ``unrepaired``: see the module)."""
        if labels.jobs is None:
            raise ValueError("settle: these labels were not returned by LabelService.submit/label")
        s = self._labels.settle(labels.jobs, labels.results, wait_s)
        changed = sorted(set(s.changed) | set(labels.relabelled.tolist()))
        return Labels.from_results(s.results, self.profile, labels.call, changed, s.unrepaired, labels.jobs)

    def submit(self, hand_verts, hand_faces, hand_parts, obj_verts, obj_faces, obj_rot, obj_trans,
               gravity_mps2=None) -> LabelsFuture:
        """Send N configurations of one hand topology and one object; returns at once."""
        verts = as_array(hand_verts, "hand_verts", (None, None, 3))
        n, v = verts.shape[:2]
        topology = HandTopology(as_array(hand_faces, "hand_faces", (None, 3), np.int64),
                                as_array(hand_parts, "hand_parts", (v,), np.int64))
        mesh = ObjectMesh(as_array(obj_verts, "obj_verts", (None, 3)), as_array(obj_faces, "obj_faces", (None, 3),
                                                                               np.int64))
        rot = as_array(obj_rot, "obj_rot", (n, 3, 3))
        trans = as_array(obj_trans, "obj_trans", (n, 3))
        gravity = None if gravity_mps2 is None else as_array(gravity_mps2, "gravity_mps2", (3,))
        self._labels.add_assets(topology, mesh)
        call = next(self._calls)
        from .jobs import jobs_of

        jobs = jobs_of([f"{call}-{i}" for i in range(n)], verts, topology, mesh, rot, trans, self.profile,
                       gravity_mps2=gravity)
        return LabelsFuture(self._labels.submit_many(jobs), self.profile, jobs, call, self._labels)

    def label(self, hand_verts, hand_faces, hand_parts, obj_verts, obj_faces, obj_rot, obj_trans,
              gravity_mps2=None) -> Labels:
        """:meth:`submit`, then wait for the labels and for the audit's work still running (its audits of
        these labels, a quarantined worker's relabels: bounded by ``close_wait_s``), and return them
        settled (:meth:`settle`): the rows a worker caught lying meanwhile come back repaired."""
        return self.settle(self.submit(hand_verts, hand_faces, hand_parts, obj_verts, obj_faces, obj_rot, obj_trans,
                                       gravity_mps2).result())

    @property
    def labeller(self):
        """What the service labels through (its pool behind its label cache): ``submit_many`` and
        ``add_assets`` of SimJobs, for code that builds its own jobs (``trainer.refine.refine_predictions``
        takes the service itself)."""
        return self._labels

    def close(self) -> None:
        self.pool.close()
        if self._labels.cache is not None:
            self._labels.cache.close()

    def __enter__(self) -> "LabelService":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
