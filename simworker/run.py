"""Run a compiled scene through the profile: place the object, hold the adhesion, step, watch for
divergence. Nothing here knows about meshes or metrics.

Note: after ``mj_step`` the body poses in ``data.xpos`` are those *before* the final integration
(MuJoCo computes kinematics at the start of a step); the state is ``data.qpos``. We therefore read
the object's pose from its free joint's ``qpos``, never from ``xpos``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from protocol import SimProfile

from .scene import ADHESION_ACTUATOR, OBJECT_JOINT

log = logging.getLogger("simworker.mujoco")
# MuJoCo prints warnings and appends them to MUJOCO_LOG.TXT in the working directory; we read the
# warning counters in mjData instead and send the text to logging.
mujoco.set_mju_user_warning(lambda msg: log.info("MuJoCo: %s", msg))

_DIVERGENCE_WARNINGS = {
    mujoco.mjtWarning.mjWARN_BADQACC: "bad acceleration (MuJoCo reset the state)",
    mujoco.mjtWarning.mjWARN_BADQVEL: "bad velocity",
    mujoco.mjtWarning.mjWARN_BADQPOS: "bad position",
    mujoco.mjtWarning.mjWARN_CNSTRFULL: "constraint buffer full",
    mujoco.mjtWarning.mjWARN_CONTACTFULL: "contact buffer full",
}


@dataclass
class Rollout:
    initial_ncon: int  # contacts between hand and object at the initial pose
    initial_min_dist_m: float  # smallest contact distance at the initial pose (negative = overlap)
    trajectory_m: np.ndarray  # (S, 3) object origin after every trajectory_every_steps steps
    final_trans_m: np.ndarray  # (3,)
    final_quat: np.ndarray  # (4,) w, x, y, z
    divergence: str | None  # why the run is not trustworthy, or None


def object_qpos_slice(model: mujoco.MjModel) -> slice:
    adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, OBJECT_JOINT)]
    return slice(adr, adr + 7)


def rot_to_quat(rot: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, np.float64).ravel())
    return quat


def quat_to_rot(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, np.float64))
    return mat.reshape(3, 3)


_WARNING_IDS = np.array([int(w) for w in _DIVERGENCE_WARNINGS])


def _divergence(data: mujoco.MjData, qs: slice) -> str | None:
    if data.warning.number[_WARNING_IDS].any():  # all counters in one read
        for w, what in _DIVERGENCE_WARNINGS.items():
            if data.warning[w].number:
                return f"MuJoCo warning: {what} at t={data.time:.3f} s"
    if not (np.isfinite(data.qpos[qs]).all() and np.isfinite(data.qvel).all()):
        return f"state became NaN/Inf at t={data.time:.3f} s"
    return None


def run_profile(
    model: mujoco.MjModel,
    profile: SimProfile,
    obj_rot: np.ndarray,
    obj_trans: np.ndarray,
    gravity_mps2: np.ndarray | None = None,
    data: mujoco.MjData | None = None,
    observer: Callable[[int, mujoco.MjData], None] | None = None,
) -> Rollout:
    """Simulate from rest at the given object pose. ``data`` may be reused (it is fully reset).
    ``observer(step, data)``, if given, is called after the initial ``mj_forward`` (step 0) and after
    every ``mj_step`` (step 1..n); it must only read ``data`` (the renderer draws the real run this way)."""
    if data is None:
        data = mujoco.MjData(model)
    else:
        mujoco.mj_resetData(model, data)
    model.opt.gravity[:] = profile.gravity_mps2 if gravity_mps2 is None else gravity_mps2
    qs = object_qpos_slice(model)
    data.qpos[qs] = np.concatenate([obj_trans, rot_to_quat(obj_rot)])
    data.ctrl[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, ADHESION_ACTUATOR)] = profile.adhesion_ctrl
    mujoco.mj_forward(model, data)
    ncon = int(data.ncon)
    min_dist = float(data.contact.dist[:ncon].min()) if ncon else float("inf")

    traj = np.full((profile.n_trajectory_samples, 3), np.nan)
    divergence = _divergence(data, qs)
    if observer is not None:
        observer(0, data)
    for k in range(profile.n_trajectory_samples):
        if divergence:
            break
        if observer is None:
            mujoco.mj_step(model, data, nstep=profile.trajectory_every_steps)  # the same steps, one call
        else:
            for i in range(profile.trajectory_every_steps):
                mujoco.mj_step(model, data)
                observer(k * profile.trajectory_every_steps + i + 1, data)
        divergence = _divergence(data, qs)
        traj[k] = data.qpos[qs][:3]
    q = data.qpos[qs]
    return Rollout(ncon, min_dist, traj, q[:3].copy(), q[3:].copy(), divergence)


def fd_gradient(
    model: mujoco.MjModel,
    profile: SimProfile,
    obj_rot: np.ndarray,
    obj_trans: np.ndarray,
    gravity_mps2: np.ndarray | None = None,
    eps: float = 1e-4,
) -> np.ndarray:
    """d SD / d (initial object position (3), initial rotation tangent (3)) by finite differences:
    MuJoCo's ``mjd_transitionFD`` (centred, ``eps`` as in the paper's supplement) at every step,
    chained over the run. The rotation tangent is the free joint's (body-frame angular) coordinate.
    Only the object has degrees of freedom, as the hand is static."""
    data = mujoco.MjData(model)
    model.opt.gravity[:] = profile.gravity_mps2 if gravity_mps2 is None else gravity_mps2
    qs = object_qpos_slice(model)
    data.qpos[qs] = np.concatenate([obj_trans, rot_to_quat(obj_rot)])
    data.ctrl[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, ADHESION_ACTUATOR)] = profile.adhesion_ctrl
    mujoco.mj_forward(model, data)
    n = 2 * model.nv + model.na
    a = np.zeros((n, n))
    jac = np.eye(n)
    p0 = data.qpos[qs][:3].copy()
    for _ in range(profile.n_steps):
        mujoco.mjd_transitionFD(model, data, eps, True, a, None, None, None)
        jac = a @ jac
        mujoco.mj_step(model, data)
    d = data.qpos[qs][:3] - p0
    sd = float(np.linalg.norm(d))
    if sd == 0.0 or not np.isfinite(jac).all():
        return np.zeros(6)
    u = d / sd
    dpos = jac[:3, :6].copy()  # position tangent rows, w.r.t. the initial position and rotation tangents
    dpos[:, :3] -= np.eye(3)  # SD measures from the initial position
    return u @ dpos
