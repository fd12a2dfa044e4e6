"""Geometry for tests whose answers are known without the code: boxes, pads, a cube object."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from protocol import DEEPSIMHO_V1, HandTopology, ObjectMesh, SimJob, SimProfile, SimResult
from simworker.configs import ConfigBatch

G = 9.8
CUBE_HALF_M = 0.02  # a 4 cm cube: 64 g at 1000 kg/m^3


def box(centre, half_extents) -> tuple[np.ndarray, np.ndarray]:
    b = trimesh.creation.box(extents=2 * np.asarray(half_extents, float))
    return b.vertices + np.asarray(centre, float), b.faces.astype(np.int64)


def cube_object(half: float = CUBE_HALF_M, centre=(0.0, 0.0, 0.0)) -> ObjectMesh:
    v, f = box(centre, [half] * 3)
    return ObjectMesh(v, f, "cube")


def hand_from_parts(parts: list[tuple[np.ndarray, np.ndarray]]):
    """Concatenate part meshes into (verts, faces, labels) with label i for part i."""
    verts, faces, labels, n = [], [], [], 0
    for i, (v, f) in enumerate(parts):
        verts.append(v)
        faces.append(f + n)
        labels.append(np.full(len(v), i))
        n += len(v)
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(labels)


def pads(penetration_m: float, sides=(-1, 1), half_thickness: float = 0.005, half_size: float = 0.03):
    """Two pads (boxes) pressing the cube from -x and +x, each ``penetration_m`` into its face."""
    parts = []
    for s in sides:
        x = s * (CUBE_HALF_M + half_thickness - penetration_m)
        parts.append(box([x, 0.0, 0.0], [half_thickness, half_size, half_size]))
    return hand_from_parts(parts)


def batch_of(rows_verts, faces, labels, obj: ObjectMesh, rots=None, trans=None, rest=None) -> ConfigBatch:
    rows_verts = np.asarray(rows_verts, float)
    n = len(rows_verts)
    rots = np.tile(np.eye(3), (n, 1, 1)) if rots is None else np.asarray(rots, float)
    trans = np.zeros((n, 3)) if trans is None else np.asarray(trans, float)
    return ConfigBatch(HandTopology(faces, labels, rest), obj, rows_verts, rots, trans)


def job(verts, topo: HandTopology, obj: ObjectMesh, rot=None, trans=None, profile: SimProfile = DEEPSIMHO_V1,
        job_id="j") -> SimJob:
    return SimJob.of(job_id, hand_verts=verts, hand=topo, obj=obj, obj_rot=np.eye(3) if rot is None else rot,
                     obj_trans=np.zeros(3) if trans is None else trans, profile=profile)


def free_fall_m(n_steps: int, dt: float, g: float = G) -> float:
    """Semi-implicit Euler from rest: v_k = k g dt, x_n = sum_k v_k dt = g dt^2 n (n + 1) / 2."""
    return g * dt * dt * n_steps * (n_steps + 1) / 2


def write_ycb_obj(path, verts, faces, seams: bool = False) -> None:
    """An OBJ like YCB's textured_simple.obj; with ``seams`` every face has its own vertices (and UVs),
    as a texture atlas splits them."""
    verts, faces = np.asarray(verts, float), np.asarray(faces, int)
    if seams:
        verts, faces = verts[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)
    lines = ["mtllib textured_simple.obj.mtl"]
    lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in verts]
    lines += [f"vt {(i % 7) / 7:.4f} {(i % 5) / 5:.4f}" for i in range(len(verts))]
    lines += ["f " + " ".join(f"{i + 1}/{i + 1}" for i in face) for face in faces]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def fake_job(i: int, profile_hash: str = "ab" * 8) -> SimJob:
    """A job that is never simulated (fake asset hashes), different for every ``i``: for the label cache."""
    v = np.random.default_rng(i).normal(size=(8, 3))
    return SimJob(job_id=f"j{i}", hand_verts=v, hand_topology="1" * 16, object="2" * 16, obj_rot=np.eye(3),
                  obj_trans=np.zeros(3), profile="deepsimho-v1", profile_hash=profile_hash)


def fake_result(job: SimJob, i: int, simulator: str, status: str = "ok") -> SimResult:
    """A result for ``fake_job(i)`` whose SD is ``i`` metres, so a row read back names its job."""
    return SimResult(job_id=job.job_id, status=status, displacement_m=float(i), stable=i % 2 == 0,
                     trajectory=np.full((5, 3), float(i)), profile=job.profile, profile_hash=job.profile_hash,
                     simulator=simulator)


def run_main(capsys, main, *args):
    """A command line's ``main(ARGS)`` in this process, as its process would run it: (returncode, stdout,
    stderr). A new interpreter would spend seconds importing torch (or a second on MuJoCo and trimesh),
    which the test process has imported already; a test about the process itself (a signal, its imports,
    bytes written by worker processes) starts one instead."""
    import logging
    import sys
    from types import SimpleNamespace

    capsys.readouterr()
    # What a process without logging configured prints (Python's last-resort handler: warnings and
    # worse, the bare message, on stderr), which pytest's own log handlers would otherwise take.
    handler = logging.StreamHandler(sys.stderr)
    handler.setLevel(logging.WARNING)
    logging.getLogger().addHandler(handler)
    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    finally:
        logging.getLogger().removeHandler(handler)
    out = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)


def run_trainer(capsys, *args):
    """``trainer ARGS`` in this process (:func:`run_main`)."""
    from trainer.cli import main

    return run_main(capsys, main, *args)


def run_benchmark(capsys, name: str, *args):
    """``python benchmarks/NAME.py ARGS`` in this process (its ``main(argv)``): (returncode, stdout,
    stderr); an exception is the test's failure, with its traceback."""
    import importlib.util
    from pathlib import Path
    from types import SimpleNamespace

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    capsys.readouterr()
    try:
        module.main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)
