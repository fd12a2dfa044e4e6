"""The MuJoCo Warp backend against deepsimho-v1: label agreement and labels/s, on sim_throughput's workload.

    python benchmarks/warp_check.py [--device cuda:0] [--num 200] [--seed 0] [--nonrigid 0.03]
                                    [--repeats 3] [--scale 1 8] [--max-worlds N]

Needs the ``warp`` extra (``pip install -e '.[warp]'``). Workload: benchmarks/sim_throughput.py's
(examples/make_example.py's configurations of a 16-part hand around a ~25-piece mug, segment lengths
jittered by ``--nonrigid``), built by the same function with the same defaults.

Prints, for ``deepsimho-v1-warp`` on the Warp device (the first GPU by default; ``--device cpu`` runs
Warp's CPU device, slowly): agreement with ``deepsimho-v1`` (same stable side, |dSD| median, p95 and max,
initial contact, statuses) and, as a reference, ``deepsimho-v1-fast``'s; then labels/s of the whole
batch in parallel worlds (after one warm-up batch that compiles kernels and captures CUDA graphs) at
each ``--scale`` (the workload tiled that many times into one batch: a GPU needs many worlds), against
``deepsimho-v1-fast`` on one CPU core, medians of ``--repeats`` interleaved runs. Target: at least 98%
same stable side.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from sim_throughput import make_configs, run_ours  # noqa: E402  (the same workload, the same CPU runner)

from protocol import DEEPSIMHO_V1, DEEPSIMHO_V1_FAST, DEEPSIMHO_V1_WARP  # noqa: E402
from simworker.configs import ConfigBatch  # noqa: E402
from simworker.warp_backend import WarpSimulator, WarpUnavailable  # noqa: E402

TARGET_SAME_SIDE = 0.98


def agreement(name: str, ref, other, thr: float) -> float:
    ok = [i for i in range(len(ref)) if ref[i].status == other[i].status == "ok"]
    sd_r = np.array([ref[i].displacement_m for i in ok])
    sd_o = np.array([other[i].displacement_m for i in ok])
    d = np.abs(sd_o - sd_r)
    same = float(np.mean((sd_r < thr) == (sd_o < thr)))
    contact = float(np.mean([ref[i].contact == other[i].contact for i in ok]))
    not_ok = sum(r.status != "ok" for r in other)
    print(f"{name:<39} {len(ok):>4} rows: same stable side {100 * same:5.1f}%   "
          f"|dSD| median {1e3 * np.median(d):7.3f} mm  p95 {1e3 * np.percentile(d, 95):7.3f} mm  "
          f"max {1e3 * d.max():7.2f} mm   contact agrees {100 * contact:5.1f}%   not ok {not_ok}")
    return same


def tiled(batch: ConfigBatch, k: int) -> ConfigBatch:
    return ConfigBatch(batch.topology, batch.object, np.tile(batch.hand_verts, (k, 1, 1)),
                       np.tile(batch.obj_rot, (k, 1, 1)), np.tile(batch.obj_trans, (k, 1)), batch.gravity_mps2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default=None, help="Warp device, e.g. cuda:0 or cpu (default: the preferred one)")
    ap.add_argument("--num", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--nonrigid", type=float, default=0.03)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved timing repeats (medians)")
    ap.add_argument("--scale", type=int, nargs="+", default=[1, 8],
                    help="time batches of the workload tiled this many times (default: 1 8)")
    ap.add_argument("--max-worlds", type=int, default=None, help="worlds per device batch (default: the whole batch)")
    ap.add_argument("--nondeterministic-too", action="store_true",
                    help="also time the largest batch with MJWarp's deterministic mode off (compiles its kernels)")
    args = ap.parse_args()

    batch, kinds = make_configs(args.num, args.seed, args.nonrigid)
    n = len(batch)
    try:
        ws = WarpSimulator(device=args.device, max_worlds=args.max_worlds or n * max(args.scale))
    except WarpUnavailable as exc:
        print(f"warp_check: {exc}", file=sys.stderr)
        return 2
    ws.add_object(batch.object)
    ws.add_hand_topology(batch.topology)
    print(f"{ws.simulator}; {os.cpu_count()} cpus")
    print(f"workload: {n} configurations ({', '.join(f'{k} {kinds.count(k)}' for k in dict.fromkeys(kinds))}), "
          f"nonrigid {args.nonrigid}")

    t0 = time.perf_counter()
    warp = ws.simulate_batch(batch.jobs(DEEPSIMHO_V1_WARP))
    first = time.perf_counter() - t0
    print(f"first warp batch of {n} (decomposition, kernel compilation or cache, graph capture): {first:.1f} s")
    exact, _ = run_ours(batch, DEEPSIMHO_V1, 1)
    fast, _ = run_ours(batch, DEEPSIMHO_V1_FAST, 1)

    print(f"\nagreement with deepsimho-v1 (stable: SD < {1e3 * DEEPSIMHO_V1.stable_threshold_m:g} mm)")
    same = agreement("deepsimho-v1-warp vs deepsimho-v1", exact, warp, DEEPSIMHO_V1.stable_threshold_m)
    agreement("deepsimho-v1-fast vs deepsimho-v1", exact, fast, DEEPSIMHO_V1.stable_threshold_m)
    agreement("deepsimho-v1-warp vs deepsimho-v1-fast", fast, warp, DEEPSIMHO_V1.stable_threshold_m)
    for kind in dict.fromkeys(kinds):
        rows = [i for i in range(n) if kinds[i] == kind and warp[i].status == exact[i].status == "ok"]
        side = np.mean([(warp[i].displacement_m < 0.01) == (exact[i].displacement_m < 0.01) for i in rows])
        d = [abs(warp[i].displacement_m - exact[i].displacement_m) for i in rows]
        print(f"  {kind:<10} {len(rows):>4} rows: same side {100 * side:5.1f}%, "
              f"|dSD| median {1e3 * np.median(d):.3f} mm")
    thr = DEEPSIMHO_V1.stable_threshold_m
    flips = [i for i in range(n) if warp[i].status == exact[i].status == "ok"
             and (warp[i].displacement_m < thr) != (exact[i].displacement_m < thr)]
    for i in flips:
        print(f"  row {i} ({kinds[i]}): other side: SD {1e3 * warp[i].displacement_m:.3f} mm (warp), "
              f"{1e3 * exact[i].displacement_m:.3f} mm (deepsimho-v1), {1e3 * fast[i].displacement_m:.3f} mm (fast)")
    bad = [i for i in range(n) if warp[i].status != "ok"]
    for i in bad[:5]:
        print(f"  row {i} ({kinds[i]}): {warp[i].status}: {warp[i].error}")
    print(f"target: at least {100 * TARGET_SAME_SIDE:g}% same stable side: "
          f"{'met' if same >= TARGET_SAME_SIDE else 'NOT met'} ({100 * same:.1f}%)")

    print(f"\nlabels/s, medians of {args.repeats} interleaved repeats")
    batches = {k: tiled(batch, k) for k in args.scale}
    for k, b in batches.items():  # warm-up at every size: compiles nothing new, allocates, captures graphs
        if k != 1:
            ws.simulate_batch(b.jobs(DEEPSIMHO_V1_WARP))
    walls = {k: [] for k in args.scale}
    cpu_walls = []
    for _ in range(args.repeats):
        for k, b in batches.items():
            jobs = b.jobs(DEEPSIMHO_V1_WARP)
            t0 = time.perf_counter()
            ws.simulate_batch(jobs)
            walls[k].append(time.perf_counter() - t0)
        cpu_walls.append(run_ours(batch, DEEPSIMHO_V1_FAST, 1)[1])
    cpu_rate = n / float(np.median(cpu_walls))
    print(f"{'deepsimho-v1-fast, 1 CPU core':<40} {n:>6} labels  {cpu_rate:9.1f} labels/s")
    for k in args.scale:
        rate = k * n / float(np.median(walls[k]))
        print(f"{'deepsimho-v1-warp, ' + str(ws.device):<40} {k * n:>6} labels  {rate:9.1f} labels/s  "
              f"({rate / cpu_rate:.2f}x one core of the fast profile)")
    if args.nondeterministic_too:
        k = max(args.scale)
        loose = WarpSimulator(device=args.device, max_worlds=ws.max_worlds, deterministic=False)
        loose.add_object(batch.object)
        loose.add_hand_topology(batch.topology)
        jobs = batches[k].jobs(DEEPSIMHO_V1_WARP)
        loose.simulate_batch(jobs)  # compiles
        w = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            loose.simulate_batch(jobs)
            w.append(time.perf_counter() - t0)
        rate = k * n / float(np.median(w))
        print(f"{'  same, deterministic mode off':<40} {k * n:>6} labels  {rate:9.1f} labels/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
