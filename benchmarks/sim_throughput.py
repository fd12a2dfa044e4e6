"""Labels per second per core: our exact and fast modes against a reference-style baseline, one run.

    python benchmarks/sim_throughput.py [--num 200] [--seed 0] [--nonrigid 0.03] [--batch 32] [--procs 2]

Workload: examples/make_example.py's configurations (a 16-part capsule hand around a mug of ~25 CoACD
pieces; grasp, loose, no-thumb, floating and deep rows), with segment lengths jittered by
``--nonrigid`` so the parts do not move exactly rigidly.

The baseline does what the original implementation did per configuration: write each hand part as an
OBJ file, write a fresh MJCF file that references them (the object pieces as OBJ files written once),
compile it from disk, and simulate in a new process pool per batch of ``--batch`` configurations. It
measures with the same functions as ours (SD from the free joint, libigl penetration), so the ratio is
the scene pipeline's, not the metric's. The decomposition is computed (or read from the cache) before
any timing starts.

Prints medians of the per-label time split and the share of time outside stepping (``step`` is
mj_forward at the initial pose plus the 100 mj_step calls: the physics limit).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.make_example import make_configs  # noqa: E402
from protocol import DEEPSIMHO_V1, DEEPSIMHO_V1_FAST, get_profile  # noqa: E402
from simworker.batch import make_simulator, simulate_configs  # noqa: E402
from simworker.measure import displacement_m, penetration_depth_m  # noqa: E402
from simworker.run import rot_to_quat  # noqa: E402

SPLIT = ("build", "compile", "step", "measure")


# ----------------------------------------------------------------------------- reference-style baseline

_B = {}


def _baseline_init(obj, piece_dir, parts, profile, asset_cache):
    if not asset_cache:  # MuJoCo before 3.x had no asset cache: every mesh was processed per compile
        mujoco.mj_setCacheCapacity(mujoco.mj_getCache(), 0)
    _B.update(obj=obj, piece_dir=piece_dir, parts=parts, profile=profile, tmp=tempfile.mkdtemp(prefix="dsho-ref-"))


def _baseline_label(args):
    row, hand_verts, rot, trans = args
    obj, parts, p, tmp = _B["obj"], _B["parts"], _B["profile"], _B["tmp"]
    t0 = time.perf_counter()
    mesh_xml, hand_geoms = [], []
    for lb, idx, f in zip(parts.labels, parts.vert_index, parts.faces):
        # One file per sample and part: MuJoCo's asset cache would serve a rewritten file of the same
        # name and timestamp from the previous sample.
        path = os.path.join(tmp, f"sample_{row}_part_{lb}.obj")
        trimesh.Trimesh(hand_verts[idx], f, process=False).export(path)
        mesh_xml.append(f'<mesh name="part_{lb}" file="{path}"/>')
        hand_geoms.append(f'<geom type="mesh" mesh="part_{lb}"/>')
    for i in range(obj.n_pieces):
        mesh_xml.append(f'<mesh name="piece_{i}" file="{_B["piece_dir"]}/piece_{i}.obj"/>')
    # The reference also carried the full object mesh as a non-colliding visual geom.
    mesh_xml.append(f'<mesh name="visual" file="{_B["piece_dir"]}/visual.obj"/>')
    I = obj.inertia_kgm2
    q = rot_to_quat(rot)
    xml = f"""<mujoco><compiler angle="radian"/>
<option timestep="{p.timestep_s}" gravity="{' '.join(map(str, p.gravity_mps2))}" integrator="{p.integrator}" cone="{p.cone}"/>
<asset>{''.join(mesh_xml)}</asset>
<worldbody><body name="hand">{''.join(hand_geoms)}</body>
<body name="object" pos="{' '.join(map(str, trans))}" quat="{' '.join(map(str, q))}"><freejoint/>
<inertial pos="{' '.join(map(str, obj.com_m))}" mass="{obj.mass_kg}" fullinertia="{I[0,0]} {I[1,1]} {I[2,2]} {I[0,1]} {I[0,2]} {I[1,2]}"/>
{''.join(f'<geom type="mesh" mesh="piece_{i}"/>' for i in range(obj.n_pieces))}
<geom type="mesh" mesh="visual" contype="0" conaffinity="0"/></body></worldbody>
<actuator><adhesion body="hand" ctrlrange="0 10" gain="{p.adhesion_gain}"/></actuator></mujoco>"""
    xml_path = os.path.join(tmp, f"sample_{row}.xml")
    with open(xml_path, "w") as f:
        f.write(xml)
    t1 = time.perf_counter()
    model = mujoco.MjModel.from_xml_path(xml_path)
    data = mujoco.MjData(model)
    t2 = time.perf_counter()
    data.ctrl[0] = p.adhesion_ctrl
    mujoco.mj_forward(model, data)
    contact = data.ncon > 0
    for _ in range(p.n_steps):
        mujoco.mj_step(model, data)
    t3 = time.perf_counter()
    sd = displacement_m(trans, data.qpos[:3])
    pen = penetration_depth_m(hand_verts, rot, trans, obj)
    t4 = time.perf_counter()
    return sd, contact, pen, {"build": t1 - t0, "compile": t2 - t1, "step": t3 - t2, "measure": t4 - t3}


def run_baseline(batch, obj, parts, procs: int, batch_size: int, asset_cache: bool = True):
    piece_dir = tempfile.mkdtemp(prefix="dsho-ref-pieces-")
    for i, (v, f) in enumerate(obj.pieces):  # the reference shipped pre-decomposed pieces as files
        trimesh.Trimesh(v, f, process=False).export(f"{piece_dir}/piece_{i}.obj")
    trimesh.Trimesh(obj.verts, obj.faces, process=False).export(f"{piece_dir}/visual.obj")
    rows = [(i, batch.hand_verts[i], batch.obj_rot[i], batch.obj_trans[i]) for i in range(len(batch))]
    out = []
    t0 = time.perf_counter()
    for start in range(0, len(rows), batch_size):
        # A new process pool per batch, as the original implementation did.
        with multiprocessing.Pool(procs, initializer=_baseline_init,
                                  initargs=(obj, piece_dir, parts, DEEPSIMHO_V1, asset_cache)) as pool:
            out += pool.map(_baseline_label, rows[start:start + batch_size])
    return out, time.perf_counter() - t0


# ----------------------------------------------------------------------------- ours


def run_ours(batch, profile, procs: int):
    t0 = time.perf_counter()
    results = simulate_configs(batch, profile, procs=procs)
    return results, time.perf_counter() - t0


def mj_step_only(batch, sim, profile) -> float:
    """Seconds per label of the profile's own scenes doing nothing but the 100 ``mj_step`` calls (the
    scene built, compiled or posed, and the initial state set, outside the timing): the physics limit."""
    import mujoco

    from simworker.rigid import RigidHandScene
    from simworker.run import ADHESION_ACTUATOR, object_qpos_slice
    from simworker.scene import build_scene

    jobs = batch.jobs(profile)
    obj = sim.prepared_object(profile, batch.object.hash)
    times = []
    rigid = None
    for job in jobs:
        if profile.hand_geometry == "rigid":
            if rigid is None:
                rigid = RigidHandScene(profile, obj, sim._parts[job.hand_topology], batch.topology.rest_verts)
            rigid.pose(job.hand_verts)
            model, data = rigid.model, rigid.data
            mujoco.mj_resetData(model, data)
        else:
            model = build_scene(profile, obj, sim.part_meshes(job), job.gravity_mps2).compile()
            data = mujoco.MjData(model)
        model.opt.gravity[:] = profile.gravity_mps2
        qs = object_qpos_slice(model)
        data.qpos[qs] = np.concatenate([job.obj_trans, rot_to_quat(job.obj_rot)])
        data.ctrl[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, ADHESION_ACTUATOR)] = profile.adhesion_ctrl
        mujoco.mj_forward(model, data)
        t0 = time.perf_counter()
        for _ in range(profile.n_steps):
            mujoco.mj_step(model, data)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _row(name, walls, n, timings, procs):
    """Print one variant: median labels/s over repeats, median per-label split over all labels."""
    med = {k: 1e3 * float(np.median([t[k] for t in timings])) for k in SPLIT}
    rate = float(np.median([n / w for w in walls]))
    total_step = sum(t["step"] for t in timings)
    outside = 1.0 - total_step / (sum(walls) * procs)
    print(f"{name:<28} {procs:>5} {rate:>9.1f} {rate / procs:>10.1f}   "
          + "  ".join(f"{med[k]:>7.2f}" for k in SPLIT) + f"   {100 * outside:>6.1f}%")
    return rate / procs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--nonrigid", type=float, default=0.03)
    ap.add_argument("--batch", type=int, default=32, help="configurations per baseline process pool")
    ap.add_argument("--procs", type=int, default=2, help="also measure with this many processes (0: skip)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of every variant (medians)")
    args = ap.parse_args()

    batch, kinds = make_configs(args.num, args.seed, args.nonrigid)
    sim = make_simulator(batch, None)
    t = time.perf_counter()
    obj = sim.prepared_object(DEEPSIMHO_V1, batch.object.hash)
    parts = sim._parts[batch.topology.hash]
    print(f"mujoco {mujoco.__version__}, {os.cpu_count()} cpus")
    print(f"workload: {len(batch)} configurations ({', '.join(f'{k} {kinds.count(k)}' for k in dict.fromkeys(kinds))}),"
          f" nonrigid {args.nonrigid}; mug {obj.n_pieces} convex pieces ({obj.pieces_source}, "
          f"{time.perf_counter() - t:.1f} s); hand {parts.n_parts} parts, {batch.topology.n_verts} vertices")
    print(f"\nmedians over {args.repeats} interleaved repeats")
    print(f"{'':<28} {'procs':>5} {'labels/s':>9} {'per core':>10}   "
          + "  ".join(f"{k:>7}" for k in SPLIT) + "   outside step")
    print(f"{'':<28} {'':>5} {'':>9} {'':>10}   " + "  ".join(f"{'ms':>7}" for _ in SPLIT) + "   (share of wall)")

    variants = [
        ("base", "baseline (reference-style)", lambda p: run_baseline(batch, obj, parts, p, args.batch)),
        ("base_nc", "  same, MuJoCo cache off",
         lambda p: run_baseline(batch, obj, parts, p, args.batch, asset_cache=False)),
        ("deepsimho-v1", "ours exact (deepsimho-v1)", lambda p: run_ours(batch, DEEPSIMHO_V1, p)),
        ("deepsimho-v1-fast", "ours fast (-fast)", lambda p: run_ours(batch, DEEPSIMHO_V1_FAST, p)),
    ]
    runs = {}
    limits = {p.name: [] for p in (DEEPSIMHO_V1, DEEPSIMHO_V1_FAST)}
    for procs in [1] + ([args.procs] if args.procs > 1 else []):
        walls = {key: [] for key, _, _ in variants}
        timings = {key: [] for key, _, _ in variants}
        for _ in range(args.repeats):  # interleaved, so slow phases of the machine hit every variant
            for key, _, run in variants:
                out, wall = run(procs)
                walls[key].append(wall)
                timings[key] += [o[3] for o in out] if key.startswith("base") else [r.timing_s for r in out]
                runs[key + "_out"] = out
                if procs == 1 and key in limits:  # the physics limit, right after the same profile's run
                    limits[key].append(mj_step_only(batch, sim, get_profile(key)))
        for key, name, _ in variants:
            runs[(key, procs)] = _row(name, walls[key], len(batch), timings[key], procs)

    print()
    for procs in [1] + ([args.procs] if args.procs > 1 else []):
        for key, what in [("base", "baseline"), ("base_nc", "baseline without MuJoCo's asset cache")]:
            b = runs[(key, procs)]
            print(f"speed-up per core, {procs} proc(s), vs {what}: exact {runs[('deepsimho-v1', procs)] / b:.2f}x, "
                  f"fast {runs[('deepsimho-v1-fast', procs)] / b:.2f}x  (targets: 2x and 4x)")
    limit = {name: float(np.median(v)) for name, v in limits.items()}
    for p in (DEEPSIMHO_V1, DEEPSIMHO_V1_FAST):
        rate = runs[(p.name, 1)]
        print(f"{p.name}: {rate:.1f} labels/s per core, {100 * rate * limit[p.name]:.0f}% of its scenes' mj_step-only "
              f"rate ({1 / limit[p.name]:.1f} labels/s: 100 mj_step calls, {1e3 * limit[p.name]:.2f} ms), "
              f"{rate / runs[('base', 1)]:.2f}x the reference-style baseline (targets: 60% exact, 85% fast)")
    step_share = np.median([b[3]["step"] / sum(b[3].values()) for b in runs["base_out"]])
    print(f"physics floor: stepping is {100 * step_share:.0f}% of the cached baseline's per-label time, so any "
          f"pipeline that runs the same physics is at most {1 / step_share:.2f}x faster per core")

    exact, fast, base = runs["deepsimho-v1_out"], runs["deepsimho-v1-fast_out"], runs["base_out"]
    ok = [i for i in range(len(batch)) if exact[i].status == fast[i].status == "ok"]
    sd_e = np.array([exact[i].displacement_m for i in ok])
    sd_f = np.array([fast[i].displacement_m for i in ok])
    d = np.abs(sd_f - sd_e)
    thr = DEEPSIMHO_V1.stable_threshold_m
    agree = np.mean((sd_e < thr) == (sd_f < thr))
    resid = np.array([fast[i].timing_s["rigid_fit_residual_m"] for i in ok])
    print(f"\nfast vs exact on {len(ok)} rows: stable label agrees on {100 * agree:.1f}%; |dSD| median "
          f"{1e3 * np.median(d):.3f} mm, p95 {1e3 * np.percentile(d, 95):.3f} mm, max {1e3 * d.max():.2f} mm; "
          f"rigid fit residual median {1e3 * np.median(resid):.3f} mm, max {1e3 * resid.max():.3f} mm")
    sd_b = np.array([base[i][0] for i in ok])
    agree_b = np.mean((sd_b < thr) == (sd_e < thr))
    print(f"baseline vs exact (sanity): stable label agrees on {100 * agree_b:.1f}%; "
          f"|dSD| median {1e3 * np.median(np.abs(sd_b - sd_e)):.3f} mm (OBJ text rounds the geometry)")
    stable = np.mean(sd_e < thr)
    print(f"stable rows (exact): {100 * stable:.1f}%")


if __name__ == "__main__":
    main()
