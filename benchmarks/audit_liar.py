"""One lying worker among three, tried from outside as a user would: does any wrong label leave the service?

    python benchmarks/audit_liar.py [--rows 720] [--audit-fraction 0.3] [--runs 4] [--wrong-rate 1]
        [--out out/audit_liar]

A router (``simworker router``), two honest ``simworker serve`` workers and one that runs the real service
but answers every ok job on the other stable side (tests/wrong_worker.py --invert), real processes on
127.0.0.1. Each run, on a fresh namespace:

1. ``LabelService(connect=..., label_cache=..., audit_fraction=F)`` labels ``--rows`` configurations inside
   a ``with`` block, as the README's example does, then ``service.settle(labels)``;
2. ``trainer label --label-cache`` labels another set; 3. a second ``trainer label`` on the same label cache
   file labels a third set (does it trust the liar with anything?); 4. ``trainer label`` at the default
   audit fraction (1%) with no label cache.

Every label is compared with ``simulate_configs`` offline (the same simulator in this process). Prints one
line per run and a summary, and writes ``OUT/audit_liar.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the lying worker and the fast workload live with the tests

from protocol import DEEPSIMHO_V1, Keys  # noqa: E402
from simworker.batch import simulate_configs  # noqa: E402
from simworker.configs import save_configs  # noqa: E402
from simworker.transport import free_loopback_endpoint, open_session  # noqa: E402
from trainer.labels.audit import DEFAULT_FRACTION  # noqa: E402
from trainer.labels.cache import LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.labels.service import LabelService  # noqa: E402
from zenoh_helpers import RouterProcess, WorkerProcess, cube_workload, unique_namespace  # noqa: E402

LIAR = (str(ROOT / "tests" / "wrong_worker.py"), "--invert")


def offline(batch) -> np.ndarray:
    return np.array([bool(r.stable) for r in simulate_configs(batch, DEEPSIMHO_V1)])


def jobs_of_worker(session, namespace: str, wid: str) -> int:
    for reply in session.get(Keys(namespace).worker_stats(wid), timeout=10.0):
        if reply.ok is not None:
            return int(json.loads(reply.ok.payload.to_bytes())["jobs"])
    return -1


def label_cmd(ep, ns, configs: Path, out: Path, fraction: float, *extra) -> tuple[int, float, str]:
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "trainer", "label", str(configs), "--out", str(out), "--connect", ep,
                        "--namespace", ns, "--audit-fraction", str(fraction), *extra],
                       capture_output=True, text=True, timeout=900)
    return p.returncode, time.perf_counter() - t0, p.stderr


def same_side_pct(path: Path, truth: np.ndarray) -> float:
    with np.load(path) as d:
        return 100.0 * float(((d["stable"] == truth) & (d["status"] == "ok")).mean())


def one_run(k: int, args, work: Path) -> dict:
    ep, ns = free_loopback_endpoint(), unique_namespace()
    router = RouterProcess(ep, work)
    procs = [WorkerProcess(ep, ns, work, procs=2)]
    out: dict = {"run": k}
    session = None
    try:
        with SimPool(PoolOptions(namespace=ns, connect=[ep], audit_fraction=0.0)) as probe:
            probe.wait_for_workers(2, 120)
            honest = set(probe.workers)
            procs.append(WorkerProcess(ep, ns, work, program=LIAR + (("--rate", str(args.wrong_rate))
                                                                     if args.wrong_rate < 1 else ())))
            probe.wait_for_workers(3, 120)
            (liar,) = set(probe.workers) - honest
        session = open_session("client", [ep], ())
        sets = {name: cube_workload(args.rows, seed=100 * k + s) for s, name in enumerate(("api", "label", "again",
                                                                                          "default"))}
        truth = {name: offline(b) for name, b in sets.items()}

        # 1. the Python API, as the README's example
        cache = work / f"api-{k}.sqlite"
        b = sets["api"]
        t0 = time.perf_counter()
        with LabelService(connect=[ep], namespace=ns, label_cache=cache, audit_fraction=args.audit_fraction) as s:
            labels = s.label(b.hand_verts, b.topology.faces, b.topology.parts, b.object.verts, b.object.faces,
                             b.obj_rot, b.obj_trans)
            returned_s = time.perf_counter() - t0
            settled = s.settle(labels)
            audit = s.pool.stats()["audit"]
        closed_s = time.perf_counter() - t0
        c = LabelCache(cache)
        rows = c.get_many([b.job(i, DEEPSIMHO_V1) for i in range(len(b))])
        c.close()
        w = audit["workers"].get(liar, {})
        out["api"] = {
            "returned_same_side_pct": 100.0 * float((labels.stable == truth["api"]).mean()),
            "settled_same_side_pct": 100.0 * float((settled.stable == truth["api"]).mean()),
            "cache_same_side_pct": 100.0 * float(np.mean([r is not None and bool(r.stable) == t
                                                          for r, t in zip(rows, truth["api"])])),
            "relabelled_at_return": int(len(labels.relabelled)), "relabelled_by_settle": int(len(settled.relabelled)),
            "unrepaired": int(len(settled.unrepaired)), "lost": int(sum(r is None for r in rows)),
            "liar_quarantined": bool(w.get("quarantined")), "liar_audits_when_quarantined": w.get("quarantined_after"),
            "returned_s": round(returned_s, 2), "closed_s": round(closed_s, 2), "audit_cost_pct": audit["cost_pct"],
        }
        # 2.-4. trainer label
        for name in sets:
            if name != "api":
                save_configs(work / f"{name}-{k}.npz", sets[name])
        cache2 = work / f"label-{k}.sqlite"
        code, secs, err = label_cmd(ep, ns, work / f"label-{k}.npz", work / f"label-{k}-out.npz", args.audit_fraction,
                                    "--label-cache", str(cache2), "--quiet")
        out["label"] = {"exit": code, "s": round(secs, 2),
                        "same_side_pct": same_side_pct(work / f"label-{k}-out.npz", truth["label"]),
                        "liar_kept_in_cache": [r["worker_id"] for r in LabelCache(cache2).quarantine_records()] == [liar]}
        before = jobs_of_worker(session, ns, liar)
        code, secs, err = label_cmd(ep, ns, work / f"again-{k}.npz", work / f"again-{k}-out.npz", args.audit_fraction,
                                    "--label-cache", str(cache2), "--quiet")
        out["second_client"] = {"exit": code, "s": round(secs, 2),
                                "same_side_pct": same_side_pct(work / f"again-{k}-out.npz", truth["again"]),
                                "liar_jobs_in_it": jobs_of_worker(session, ns, liar) - before}
        code, secs, err = label_cmd(ep, ns, work / f"default-{k}.npz", work / f"default-{k}-out.npz", DEFAULT_FRACTION,
                                    "--quiet")
        out["default_fraction"] = {"exit": code, "s": round(secs, 2),
                                   "same_side_pct": same_side_pct(work / f"default-{k}-out.npz", truth["default"])}
    finally:
        if session is not None:
            session.close()
        for p in procs:
            p.stop()
        router.stop()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=720)
    ap.add_argument("--audit-fraction", type=float, default=0.3)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--wrong-rate", type=float, default=1.0,
                    help="the share of the liar's answers that are wrong, at random (1: every one)")
    ap.add_argument("--out", type=Path, default=Path("out/audit_liar"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.runs):
            r = one_run(k, args, Path(tmp))
            runs.append(r)
            a = r["api"]
            print(f"run {k}: API returned {a['returned_same_side_pct']:.1f}% on offline's side "
                  f"({a['relabelled_at_return']} rows replaced before they were returned), settled "
                  f"{a['settled_same_side_pct']:.1f}%, cache {a['cache_same_side_pct']:.1f}%, lost {a['lost']}; liar "
                  f"quarantined after {a['liar_audits_when_quarantined']} audits; {a['returned_s']} s to the labels, "
                  f"{a['closed_s']} s closed; audit cost {a['audit_cost_pct']:.1f}% | trainer label "
                  f"{r['label']['same_side_pct']:.1f}% (exit {r['label']['exit']}), second run "
                  f"{r['second_client']['same_side_pct']:.1f}% with {r['second_client']['liar_jobs_in_it']} jobs to the "
                  f"liar | at the default {100 * DEFAULT_FRACTION:g}%: {r['default_fraction']['same_side_pct']:.1f}%",
                  flush=True)
    name = "audit_liar.json" if args.wrong_rate >= 1 else f"audit_liar-rate{args.wrong_rate:g}.json"
    (args.out / name).write_text(json.dumps({"rows": args.rows, "audit_fraction": args.audit_fraction,
                                             "wrong_rate": args.wrong_rate, "runs": runs}, indent=1))
    print(f"wrote {args.out / name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
