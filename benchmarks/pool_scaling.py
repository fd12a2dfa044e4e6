"""Throughput of the Zenoh pool against offline simulation, with the same workload and process counts.

    python benchmarks/pool_scaling.py [--num 400] [--seed 0] [--repeats 3]

For N = 1 and 2 processes it measures, interleaved over ``--repeats`` rounds (medians reported):

- offline: ``simworker simulate --procs N`` (``simulate_configs``: forked workers, results in order)
- pool: ``trainer label --local-workers N`` (``SimPool``: N ``simworker serve`` processes connected to
  this process's session over loopback TCP). Throughput counts from submitting the jobs to the last
  result, once the workers have announced themselves (a service starts once, then labels for hours);
  the start-up time of the workers is printed separately.

and the transport time per label: serialising the jobs, sending them, receiving and decoding the
results, i.e. a batch's round trip minus the time the worker held it, against the simulation time.
Both CLIs are also run end to end once, and their RESULTS files compared byte for byte.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from examples.make_example import make_configs  # noqa: E402
from protocol import DEEPSIMHO_V1  # noqa: E402
from simworker.batch import make_simulator  # noqa: E402
from simworker.configs import save_configs  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402


def run_offline(cfg: Path, out: Path, procs: int) -> float:
    """`simworker simulate --procs N` in its own process (a process that has opened Zenoh sessions
    must not fork its workers); returns the simulation wall time the command reports."""
    p = subprocess.run([sys.executable, "-m", "simworker", "simulate", str(cfg), "--out", str(out), "--procs",
                        str(procs)], check=True, capture_output=True, text=True)
    return float(re.search(r"configurations in ([0-9.]+) s", p.stdout).group(1))


def run_pool(batch, procs: int) -> tuple[float, float, float, float]:
    """(steady-state wall, start-up wall, transport s per label, simulation s per label)."""
    t0 = time.perf_counter()
    with SimPool(PoolOptions(local_workers=procs)) as pool:
        pool.add_assets(batch.topology, batch.object)
        pool.wait_for_workers(procs, 120)
        startup = time.perf_counter() - t0
        t1 = time.perf_counter()
        pool.map(batch.jobs(DEEPSIMHO_V1))
        wall = time.perf_counter() - t1
        timings = list(pool.batch_timings)
    n = sum(b.n_jobs for b in timings)
    return wall, startup, sum(b.transport_s for b in timings) / n, sum(b.sim_s for b in timings) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    batch, _ = make_configs(args.num, args.seed, 0.03)
    make_simulator(batch, None).prepared_object(DEEPSIMHO_V1, batch.object.hash)  # warm the decomposition cache
    print(f"workload: {len(batch)} configurations of the example (mug, 16-part hand), profile {DEEPSIMHO_V1.name}")

    tmp = tempfile.TemporaryDirectory()
    cfg = Path(tmp.name) / "configs.npz"
    save_configs(cfg, batch)
    rows = {}
    for procs in (1, 2):
        off, pool, start, transport, sim = [], [], [], [], []
        for _ in range(args.repeats):
            off.append(run_offline(cfg, Path(tmp.name) / "offline.npz", procs))
            w, s, t, m = run_pool(batch, procs)
            pool.append(w)
            start.append(s)
            transport.append(t)
            sim.append(m)
        rows[procs] = dict(off=len(batch) / np.median(off), pool=len(batch) / np.median(pool),
                           start=np.median(start), transport=np.median(transport), sim=np.median(sim))

    print(f"\nmedians over {args.repeats} interleaved repeats")
    print(f"{'procs':>5} {'offline labels/s':>17} {'pool labels/s':>14} {'pool/offline':>13} "
          f"{'transport ms/label':>19} {'sim ms/label':>13} {'transport/sim':>14} {'worker start s':>15}")
    for procs, r in rows.items():
        print(f"{procs:>5} {r['off']:>17.1f} {r['pool']:>14.1f} {r['pool'] / r['off']:>13.3f} "
              f"{1e3 * r['transport']:>19.3f} {1e3 * r['sim']:>13.2f} {100 * r['transport'] / r['sim']:>13.2f}% "
              f"{r['start']:>15.2f}")
    print("targets: pool/offline >= 0.95, transport/sim < 2%")

    # End to end, as a user runs the two commands, and the same bytes out.
    with tmp as d:
        for procs in (1, 2):
            outs = {}
            for name, cmd in [("simworker simulate", ["simworker", "simulate", str(cfg), "--procs", str(procs)]),
                              ("trainer label", ["trainer", "label", str(cfg), "--local-workers", str(procs)])]:
                out = Path(d) / f"{name.split()[0]}-{procs}.npz"
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", *cmd, "--out", str(out), "--quiet"], check=True)
                outs[name] = (time.perf_counter() - t0, hashlib.sha256(out.read_bytes()).hexdigest())
            same = len({h for _, h in outs.values()}) == 1
            print(f"end to end, {procs} proc(s): " + ", ".join(f"{k} {v[0]:.1f} s" for k, v in outs.items())
                  + f"; RESULTS identical: {same}")


if __name__ == "__main__":
    main()
