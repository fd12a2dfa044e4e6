"""A pool run for N minutes as it runs for weeks: a router process, a supervisor with its workers, client
sessions that come and go (each as a ``trainer label`` run), and workers killed at random; reports the
labels, retries, errors and lost jobs, and every process's memory over time with its slope.

    python benchmarks/soak.py [--minutes 30] [--procs 2] [--batch 64] [--client-rounds 10]
        [--kill-every-s 120] [--sample-s 5] [--warm-up-s 60] [--audit-fraction 0.01] [--out out/soak]

Workload: the mug and 16-part hand of examples/make_example.py (1056 vertices, as a trainer's job),
``deepsimho-v1-fast``, every label checked against the same configuration simulated once in this process
before the run (a label that differs counts as ``wrong``). A job is ``lost`` when its future fails: the
pool is meant to retry every batch a killed worker held, so this must be 0.

Memory: VmRSS of the router, the supervisor, every worker process (by pid: a killed worker's successor is
a new process) and this client, every ``--sample-s``. The slope of each is a least-squares line through
its samples after ``--warm-up-s`` of its life, in MiB per 10,000 jobs of that process (a worker's own jobs,
from its stats; the router's, the supervisor's and the client's: all jobs). Target: under 1 MiB per 10,000
jobs for each process that lived long enough to fit (at least 5 samples after its warm-up).
Audit (trainer/labels/audit.py): every client session audits ``--audit-fraction`` of its labels, as a trainer's
pool does; the report sums their audits, agreements, disagreements, quarantines and extra simulations
(their cost in % of the labels) and gives the largest |dSD| p95 of any session. On one machine the
workers agree exactly: any disagreement or quarantine is a finding.
Writes ``soak.json`` (every sample) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "examples"))

from make_example import make_configs  # noqa: E402
from protocol import DEEPSIMHO_V1_FAST, Keys  # noqa: E402
from simworker.engine import Simulator  # noqa: E402
from simworker.transport import free_loopback_endpoint, open_session  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402

TARGET_MIB_PER_10K = 1.0


def rss_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def children(pid: int) -> list[int]:
    try:
        out = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except FileNotFoundError:
        return []
    return [int(x) for x in out]


class Sampler(threading.Thread):
    """Every ``sample_s``: each process's RSS, each worker's own job count (its stats), the pool's labels."""

    def __init__(self, ep: str, namespace: str, router: int, supervisor: int, progress, sample_s: float):
        super().__init__(daemon=True)
        self.ep, self.keys, self.router, self.supervisor = ep, Keys(namespace), router, supervisor
        self.progress, self.sample_s = progress, sample_s
        self.samples: dict[str, list[tuple[float, float, float]]] = {}  # name -> (t_s, jobs, rss_mib)
        self.stop = threading.Event()
        self.t0 = time.monotonic()

    def _add(self, name: str, jobs: float, rss: float | None) -> None:
        if rss is not None:
            self.samples.setdefault(name, []).append((time.monotonic() - self.t0, jobs, rss))

    def run(self) -> None:
        session = open_session("client", [self.ep], retry_s=30)
        try:
            while not self.stop.wait(self.sample_s):
                worker_jobs = {}
                for reply in session.get(self.keys.all_workers_stats, timeout=2.0):
                    if reply.ok is not None:
                        d = json.loads(reply.ok.payload.to_bytes())
                        worker_jobs[int(d["pid"])] = d["jobs"]
                labels = self.progress()
                self._add("router", labels, rss_mib(self.router))
                self._add("supervisor", labels, rss_mib(self.supervisor))
                self._add("client", labels, rss_mib(os.getpid()))
                for pid in children(self.supervisor):
                    if pid in worker_jobs:
                        self._add(f"worker {pid}", worker_jobs[pid], rss_mib(pid))
        finally:
            session.close()


def slope_per_10k(samples, warm_up_s: float) -> dict:
    start = samples[0][0]
    after = [s for s in samples if s[0] - start >= warm_up_s]
    row = {"samples": len(samples), "life_s": samples[-1][0] - start, "jobs": samples[-1][1] - samples[0][1],
           "rss_first_mib": samples[0][2], "rss_last_mib": samples[-1][2], "rss_max_mib": max(s[2] for s in samples)}
    jobs = np.array([s[1] for s in after], float)
    if len(after) >= 5 and jobs.max() - jobs.min() > 0:
        rss = np.array([s[2] for s in after])
        row["slope_mib_per_10k_jobs"] = float(np.polyfit(jobs, rss, 1)[0] * 1e4)
        row["jobs_fitted"] = float(jobs.max() - jobs.min())
    return row


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--procs", type=int, default=2, help="worker processes under the supervisor")
    ap.add_argument("--batch", type=int, default=64, help="jobs per pool.map call")
    ap.add_argument("--client-rounds", type=int, default=10, help="pool.map calls per client session")
    ap.add_argument("--kill-every-s", type=float, default=120.0, help="mean seconds between worker kills (0: none)")
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--warm-up-s", type=float, default=60.0, help="each process's life left out of its slope")
    ap.add_argument("--audit-fraction", type=float, default=PoolOptions.audit_fraction,
                    help="share of each session's labels simulated again on another worker")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/soak")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)

    batch, _ = make_configs(args.batch, seed=args.seed)
    jobs = batch.jobs(DEEPSIMHO_V1_FAST)
    sim = Simulator()
    sim.add_hand_topology(batch.topology)
    sim.add_object(batch.object)
    expected = [sim.simulate(j) for j in jobs]  # the labels every round must reproduce
    print(f"workload: {len(jobs)} configurations, {jobs[0].hand_verts.shape[0]}-vertex hand, {DEEPSIMHO_V1_FAST.name}",
          flush=True)

    ep, ns = free_loopback_endpoint(), f"soak-{os.getpid()}"
    logs = open(out / "processes.log", "w")
    router = subprocess.Popen([sys.executable, "-m", "simworker", "router", "--listen", ep], stdout=logs,
                              stderr=subprocess.STDOUT)
    supervisor = subprocess.Popen([sys.executable, "-m", "simworker", "serve", "--connect", ep, "--namespace", ns,
                                   "--procs", str(args.procs)], stdout=logs, stderr=subprocess.STDOUT)
    counts = {"labels": 0, "retries": 0, "errors": 0, "lost": 0, "wrong": 0, "clients": 0, "kills": 0}
    audit = {k: 0 for k in ("audited", "agreed", "disagreed", "refereed", "unresolved", "skipped", "extra_sims",
                            "relabelled")}
    audit.update(quarantined=[], dsd_p95_max_m=0.0)
    sampler = Sampler(ep, ns, router.pid, supervisor.pid, lambda: counts["labels"], args.sample_s)
    t_end = time.monotonic() + 60 * args.minutes
    next_kill = time.monotonic() + (rng.expovariate(1 / args.kill_every_s) if args.kill_every_s else float("inf"))
    sampler.start()
    try:
        while time.monotonic() < t_end:
            with SimPool(PoolOptions(connect=[ep], namespace=ns, audit_fraction=args.audit_fraction)) as pool:
                counts["clients"] += 1
                pool.add_assets(batch.topology, batch.object)
                pool.wait_for_workers(1, 120)
                for r in range(args.client_rounds):
                    if time.monotonic() >= t_end:
                        break
                    if time.monotonic() >= next_kill:
                        kids = children(supervisor.pid)
                        if kids:
                            os.kill(rng.choice(kids), signal.SIGKILL)  # the supervisor starts another
                            counts["kills"] += 1
                        next_kill = time.monotonic() + rng.expovariate(1 / args.kill_every_s)
                    for i, j in enumerate(jobs):
                        j.job_id = f"c{counts['clients']}-r{r}-{i}"
                    for fut, want in zip(pool.submit_many(jobs), expected):
                        try:
                            got = fut.result()
                        except Exception:  # noqa: BLE001 - a job the pool gave up on
                            counts["lost"] += 1
                            continue
                        if got.status != "ok":
                            counts["errors"] += 1
                        elif got.displacement_m != want.displacement_m or got.stable != want.stable:
                            counts["wrong"] += 1
                        counts["labels"] += 1
                pool.drain_audit(120)
                st = pool.stats()
                counts["retries"] += st["retries"]
                for k in audit:
                    if k != "dsd_p95_max_m":
                        audit[k] += st["audit"][k]  # counts, and the list of quarantined workers
                audit["dsd_p95_max_m"] = max(audit["dsd_p95_max_m"], st["audit"]["dsd_p95_m"] or 0.0)
            print(f"{(time.monotonic() - sampler.t0) / 60:5.1f} min: " + ", ".join(f"{k} {v}" for k, v in counts.items())
                  + "; worker RSS " + " ".join(f"{rss_mib(p) or 0:.0f}" for p in children(supervisor.pid)) + " MiB",
                  flush=True)
    finally:
        sampler.stop.set()
        sampler.join(10)
        supervisor.terminate()
        try:
            supervisor.wait(60)
        except subprocess.TimeoutExpired:
            supervisor.kill()
        router.terminate()
        router.wait(10)
        logs.close()

    wall = time.monotonic() - sampler.t0
    procs = {name: slope_per_10k(s, args.warm_up_s) for name, s in sampler.samples.items()}
    print(f"\n{wall / 60:.1f} min, {args.procs} workers: {counts['labels']} labels ({counts['labels'] / wall:.1f}/s), "
          f"{counts['retries']} retried jobs, {counts['errors']} errors, {counts['lost']} lost, {counts['wrong']} "
          f"wrong, {counts['clients']} client sessions, {counts['kills']} workers killed")
    audit["cost_pct"] = 100 * audit["extra_sims"] / max(1, counts["labels"])
    print(f"audit ({args.audit_fraction:g} of the labels): {audit['audited']} audited, {audit['agreed']} agreed, "
          f"{audit['disagreed']} disagreed ({audit['refereed']} refereed, {audit['unresolved']} unresolved), "
          f"{audit['skipped']} skipped, largest |dSD| p95 {1e3 * audit['dsd_p95_max_m']:.4f} mm, "
          f"{len(audit['quarantined'])} quarantined, {audit['extra_sims']} extra simulations "
          f"({audit['cost_pct']:.2f}% of labels)")
    print(f"{'process':<16}{'life (s)':>10}{'jobs':>9}{'RSS first':>11}{'last':>8}{'max':>8}{'MiB/10k jobs':>14}")
    fitted = []
    for name, p in procs.items():
        slope = p.get("slope_mib_per_10k_jobs")
        if slope is not None:
            fitted.append(slope)
        print(f"{name:<16}{p['life_s']:>10.0f}{p['jobs']:>9.0f}{p['rss_first_mib']:>11.1f}{p['rss_last_mib']:>8.1f}"
              f"{p['rss_max_mib']:>8.1f}{'-' if slope is None else f'{slope:+.3f}':>14}")
    ok = (bool(fitted) and max(fitted) < TARGET_MIB_PER_10K and counts["lost"] == 0 and counts["wrong"] == 0
          and not audit["quarantined"])
    print(f"target (every fitted slope < {TARGET_MIB_PER_10K} MiB per 10,000 jobs, nothing lost or wrong, no "
          f"worker quarantined): "
          f"{'met' if ok else 'NOT met'}")
    report = {"config": vars(args), "wall_s": wall, "counts": counts, "audit": audit, "processes": procs,
              "target_met": ok,
              "samples": sampler.samples}
    (out / "soak.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


if __name__ == "__main__":
    main()
