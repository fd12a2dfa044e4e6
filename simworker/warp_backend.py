"""The MuJoCo Warp backend: a batch of configurations of one (hand topology, object) in parallel worlds.

Profiles whose ``engine`` is ``mujoco-warp`` (``deepsimho-v1-warp``: deepsimho-v1-fast's recipe) run
here; a job of any other profile runs on the CPU exactly as in :class:`~simworker.engine.Simulator`.
MJWarp computes in float32 with its own collision code (GJK/EPA), so its labels are close to
deepsimho-v1's, not bit-identical: benchmarks/warp_check.py measures by how much.

How a batch runs: the fast profile's scene (:class:`~simworker.rigid.RigidHandScene`: hand parts
compiled once from the topology's reference pose) is put on the device once per (hand topology,
object) and number of worlds, and every world is one configuration: its hand parts placed by the
same Kabsch fit as the fast profile's, its object pose in ``qpos``, its gravity in a per-world
``opt.gravity``. MJWarp computes the world poses of the geoms of bodies welded to the world once, in
``make_data``, and never again (``_geom_local_to_global`` in mujoco_warp/_src/smooth.py), so the
parts' world poses are written into ``Data.geom_xpos``/``geom_xmat`` for every batch, and into the
per-world ``Model.geom_pos``/``geom_quat`` too (what a kinematics pass that did recompute them would
read). Midphase is per geom in MJWarp (no body BVH), so nothing else goes stale.

Divergence: MJWarp keeps no mjData warnings. A world diverged when its state is not finite or
beyond MuJoCo's mjMAXVAL, or when one of its buffers overflowed (``Data.overflow``: contacts,
constraint rows, CCD); a batch that overflowed is run once more with buffers twice as large first.
The solver's iteration limit is no divergence (CPU MuJoCo does not flag it either).

Determinism: MJWarp's deterministic mode is on (``opt.deterministic``: contacts sorted geometrically,
constraint rows in a canonical order, atomic sums in a fixed order), so that a label is reproducible
run to run on a GPU too and does not depend on the other configurations of its batch.

Devices: ``wp.get_preferred_device()`` by default (the first GPU, else the CPU). On a GPU the steps
between two trajectory samples are captured once as a CUDA graph and replayed, and the number of
worlds is rounded up to a power of two (padded with copies of the first configuration, whose
results are dropped) so that a few graphs serve every batch size. Warp's CPU device runs the same
kernels, slowly and without graphs: the tests use it.

``mujoco_warp`` and ``warp`` are imported when a :class:`WarpSimulator` is made, never by importing
this module: a worker without the ``warp`` extra is unchanged.
"""

from __future__ import annotations

import logging
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass

import mujoco
import numpy as np

from protocol import STATUS_DIVERGED, STATUS_ERROR, STATUS_OK, SimJob, SimProfile, SimResult
from protocol import get_profile
from protocol.profile import ENGINE_MUJOCO_WARP

from .engine import Simulator, _LRU
from .measure import displacement_m, penetration_depth_m
from .objects import PreparedObject
from .rigid import RigidHandScene
from .run import object_qpos_slice, quat_to_rot, rot_to_quat
from .scene import ADHESION_ACTUATOR, HAND_BODY

log = logging.getLogger("simworker.warp")

INSTALL_HINT = "pip install 'deepsimho[warp]'"
MJ_MAXVAL = 1e10  # mjMAXVAL: CPU MuJoCo's bound for a sane qpos/qvel (mjWARN_BADQPOS/BADQVEL)
DEFAULT_NCONMAX = 256  # contacts per world (the buffer is shared: one world may use more)
DEFAULT_NJMAX = 1024  # constraint rows per world (4 per pyramidal condim-3 contact)
MAX_BUFFER_GROWTH = 16  # a batch that still overflows at 16x the buffers reports it as diverged


class WarpUnavailable(RuntimeError):
    """MuJoCo Warp is not installed (or cannot load): one line for the user."""


def load_warp():
    """``(warp, mujoco_warp)``, or :class:`WarpUnavailable` saying how to install them."""
    try:
        import warp as wp
        import mujoco_warp as mjw
    except (ImportError, OSError, RuntimeError) as exc:  # not installed, or its native library does not load
        raise WarpUnavailable(f"the warp backend needs MuJoCo Warp, which is not installed here: {INSTALL_HINT} "
                              f"({exc.__class__.__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    return wp, mjw


def is_warp_profile(profile: SimProfile) -> bool:
    return profile.engine == ENGINE_MUJOCO_WARP


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (..., 4) quaternions, w first (MuJoCo's order)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions, w first -> (..., 3, 3) rotation matrices."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1
                    ).reshape(q.shape[:-1] + (3, 3))


@dataclass
class _Batch:
    """One group's rows, ready for the device."""

    jobs: list[SimJob]
    part_pos: np.ndarray  # (n, K, 3) part geoms in the hand body's frame
    part_quat: np.ndarray  # (n, K, 4)
    gravity: np.ndarray  # (n, 3)


class _Worlds:
    """One (hand topology, object, profile) scene on the device as ``nworld`` parallel worlds."""

    def __init__(self, wp, mjw, rigid: RigidHandScene, profile: SimProfile, nworld: int, device,
                 nconmax: int, njmax: int, use_graph: bool, deterministic: bool):
        self.wp, self.mjw, self.rigid, self.profile = wp, mjw, rigid, profile
        self.nworld, self.device, self.nconmax, self.njmax = nworld, device, nconmax, njmax
        mjm = rigid.model
        self.qs = object_qpos_slice(mjm)
        self.act = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_ACTUATOR, ADHESION_ACTUATOR)
        # Poses of everything at the reference pose (object at the identity): the template that each
        # batch's part poses are written into. The hand body's own world pose (the identity, as built).
        data = mujoco.MjData(mjm)
        mujoco.mj_kinematics(mjm, data)
        hand = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, HAND_BODY)
        self.hand_xpos, self.hand_xquat = data.xpos[hand].copy(), data.xquat[hand].copy()
        self.geom_pos0, self.geom_quat0 = mjm.geom_pos.copy(), mjm.geom_quat.copy()
        self.geom_xpos0, self.geom_xmat0 = data.geom_xpos.copy(), data.geom_xmat.reshape(-1, 3, 3).copy()
        self.overflow = overflow = mjw.OverflowType
        with wp.ScopedDevice(device):
            self.m = mjw.put_model(mjm, batch_sizes={"geom_pos": nworld, "geom_quat": nworld})
            # The iteration limits are reported per world in Data.overflow anyway; no printing.
            self.m.opt.warn_overflow = int(overflow.ALL & ~overflow.ITERATIONS & ~overflow.LS_ITERATIONS)
            if deterministic:  # contacts in a geometric order, constraint rows in a canonical one, fixed sums
                self.m.opt.deterministic = int(mjw.DeterminismType.ALL)
            self.m.opt.gravity = wp.array(np.tile(np.asarray(profile.gravity_mps2, np.float32), (nworld, 1)),
                                          dtype=wp.vec3)
            self.d = mjw.make_data(mjm, nworld=nworld, nconmax=nconmax, njmax=njmax)
        self.graph = None
        self.use_graph = use_graph and device.is_cuda

    def _steps(self, n: int) -> None:
        for _ in range(n):
            self.mjw.step(self.m, self.d)

    def _capture(self) -> None:
        """Record ``trajectory_every_steps`` steps as one CUDA graph (every module loaded first)."""
        wp, every = self.wp, self.profile.trajectory_every_steps
        self._steps(1)  # loads (and if needed compiles) every kernel of a step: none may load while capturing
        with wp.ScopedCapture(device=self.device) as cap:
            self._steps(every)
        self.graph = cap.graph

    def run(self, b: _Batch):
        """Simulate the rows of ``b``; returns per row: initial contact count, trajectory (S, 3),
        final qpos (7,), divergence (str or None)."""
        wp, mjw, m, d, p = self.wp, self.mjw, self.m, self.d, self.profile
        n, W = len(b.jobs), self.nworld
        pad = np.r_[np.arange(n), np.zeros(W - n, int)]  # padded worlds repeat the first row
        gids = self.rigid.geom_ids
        gpos = np.repeat(self.geom_pos0[None], W, 0)
        gquat = np.repeat(self.geom_quat0[None], W, 0)
        gpos[:, gids], gquat[:, gids] = b.part_pos[pad], b.part_quat[pad]
        R_hand = _quat_to_mat(self.hand_xquat)
        gxpos = np.repeat(self.geom_xpos0[None], W, 0)
        gxmat = np.repeat(self.geom_xmat0[None], W, 0)
        gxpos[:, gids] = self.hand_xpos + b.part_pos[pad] @ R_hand.T
        gxmat[:, gids] = _quat_to_mat(_quat_mul(self.hand_xquat, b.part_quat[pad]))
        qpos = np.tile(self.rigid.model.qpos0, (W, 1))
        qpos[:, self.qs] = np.stack([np.concatenate([j.obj_trans, rot_to_quat(j.obj_rot)]) for j in b.jobs])[pad]
        ctrl = np.zeros((W, self.rigid.model.nu))
        ctrl[:, self.act] = p.adhesion_ctrl

        with wp.ScopedDevice(self.device):
            if self.use_graph and self.graph is None:
                try:
                    self._capture()
                except Exception as exc:  # noqa: BLE001 - graphs are an optimisation only
                    log.warning("CUDA graph capture failed, stepping without graphs: %s", exc)
                    self.use_graph = False
            mjw.reset_data(m, d)
            m.geom_pos.assign(gpos.astype(np.float32))
            m.geom_quat.assign(gquat.astype(np.float32))
            m.opt.gravity.assign(b.gravity[pad].astype(np.float32))
            d.geom_xpos.assign(gxpos.astype(np.float32))
            d.geom_xmat.assign(gxmat.astype(np.float32))
            d.qpos.assign(qpos.astype(np.float32))
            d.ctrl.assign(ctrl.astype(np.float32))
            mjw.forward(m, d)
            nacon = min(int(d.nacon.numpy()[0]), d.naconmax)
            ncon = np.bincount(d.contact.worldid.numpy()[:nacon], minlength=W)[:n]

            S, every = p.n_trajectory_samples, p.trajectory_every_steps
            traj = np.full((n, S, 3), np.nan)
            why: list[str | None] = [None] * n
            overflowed = np.zeros(n, bool)
            alive = np.ones(n, bool)
            o = self.overflow
            contact_full, constraint_full = int(o.BROADPHASE | o.NARROWPHASE | o.CCD), int(o.NEFC | o.NJMAX_NNZ)
            for k in range(S + 1):  # k = 0: the state after the initial forward pass
                if k:
                    if self.graph is not None:
                        wp.capture_launch(self.graph)
                    else:
                        self._steps(every)
                qpos_now = d.qpos.numpy()[:n].astype(np.float64)
                qvel = d.qvel.numpy()[:n].astype(np.float64)
                flags = d.overflow.numpy()[:n].astype(np.int64)
                if k:
                    traj[alive, k - 1] = qpos_now[alive][:, self.qs][:, :3]
                t = k * every * p.timestep_s
                checks = [
                    ((flags & contact_full) != 0, True,
                     f"MJWarp contact buffer full at t={t:.3f} s (nconmax {self.nconmax})"),
                    ((flags & constraint_full) != 0, True,
                     f"MJWarp constraint buffer full at t={t:.3f} s (njmax {self.njmax})"),
                    (~(np.isfinite(qpos_now).all(axis=1) & np.isfinite(qvel).all(axis=1)), False,
                     f"state became NaN/Inf at t={t:.3f} s"),
                    ((np.abs(np.nan_to_num(qpos_now)).max(axis=1) > MJ_MAXVAL)
                     | (np.abs(np.nan_to_num(qvel)).max(axis=1) > MJ_MAXVAL), False,
                     f"bad position or velocity at t={t:.3f} s"),
                ]
                for bad, is_buffer, what in checks:
                    for i in np.flatnonzero(alive & bad):
                        why[i], overflowed[i] = what, is_buffer
                    alive &= ~bad
        return ncon, traj, qpos_now[:, self.qs], why, overflowed


class WarpSimulator(Simulator):
    """A :class:`Simulator` whose ``mujoco-warp`` profile jobs run in parallel worlds on a Warp device.

    ``simulate_batch(jobs)`` returns one result per job, in order, with the same fields and statuses
    as ``Simulator.simulate``; jobs are grouped by (hand topology, object, profile), each group
    simulated as one or more batches of at most ``max_worlds`` worlds."""


    def __init__(self, cache_dir=None, max_objects: int = 64, fetch_pieces=None, device: str | None = None,
                 max_worlds: int | None = None, nconmax: int = DEFAULT_NCONMAX, njmax: int = DEFAULT_NJMAX,
                 use_graph: bool = True, deterministic: bool = True):
        super().__init__(cache_dir, max_objects, fetch_pieces)
        wp, mjw = load_warp()
        self.wp, self.mjw = wp, mjw
        wp.config.quiet = True  # no banner, and no line per loaded kernel module on stdout:
        if hasattr(wp, "LOG_WARNING"):
            wp.config.log_level = wp.LOG_WARNING
        wp.init()
        try:
            self.device = wp.get_device(device) if device else wp.get_preferred_device()
        except Exception as exc:  # noqa: BLE001 - e.g. "cuda:0" without a GPU
            raise WarpUnavailable(f"Warp device {device!r} is not available: {exc}") from None
        self.max_worlds = max_worlds or (256 if self.device.is_cuda else 32)
        self.nconmax, self.njmax, self.use_graph, self.deterministic = nconmax, njmax, use_graph, deterministic
        self.simulator = (f"mujoco-warp {getattr(mjw, '__version__', '?')} (warp {wp.__version__}, "
                          f"mujoco {mujoco.__version__}, {self.device})")
        self._warp_rigid = _LRU(max_objects)
        self._worlds = _LRU(8)

    # ------------------------------------------------------------------ jobs

    def simulate(self, job: SimJob) -> SimResult:
        return self.simulate_batch([job])[0]

    def simulate_batch(self, jobs: list[SimJob]) -> list[SimResult]:
        results: list[SimResult | None] = [None] * len(jobs)
        groups: dict[tuple, list[int]] = defaultdict(list)
        prepared: dict[int, tuple[SimProfile, PreparedObject, float]] = {}
        for i, job in enumerate(jobs):
            profile = _profile_or_none(job.profile)
            if profile is None or not is_warp_profile(profile):
                results[i] = super().simulate(job)  # another profile: CPU MuJoCo, as on every worker
                continue
            t0 = time.perf_counter()
            res = SimResult(job_id=job.job_id, status=STATUS_ERROR, profile=job.profile,
                            profile_hash=job.profile_hash, simulator=self.simulator)
            try:
                obj = self._check(job, profile, res)
            except Exception as exc:  # noqa: BLE001 - a job never takes the worker down
                obj = None
                res.status, res.error = STATUS_ERROR, _internal(exc)
            results[i] = res
            if obj is None:
                continue
            prepared[i] = (profile, obj, time.perf_counter() - t0)
            groups[(job.hand_topology, job.object, profile.hash)].append(i)
        for key, rows in groups.items():
            for start in range(0, len(rows), self.max_worlds):
                chunk = rows[start:start + self.max_worlds]
                try:
                    self._simulate_group(key, [jobs[i] for i in chunk], [results[i] for i in chunk],
                                         [prepared[i] for i in chunk])
                except Exception as exc:  # noqa: BLE001
                    traceback.print_exc()
                    for i in chunk:
                        r = results[i]
                        r.status, r.error = STATUS_ERROR, _internal(exc)
        return results  # type: ignore[return-value]

    def _check(self, job: SimJob, profile: SimProfile, res: SimResult) -> PreparedObject | None:
        """The job's prepared object, or None with ``res`` saying why it cannot run (as
        ``Simulator.simulate`` says it)."""
        if profile.hash != job.profile_hash:
            res.error = (f"profile {profile.name!r} hash mismatch: job has {job.profile_hash}, "
                         f"this worker has {profile.hash}")
            return None
        if job.gradient:
            res.error = "the warp backend computes no gradients (job.gradient): use a CPU profile"
            return None
        obj = self.checked_object(job, profile, res)
        if obj is None:
            return None
        if self.topologies[job.hand_topology].rest_verts is None:
            res.status, res.error = STATUS_ERROR, "the rigid-part profile needs a hand topology with rest_verts"
            return None
        return obj

    def _simulate_group(self, key, jobs: list[SimJob], results: list[SimResult], prep) -> None:
        topology_hash, _, _ = key
        profile, obj = prep[0][0], prep[0][1]
        t0 = time.perf_counter()
        topology = self.topologies[topology_hash]
        rigid = self._warp_rigid.get_or_make(
            key, lambda: RigidHandScene(profile, obj, self._parts[topology_hash], topology.rest_verts))
        t1 = time.perf_counter()
        poses = [rigid.part_poses(j.hand_verts) for j in jobs]
        gravity = np.stack([np.asarray(profile.gravity_mps2 if j.gravity_mps2 is None else j.gravity_mps2, float)
                            for j in jobs])
        batch = _Batch(jobs, np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses]), gravity)
        t2 = time.perf_counter()
        n = len(jobs)
        nworld = n if not self.device.is_cuda else min(max(8, 1 << (n - 1).bit_length()), max(self.max_worlds, n))
        nconmax, njmax = self.nconmax, self.njmax
        while True:
            wkey = (key, nworld, nconmax, njmax)
            worlds = self._worlds.get_or_make(
                wkey, lambda: _Worlds(self.wp, self.mjw, rigid, profile, nworld, self.device, nconmax, njmax,
                                      self.use_graph, self.deterministic))
            t3 = time.perf_counter()
            ncon, traj, final_q, why, overflowed = worlds.run(batch)
            if not overflowed.any() or nconmax >= MAX_BUFFER_GROWTH * self.nconmax:
                break
            log.info("MJWarp buffers overflowed (nconmax %d, njmax %d): running the batch again with twice as "
                     "large buffers", nconmax, njmax)
            nconmax, njmax = 2 * nconmax, 2 * njmax
        t4 = time.perf_counter()
        for i, (job, res) in enumerate(zip(jobs, results)):
            tm = time.perf_counter()
            res.contact = bool(ncon[i] > 0)
            res.penetration_m = penetration_depth_m(job.hand_verts, job.obj_rot, job.obj_trans, obj)
            res.trajectory = traj[i]
            if why[i]:
                res.status, res.error = STATUS_DIVERGED, why[i]
            else:
                res.status, res.error = STATUS_OK, ""
                res.final_trans = final_q[i, :3].copy()
                res.displacement_m = displacement_m(job.obj_trans, res.final_trans)
                res.stable = res.displacement_m < profile.stable_threshold_m
                res.final_rot = quat_to_rot(final_q[i, 3:] / np.linalg.norm(final_q[i, 3:]))
            res.timing_s.update(prepare=prep[i][2], build=(t2 - t1) / n, compile=(t1 - t0 + t3 - t2) / n,
                                step=(t4 - t3) / n, measure=time.perf_counter() - tm,
                                rigid_fit_residual_m=poses[i][2])


def _profile_or_none(name: str) -> SimProfile | None:
    try:
        return get_profile(name)
    except KeyError:
        return None


def _internal(exc: Exception) -> str:
    return f"internal error: {exc.__class__.__name__}: {exc}".splitlines()[0][:500]
