"""Jobs from poses, and what their results say: :func:`jobs_of` (a batch of configurations as SimJobs),
:func:`stable_flags`, :func:`capped_sd_m`. No torch: the command lines import it while parsing."""

from __future__ import annotations

import hashlib

import numpy as np

from protocol import STATUS_OK, SimJob, SimProfile

# ------------------------------------------------------------------------------------------ results


def job_key(job: SimJob) -> str:
    """What a label depends on, hashed: the job's arrays and asset hashes, its profile's name and hash
    (never its id): the label cache's key, and how a correction is matched to its job."""
    h = hashlib.sha256()
    for part in (job.hand_topology, job.object, job.profile, job.profile_hash):
        h.update(part.encode())
        h.update(b"|")
    for a in (job.hand_verts, job.obj_rot, job.obj_trans, job.gravity_mps2):
        if a is None:
            h.update(b"none|")
        else:
            a = np.ascontiguousarray(a, dtype=np.float64)
            h.update(f"{a.shape}|".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def stable_flags(results) -> np.ndarray:
    """(N,) whether each result is a successful simulation that ended stable."""
    return np.array([r.status == STATUS_OK and bool(r.stable) for r in results], bool)


def capped_sd_m(results, profile: SimProfile) -> np.ndarray:
    """(N,) each result's SD (m) capped at the profile's free fall, a failed simulation at the cap: what a
    search's objective and the refinement's probes count."""
    cap = profile.sd_cap_m
    return np.array([min(r.displacement_m, cap) if r.status == STATUS_OK else cap for r in results], float)


def jobs_of(ids: list[str], hand_verts, hand, obj, obj_rot, obj_trans, profile, gradient=False, **kw) -> list[SimJob]:
    """SimJobs of a batch of configurations: ``ids`` (N,), hand vertices (N, V, 3), the hand topology (or
    its hash), the object (one mesh or hash for all, or N of them), its pose (N, 3, 3) and (N, 3), camera
    frame, metres (tensors on any device or arrays, sent as float64); ``gradient`` one flag or N."""
    f64 = lambda a: (a.detach().double().cpu().numpy() if hasattr(a, "detach")  # noqa: E731  (a tensor)
                     else np.asarray(a, np.float64))
    verts, rot, trans = f64(hand_verts), f64(obj_rot), f64(obj_trans)
    n = len(ids)
    objs = obj if isinstance(obj, (list, tuple, np.ndarray)) else [obj] * n
    grads = gradient if isinstance(gradient, (list, tuple, np.ndarray)) else [gradient] * n
    return [SimJob.of(ids[k], hand_verts=verts[k], hand=hand, obj=objs[k], obj_rot=rot[k], obj_trans=trans[k],
                      profile=profile, gradient=bool(grads[k]), **kw) for k in range(n)]
