"""Refinement at scale: how many samples a second one ``trainer refine`` client refines against the
number of workers, where the client saturates, and the hours for 10^5 frames on 64 cores.

    python benchmarks/refine_scale_out.py [--out out/refine_scale_out] [--docs docs] [--instant 1 8 32 64 128]
        [--real 1 2] [--sims 16 64] [--samples 128] [--quick]

The inputs are the budget curve's (benchmarks/refine_budget.py: its held-out ground-truth-stable grasps
with the noise calibrated to the paper's error level, draw 0, the first ``--samples``), refined as the
README's lines do: the default surrogate, DeepSim's answer first, ``--moves object+root --budget 16`` and
``--moves object+root+fingers --budget 64``.

- ``instant`` workers answer every job at once (benchmarks/pool_dispatch.py's: real Zenoh sessions on
  loopback, the real worker protocol, no simulation), in 2 processes of their own on this machine: the
  client's ceiling, whatever the cluster. Their answers are all one stable result, so the search's
  bookkeeping is a real run's but its outcome is not: only the rates mean anything.
- ``real`` workers are ``simworker`` processes (local workers), up to this machine's cores, sharing them
  with the client.

Per run: ``samples_per_s`` (wall), ``client_busy_pct`` (this process's CPU seconds, every thread, over the
wall seconds times this machine's cores: 100 is a client using the whole machine), ``workers_busy_pct``
(real: the workers' own seconds simulating over the wall seconds times the workers; instant: the share of
worker-time with a batch in flight, seen from the client), and where the client's time went per sample:
DeepSim's descent and the screen (features and forward). The projection for 10^5 frames on 64 real cores
takes a real worker's rate (samples a second per worker, at 100% busy) times 64, capped by one client's
instant ceiling, and says how many clients (``--shard I/N``) would keep 64 workers busy.

Writes ``refine_scale_out.json`` (``--docs``: the entries with the named keys, and the projection) and
``refine_scale_out.png``; every run is kept in ``--out``/runs.jsonl as it ends and not redone.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from benchmarks.pool_dispatch import instant_workers  # noqa: E402
from benchmarks.refine_budget import held_out, predictions  # noqa: E402
from simworker.transport import free_loopback_endpoint  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.refine import SearchOptions, refine_predictions  # noqa: E402

KEYS = ("workers", "kind", "sims_per_sample", "samples_per_s", "client_busy_pct", "workers_busy_pct")
SETTINGS = {16: "object+root", 64: "object+root+fingers"}  # the README's two lines
FRAMES = 100_000
CLUSTER_CORES = 64


def say(m: str) -> None:
    print(m, flush=True)


def first_rows(pred: dict, n: int) -> dict:
    """The first ``n`` predictions of a PREDICTIONS dict (arrays with a row per prediction cut)."""
    total = len(pred["obj_name"])
    return {k: (v[:n] if isinstance(v, np.ndarray) and v.ndim and len(v) == total else v) for k, v in pred.items()}


class InstantMesh:
    """``n`` instant workers in 2 processes and a SimPool listening for them on loopback."""

    def __init__(self, n: int):
        self.endpoint, ns = free_loopback_endpoint(), f"scale-out-{os.getpid()}-{n}"
        ctx = multiprocessing.get_context("spawn")
        self.stop = ctx.Event()
        procs = min(2, n)
        split = [n // procs + (i < n % procs) for i in range(procs)]
        readies = [ctx.Event() for _ in split]
        self.pool = SimPool(PoolOptions(namespace=ns, listen=[self.endpoint]))
        self.procs = [ctx.Process(target=instant_workers, args=(self.endpoint, ns, k, r, self.stop))
                      for k, r in zip(split, readies)]
        for p in self.procs:
            p.start()
        for r in readies:
            r.wait(60)
        self.pool.wait_for_workers(n, 60)

    def close(self) -> None:
        self.pool.close()
        self.stop.set()
        for p in self.procs:
            p.join(30)
            if p.is_alive():
                p.kill()


def run_one(pool: SimPool, kind: str, n_workers: int, pred: dict, table, surrogate, sims: int) -> dict:
    opts = SearchOptions(budget=sims, moves=SETTINGS[sims], seed=0)
    busy0 = {w["worker_id"]: w.get("busy_s", 0.0) for w in pool.worker_stats()}
    timings0 = len(pool.batch_timings)
    t0, c0 = time.perf_counter(), time.process_time()
    res = refine_predictions(pred, pool, table, opts, surrogate=surrogate)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n, s = res.summary["n"], res.summary
    if kind == "real":
        busy = sum(w.get("busy_s", 0.0) - busy0.get(w["worker_id"], 0.0) for w in pool.worker_stats())
    else:  # instant workers take no time: their occupancy, a batch in flight, as the client saw it
        busy = sum(t.round_trip_s for t in list(pool.batch_timings)[timings0:])
    sur = s.get("surrogate") or {}
    return {"workers": n_workers, "kind": kind, "sims_per_sample": float(res.report["simulations"].mean()),
            "samples_per_s": n / wall, "client_busy_pct": 100 * cpu / (wall * os.cpu_count()),
            "workers_busy_pct": 100 * busy / (wall * n_workers),
            # beyond the named keys: where the client's time went, per sample
            "n": n, "moves": opts.moves, "budget": sims, "wall_s": wall, "client_cpu_s_per_sample": cpu / n,
            "screen_s_per_sample": sur.get("screen_s_per_sample"), "screened_per_sample": sur.get("screened_per_sample"),
            "descent_s_per_sample": s.get("descent_s_per_sample"), "cpus": os.cpu_count()}


def projection(runs: list[dict]) -> list[dict]:
    """Per simulations a sample: the hours for FRAMES frames on CLUSTER_CORES real workers and one
    client (or enough clients), from the measured rates."""
    out = []
    for sims in sorted({r["budget"] for r in runs}):
        real = [r for r in runs if r["kind"] == "real" and r["budget"] == sims and r["workers_busy_pct"] > 0]
        inst = [r for r in runs if r["kind"] == "instant" and r["budget"] == sims]
        if not real or not inst:
            continue
        # a worker's capacity: samples a second it would carry at 100% busy (from the run that kept its
        # workers busiest: the fewest sharing the client's cores)
        best = max(real, key=lambda r: r["workers_busy_pct"])
        per_worker = best["samples_per_s"] / (best["workers"] * best["workers_busy_pct"] / 100)
        ceiling = max(r["samples_per_s"] for r in inst)
        cluster = per_worker * CLUSTER_CORES
        one_client = min(cluster, ceiling)
        out.append({"sims_per_sample_budget": sims, "real_worker_samples_per_s": per_worker,
                    "client_ceiling_samples_per_s": ceiling, "cluster_samples_per_s": cluster,
                    "hours_one_client": FRAMES / one_client / 3600, "hours_enough_clients": FRAMES / cluster / 3600,
                    "clients_to_keep_workers_busy": math.ceil(cluster / ceiling), "frames": FRAMES,
                    "cores": CLUSTER_CORES})
    return out


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for sims, colour in zip(sorted({r["budget"] for r in runs}), ("tab:blue", "tab:orange")):
        for kind, style in (("instant", "o-"), ("real", "s--")):
            rs = sorted((r for r in runs if r["budget"] == sims and r["kind"] == kind), key=lambda r: r["workers"])
            if rs:
                ax.plot([r["workers"] for r in rs], [r["samples_per_s"] for r in rs], style, color=colour,
                        label=f"{sims} sims/sample, {kind} workers")
    ax.set(xscale="log", yscale="log", xlabel="workers", ylabel="refined samples per second (one client)",
           title=f"trainer refine, one client on {os.cpu_count()} cores")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine_scale_out")
    ap.add_argument("--bank", default="out/bank")
    ap.add_argument("--inputs", default="out/refine_budget", help="the budget curve's --out (its grasps and noise)")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--instant", type=int, nargs="*", default=[1, 8, 32, 64, 128])
    ap.add_argument("--real", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--sims", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--quick", action="store_true", help="a tiny run (the test suite's)")
    args = ap.parse_args(argv)
    if args.quick:
        args.instant, args.real, args.sims, args.samples = [4], [1], [16], 4
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs_path = out / "runs.jsonl"
    runs = [json.loads(line) for line in runs_path.read_text().splitlines()] if runs_path.is_file() else []
    done = {(r["kind"], r["workers"], r["budget"], r["n"]) for r in runs}
    from trainer.deepsim.surrogates import load_surrogate

    surrogate = load_surrogate("default")
    inputs = Path(args.inputs) if not args.quick else out
    todo = [("real", k, s) for k in args.real for s in args.sims] + [("instant", k, s) for k in args.instant for s in args.sims]
    pred = table = None
    for kind, k, sims in todo:
        if (kind, k, sims, args.samples) in done:
            continue
        mesh = InstantMesh(k) if kind == "instant" else None
        pool = mesh.pool if mesh else SimPool(PoolOptions(local_workers=k))
        try:
            if kind == "real":
                pool.wait_for_workers(k, 60)
            if pred is None:  # the held-out inputs (made with real workers where the budget curve has none)
                maker = pool if kind == "real" else SimPool(PoolOptions(local_workers=1))
                hand, table, test, noise = held_out(inputs, Path(args.bank), maker, args.quick)
                if maker is not pool:
                    maker.close()
                pred = first_rows(predictions(hand, table, test, noise, 0), args.samples)
            r = run_one(pool, kind, k, pred, table, surrogate, sims)
        finally:
            (mesh.close() if mesh else pool.close())
        runs.append(r)
        with open(runs_path, "a") as f:
            f.write(json.dumps(r) + "\n")
        say(f"{kind:>7} {k:>4} workers, {sims:>3} sims ({r['moves']}): {r['samples_per_s']:6.1f} samples/s, client "
            f"{r['client_busy_pct']:4.0f}% busy ({r['client_cpu_s_per_sample'] * 1e3:.0f} CPU-ms/sample: descent "
            f"{(r['descent_s_per_sample'] or 0) * 1e3:.0f} ms, screen {(r['screen_s_per_sample'] or 0) * 1e3:.0f} ms), "
            f"workers {r['workers_busy_pct']:4.0f}% busy")
    proj = projection(runs)
    for p in proj:
        say(f"{FRAMES} frames at {p['sims_per_sample_budget']} sims on {CLUSTER_CORES} real cores: "
            f"{p['hours_one_client']:.2f} h with one client (ceiling {p['client_ceiling_samples_per_s']:.1f} samples/s), "
            f"{p['hours_enough_clients']:.2f} h with {p['clients_to_keep_workers_busy']} clients "
            f"({p['real_worker_samples_per_s']:.2f} samples/s per worker)")
    report = {"entries": [{k: r[k] for k in KEYS} for r in runs], "projection": proj, "runs": runs}
    (out / "refine_scale_out.json").write_text(json.dumps(report, indent=1))
    plot(runs, out / "refine_scale_out.png")
    if args.docs:
        docs = Path(args.docs)
        (docs / "refine_scale_out.json").write_text(json.dumps(report, indent=1))
        plot(runs, docs / "refine_scale_out.png")
    return report


if __name__ == "__main__":
    main()
