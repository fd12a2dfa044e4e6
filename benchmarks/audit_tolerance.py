"""How much the labels of one workload differ between kinds of CPU: the figures behind the pool audit's
tolerance (``trainer/labels/audit.py``, docs/operations.md "The audit").

MuJoCo's and numpy's floating point is not bit-identical across CPUs: glibc's libm picks its ``exp``/
``sin``/``pow`` code by the CPU's features (FMA, AVX2), and numpy its SIMD loops (AVX-512 or not). This
machine can run the same workload as several of those CPU kinds: glibc's tunables hide features from
libm (``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA``, what a CPU without FMA runs), numpy's
``NPY_DISABLE_CPU_FEATURES`` hides AVX-512 from numpy (what a CPU without it runs). A last variant moves
each object by one unit in the last place of its coordinates: what any other rounding difference could
start from. Every variant simulates the same noisy grasps (the refinement benchmark's noise on the
synthetic generator's grasps) in its own process; each is compared with the native run: the status, the
stable side, and |dSD|.

    python benchmarks/audit_tolerance.py --out out/audit_tolerance --num 400

Prints a table and writes ``OUT/audit_tolerance-PROFILE-NUM-seedSEED.json``; the simulated results of every
variant are kept in ``OUT`` (a rerun simulates only the variants it lacks).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

NUMPY_NO_AVX512 = "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"
# (name, environment, move the object by: "ulp" one unit in the last place, a number that many metres)
VARIANTS = [
    ("native again", {}, ""),
    ("libm without FMA/AVX2", {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"}, ""),
    ("numpy without AVX-512", {"NPY_DISABLE_CPU_FEATURES": NUMPY_NO_AVX512}, ""),
    ("both", {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA", "NPY_DISABLE_CPU_FEATURES": NUMPY_NO_AVX512}, ""),
    ("object moved by 1 ulp", {}, "ulp"),
    ("object moved by 1 um", {}, "1e-6"),
]
TOLERANCES_MM = (0.01, 0.1, 0.5, 1.0, 2.0, 5.0)


def make_jobs(path: Path, num: int, seed: int, profile_name: str) -> None:
    """``num`` noisy grasps as jobs, written with their assets (msgpack)."""
    import torch

    from protocol import SimJob, get_profile, packb
    from trainer.data.synth import DEFAULT_OBJECTS, SynthGenerator
    from trainer.hand import load_hand
    from trainer.data.grasp_sets import GraspSet
    from trainer.labels.configs import Config
    from trainer.deepsim.noise import Noise

    hand = load_hand("procedural")
    gen = SynthGenerator(hand, DEFAULT_OBJECTS, seed, image_size=64)
    scenes = [gen.scene(i) for i in range(num)]
    names = sorted({s.obj.name for s in scenes})
    objs = {s.obj.name: s.obj.as_asset() for s in scenes}
    g = GraspSet(names, np.stack([s.pose for s in scenes]), np.stack([s.betas for s in scenes]),
                 np.stack([s.trans for s in scenes]), np.array([names.index(s.obj.name) for s in scenes]),
                 np.stack([s.obj_rot for s in scenes]), np.stack([s.obj_trans for s in scenes]), np.zeros(num),
                 np.zeros(num, bool))
    noisy = Noise().apply(Config.of_grasps(g, hand), torch.Generator().manual_seed(seed))
    with torch.no_grad():
        verts = hand(noisy.rot, noisy.betas, noisy.trans).verts
    profile, topology = get_profile(profile_name), hand.topology()
    jobs = [SimJob.of(str(i), hand_verts=verts[i].double().numpy(), hand=topology,
                      obj=objs[names[int(noisy.obj_index[i])]], obj_rot=noisy.obj_rot[i].double().numpy(),
                      obj_trans=noisy.obj_trans[i].double().numpy(), profile=profile) for i in range(num)]
    path.write_bytes(packb({"assets": [topology.to_wire()] + [objs[n].to_wire() for n in names],
                            "jobs": [j.to_wire() for j in jobs]}))


def simulate(jobs_path: Path, out: Path, move: str) -> None:
    """Simulate every job in this process (single-threaded) and save status, SD and stable side."""
    from protocol import SimJob, asset_from_wire, unpackb
    from protocol.messages import HandTopology
    from simworker.decompose import cached_pieces
    from simworker.engine import Simulator
    from trainer.objects.decompositions import SHIPPED_CACHE_DIR

    d = unpackb(jobs_path.read_bytes())
    sim = Simulator(fetch_pieces=lambda key: cached_pieces(key, SHIPPED_CACHE_DIR))
    for a in d["assets"]:
        asset = asset_from_wire(a)
        (sim.add_hand_topology if isinstance(asset, HandTopology) else sim.add_object)(asset)
    status, sd, stable = [], [], []
    for w in d["jobs"]:
        job = SimJob.from_wire(w)
        if move == "ulp":
            job.obj_trans = np.nextafter(job.obj_trans, np.inf)
        elif move:
            job.obj_trans = job.obj_trans + float(move) / np.sqrt(3.0)  # |move| along the diagonal
        r = sim.simulate(job)
        status.append(r.status)
        sd.append(r.displacement_m)
        stable.append(r.stable)
    np.savez(out, status=np.array(status), sd_m=np.array(sd), stable=np.array(stable))


def audit_disagreements(base: dict, other: dict) -> int:
    """Pairs the pool's audit, with its default tolerance, would call a disagreement."""
    from protocol import SimResult
    from trainer.labels.audit import disagreement

    res = lambda d, i: SimResult(str(i), str(d["status"][i]), displacement_m=float(d["sd_m"][i]),  # noqa: E731
                                 stable=bool(d["stable"][i]))
    return sum(disagreement(res(base, i), res(other, i)) is not None for i in range(len(base["status"])))


def compare(base: dict, other: dict) -> dict:
    ok = (base["status"] == "ok") & (other["status"] == "ok")
    m = np.maximum(base["sd_m"][ok], other["sd_m"][ok])
    stable_range = m < 0.01  # both SDs under the stable threshold (deepsimho-v1: 1 cm)
    dsd_mm = 1e3 * np.abs(base["sd_m"][ok] - other["sd_m"][ok])
    n = len(base["status"])
    return {
        "n": int(n),
        "status_differs": int(np.sum(base["status"] != other["status"])),
        "bit_identical_sd": int(np.sum(base["sd_m"][ok] == other["sd_m"][ok])),
        "side_differs": int(np.sum(base["stable"][ok] != other["stable"][ok])),
        "dsd_median_mm": float(np.median(dsd_mm)) if len(dsd_mm) else None,
        "dsd_p95_mm": float(np.percentile(dsd_mm, 95)) if len(dsd_mm) else None,
        "dsd_p99_mm": float(np.percentile(dsd_mm, 99)) if len(dsd_mm) else None,
        "dsd_max_mm": float(dsd_mm.max()) if len(dsd_mm) else None,
        "dsd_over_mm": {str(t): int(np.sum(dsd_mm > t)) for t in TOLERANCES_MM},
        "dsd_max_stable_range_mm": float(dsd_mm[stable_range].max()) if stable_range.any() else None,
        "rel_dsd_max": float(np.max(dsd_mm / 1e3 / np.maximum(m, 1e-12))) if len(m) else None,
        "audit_disagreements": audit_disagreements(base, other),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/audit_tolerance"))
    ap.add_argument("--num", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="deepsimho-v1")
    ap.add_argument("--simulate", type=Path, help=argparse.SUPPRESS)  # internal: one variant's process
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--move", default="", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.simulate:
        simulate(a.simulate, a.result, a.move)
        return 0
    a.out.mkdir(parents=True, exist_ok=True)
    jobs = a.out / f"jobs-{a.profile}-{a.num}-seed{a.seed}.msgpack"
    if not jobs.is_file():
        make_jobs(jobs, a.num, a.seed, a.profile)
    runs = {}
    for name, env, move in [("native", {}, "")] + VARIANTS:
        res = a.out / f"{jobs.stem}-{name.replace(' ', '_').replace('/', '-')}.npz"
        if not res.is_file():
            t0 = time.perf_counter()
            from simworker.entry import single_thread_env

            subprocess.run([sys.executable, __file__, "--simulate", str(jobs), "--result", str(res)]
                           + (["--move", move] if move else []), check=True, env=single_thread_env(dict(os.environ, **env)))
            print(f"{name}: simulated in {time.perf_counter() - t0:.0f} s", flush=True)
        with np.load(res) as d:
            runs[name] = {k: d[k] for k in d.files}
    from simworker.stats import cpu_model

    cpu = cpu_model()
    report = {"profile": a.profile, "num": a.num, "seed": a.seed, "cpu": cpu,
              "native_status": {s: int(np.sum(runs["native"]["status"] == s)) for s in set(runs["native"]["status"])},
              "native_stable": int(np.sum(runs["native"]["stable"])),
              "variants": {name: {"env": env, "move": move, **compare(runs["native"], runs[name])}
                           for name, env, move in VARIANTS}}
    print(f"{a.num} noisy grasps, profile {a.profile}, on {cpu}; each variant against the native run "
          f"(stable max: the largest |dSD| where both SDs are under 1 cm; audit: pairs the audit's default "
          f"tolerance calls a disagreement)")
    print(f"{'variant':<24} {'status':>6} {'same SD':>8} {'side':>5} {'|dSD| med':>10} {'p95':>8} {'p99':>8} "
          f"{'max mm':>8} {'stable max':>10} {'max rel':>8} {'audit':>5}  over "
          + " ".join(f"{t:g}" for t in TOLERANCES_MM) + " mm")
    for name, v in report["variants"].items():
        f = lambda x: "-" if x is None else f"{x:.4f}"  # noqa: E731
        print(f"{name:<24} {v['status_differs']:>6} {v['bit_identical_sd']:>8} {v['side_differs']:>5} "
              f"{f(v['dsd_median_mm']):>10} {f(v['dsd_p95_mm']):>8} {f(v['dsd_p99_mm']):>8} {f(v['dsd_max_mm']):>8} "
              f"{f(v['dsd_max_stable_range_mm']):>10} {f(v['rel_dsd_max']):>8} {v['audit_disagreements']:>5}  "
              + " ".join(str(v["dsd_over_mm"][str(t)]) for t in TOLERANCES_MM))
    (a.out / f"audit_tolerance-{a.profile}-{a.num}-seed{a.seed}.json").write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
