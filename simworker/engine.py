"""The simulator behind every entry point: assets in, one SimJob at a time, one SimResult out.

``Simulator.simulate`` never raises for a job: bad values give ``status="invalid"``, a blown-up
simulation ``"diverged"``, a job that cannot run here (unknown asset or profile) ``"error"``, each
with a one-line ``error``. The CLI, the process pool and the Zenoh service all call this.
"""

from __future__ import annotations

import time
import traceback
from collections import OrderedDict
from pathlib import Path

import mujoco
import numpy as np

from protocol import (
    STATUS_DIVERGED,
    STATUS_ERROR,
    STATUS_INVALID,
    STATUS_OK,
    HandTopology,
    ObjectMesh,
    SimJob,
    SimProfile,
    SimResult,
    get_profile,
)
from protocol.profile import ENGINE_MUJOCO, HAND_GEOMETRY_RIGID

from .hand import HandParts, degenerate_part_problem, hand_parts
from .measure import displacement_m, penetration_depth_m
from .objects import ObjectMeshError, PreparedObject, prepare_object
from .exact import ExactHandScene
from .rigid import RigidHandScene
from .run import fd_gradient, quat_to_rot, run_profile
from .scene import Scene, build_scene

SIMULATOR = f"mujoco {mujoco.__version__}"

# Coordinates beyond this are not a hand-object configuration (and break MuJoCo's numerics).
MAX_ABS_COORD_M = 1e3
ROTATION_TOL = 1e-4


def _first_bad(a: np.ndarray) -> str:
    bad = np.argwhere(~np.isfinite(a))
    return f"{len(bad)} NaN/Inf values, first at index {tuple(int(i) for i in bad[0])}"


def job_value_problem(job: SimJob, n_topology_verts: int) -> str | None:
    """Why a well-formed job's values cannot be simulated, or None."""
    if len(job.hand_verts) != n_topology_verts:
        return f"hand_verts: {len(job.hand_verts)} vertices, the hand topology has {n_topology_verts}"
    named = [("hand_verts", job.hand_verts), ("obj_rot", job.obj_rot), ("obj_trans", job.obj_trans)]
    if job.gravity_mps2 is not None:
        named.append(("gravity_mps2", job.gravity_mps2))
    for name, a in named:
        if not np.isfinite(a).all():
            return f"{name}: {_first_bad(a)}"
    for name, a in named[:1] + named[2:3]:
        if np.abs(a).max() > MAX_ABS_COORD_M:
            return f"{name}: coordinates beyond {MAX_ABS_COORD_M:g} m"
    r = job.obj_rot
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > ROTATION_TOL or np.linalg.det(r) <= 0:
        return f"obj_rot: not a rotation matrix (|R^T R - I| = {err:.2e}, det = {np.linalg.det(r):.3f})"
    return None


class _LRU(OrderedDict):
    def __init__(self, capacity: int):
        super().__init__()
        self.capacity = capacity

    def get_or_make(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = make()
        self[key] = value
        while len(self) > self.capacity:
            self.popitem(last=False)
        return value


class Simulator:
    """Holds assets and their derived, cached forms (decompositions, part indices, compiled models)."""

    def __init__(self, cache_dir: Path | None = None, max_objects: int = 64, fetch_pieces=None):
        self.cache_dir = cache_dir
        self.fetch_pieces = fetch_pieces  # decompositions from the network before computing them
        self.objects: dict[str, ObjectMesh] = {}
        self.topologies: dict[str, HandTopology] = {}
        self._parts: dict[str, HandParts] = {}
        self._prepared = _LRU(max_objects)
        self._rigid = _LRU(max_objects)
        self._exact = _LRU(max_objects)
        self.decompositions: dict[str, int] = {}  # how prepared objects got their pieces: convex/cache/coacd

    # ---------------------------------------------------------------- assets

    def add_object(self, mesh: ObjectMesh) -> str:
        self.objects.setdefault(mesh.hash, mesh)
        return mesh.hash

    def add_hand_topology(self, topology: HandTopology) -> str:
        h = topology.hash
        if h not in self.topologies:
            self.topologies[h] = topology
            self._parts[h] = hand_parts(topology)
        return h

    def missing_assets(self, job: SimJob) -> list[str]:
        return [h for h, have in ((job.hand_topology, self.topologies), (job.object, self.objects)) if h not in have]

    def prepared_object(self, profile: SimProfile, object_hash: str) -> PreparedObject:
        """The object decomposed and with inertia for this profile (raises ObjectMeshError)."""
        key = (object_hash, profile.object_density_kgpm3, profile.decomposition)

        def make() -> PreparedObject:
            obj = prepare_object(self.objects[object_hash], profile, self.cache_dir, self.fetch_pieces)
            self.decompositions[obj.pieces_source] = self.decompositions.get(obj.pieces_source, 0) + 1
            return obj

        return self._prepared.get_or_make(key, make)

    def part_meshes(self, job: SimJob) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(label, posed vertices, faces) of every hand part of the job."""
        parts = self._parts[job.hand_topology]
        return [(lb, job.hand_verts[idx], f) for lb, idx, f in zip(parts.labels, parts.vert_index, parts.faces)]

    def job_problem(self, job: SimJob) -> str | None:
        """Why the job's values cannot be simulated (assets must be known), or None."""
        topology = self.topologies[job.hand_topology]
        return job_value_problem(job, topology.n_verts) or degenerate_part_problem(
            self._parts[job.hand_topology], job.hand_verts)

    def export_scene(self, job: SimJob) -> Scene:
        """The job's scene with the object placed at its initial pose and a visual object mesh, for
        viewing; raises ValueError when the job cannot be simulated."""
        profile = get_profile(job.profile)
        problem = self.job_problem(job)
        if problem:
            raise ValueError(problem)
        obj = self.prepared_object(profile, job.object)
        return build_scene(profile, obj, self.part_meshes(job), job.gravity_mps2,
                           initial_pose=(job.obj_rot, job.obj_trans), visual_object=True)

    # ---------------------------------------------------------------- jobs

    def checked_object(self, job: SimJob, profile: SimProfile, res: SimResult) -> PreparedObject | None:
        """The job's prepared object, or None with ``res`` saying why the job cannot run: an unknown
        asset (``error``), values that cannot be simulated or an object mesh that cannot be prepared
        (``invalid``)."""
        missing = self.missing_assets(job)
        if missing:
            res.error = f"unknown asset(s): {', '.join(missing)}"
            return None
        res.status = STATUS_INVALID
        problem = self.job_problem(job)
        if problem:
            res.error = problem
            return None
        try:
            return self.prepared_object(profile, job.object)
        except ObjectMeshError as exc:
            res.error = str(exc)
            return None

    def simulate(self, job: SimJob) -> SimResult:
        res = SimResult(job_id=job.job_id, status=STATUS_ERROR, profile=job.profile,
                        profile_hash=job.profile_hash, simulator=SIMULATOR)
        try:
            return self._simulate(job, res)
        except Exception as exc:  # noqa: BLE001 - a job never takes the worker down
            res.status = STATUS_ERROR
            res.error = f"internal error: {exc.__class__.__name__}: {exc}".splitlines()[0][:500]
            traceback.print_exc()
            return res

    def _simulate(self, job: SimJob, res: SimResult) -> SimResult:
        t0 = time.perf_counter()
        try:
            profile = get_profile(job.profile)
        except KeyError as exc:
            res.error = str(exc.args[0])
            return res
        # The one check of a profile's engine: this is CPU MuJoCo; the Warp simulator hands only its
        # other profiles' jobs here, and a CPU worker answers a warp-profile job with this error.
        if profile.engine != ENGINE_MUJOCO:
            res.error = (f"profile {profile.name!r} runs on the {profile.engine} engine: this is a CPU MuJoCo "
                         "simulator (use simworker serve --backend warp)")
            return res
        if profile.hash != job.profile_hash:
            res.error = (f"profile {profile.name!r} hash mismatch: job has {job.profile_hash}, "
                         f"this worker has {profile.hash}")
            return res
        obj = self.checked_object(job, profile, res)
        if obj is None:
            return res
        topology = self.topologies[job.hand_topology]
        parts = self._parts[job.hand_topology]

        t1 = time.perf_counter()
        if profile.hand_geometry == HAND_GEOMETRY_RIGID:
            if topology.rest_verts is None:
                res.status, res.error = STATUS_ERROR, "the rigid-part profile needs a hand topology with rest_verts"
                return res
            key = (job.hand_topology, job.object, profile.hash)
            compiled_before = key in self._rigid
            rigid = self._rigid.get_or_make(key, lambda: RigidHandScene(profile, obj, parts, topology.rest_verts))
            t2 = time.perf_counter()
            res.timing_s["rigid_fit_residual_m"] = rigid.pose(job.hand_verts)
            t3 = time.perf_counter()
            model, data = rigid.model, rigid.data
            build_s, compile_s = t3 - t2, (0.0 if compiled_before else t2 - t1)
        else:
            key = (job.hand_topology, job.object, profile.hash)
            exact = self._exact.get_or_make(key, lambda: ExactHandScene(profile, obj, parts, job.hand_verts))
            t2 = time.perf_counter()
            try:
                model = exact.compile(job.hand_verts)
            except ValueError as exc:
                res.error = f"MuJoCo could not compile the scene: {str(exc).splitlines()[0]}"
                return res
            t3 = time.perf_counter()
            data = None
            build_s, compile_s = t2 - t1, t3 - t2

        rollout = run_profile(model, profile, job.obj_rot, job.obj_trans, job.gravity_mps2, data)
        t4 = time.perf_counter()
        res.contact = rollout.initial_ncon > 0
        res.penetration_m = penetration_depth_m(job.hand_verts, job.obj_rot, job.obj_trans, obj)
        res.trajectory = rollout.trajectory_m
        if rollout.divergence:
            res.status, res.error = STATUS_DIVERGED, rollout.divergence
        else:
            res.status = STATUS_OK
            res.displacement_m = displacement_m(job.obj_trans, rollout.final_trans_m)
            res.stable = res.displacement_m < profile.stable_threshold_m
            res.final_trans = rollout.final_trans_m
            res.final_rot = quat_to_rot(rollout.final_quat)
            if job.gradient:
                res.grad_obj = fd_gradient(model, profile, job.obj_rot, job.obj_trans, job.gravity_mps2)
        t5 = time.perf_counter()
        res.timing_s.update(prepare=t1 - t0, build=build_s, compile=compile_s, step=t4 - t3, measure=t5 - t4)
        return res
