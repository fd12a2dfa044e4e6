"""Our cross-entropy search against pycma's CMA-ES on the same inputs and budgets: is a maintained library
the better search to build on?

    pip install cma   # not a dependency of the project
    python benchmarks/refine_cma.py [--out out/refine_budget] [--bank out/bank] [--n 116] [--budgets 32 64 128]

On the first ``--n`` held-out noisy inputs of benchmarks/refine_budget.py's first draw (object moves, no
surrogate): ``trainer refine``'s search, and CMA-ES (one ``cma.CMAEvolutionStrategy`` per input, its
default population for 6 dimensions, the search's first-round spread as its per-coordinate sigma, started
at the input) spending the same driving simulations, the best candidate seen sent to the same finalists'
scoring (the input and the 4 best, deepsimho-v1). Same proximity cost, same profiles, same label cache.
Prints SR after per method and budget, gained and lost, and writes ``refine_cma.json`` to ``--out`` (and
``--docs``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from refine_budget import held_out, predictions, say  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.evaluation.predictions import topology  # noqa: E402
from trainer.labels.jobs import stable_flags  # noqa: E402
from trainer.refine import SearchOptions, refine_predictions  # noqa: E402
from trainer.refine import search as rs  # noqa: E402


def cma_search(sim: rs.Simulator, rows_idx: np.ndarray, opts: SearchOptions) -> dict:
    """CMA-ES per row under the driving profile, ``opts.drive`` simulations each; the same return as
    ``rs.cem`` (the best moves and the finalists)."""
    import cma

    drive, lay, n = get_profile(opts.profile), opts.layout, len(rows_idx)
    es = [cma.CMAEvolutionStrategy(np.zeros(opts.dims), 1.0, {"CMA_stds": opts.sigma0(), "seed": int(r) + 1,
                                                              "verbose": -9}) for r in rows_idx]
    seen_d, seen_c, seen_s = [[] for _ in range(n)], [[] for _ in range(n)], [[] for _ in range(n)]
    left = opts.drive
    while left > 0:
        asks = [e.ask() for e in es]
        k = min(len(asks[0]), left)
        cand = np.array([a[:k] for a in asks])  # (n, k, dims)
        flat = np.repeat(rows_idx, k)
        mv = sim.rows.move(flat, cand.reshape(n * k, -1), lay)
        res = sim.run_moved(flat, mv, drive, f"cma{opts.seed}-{left}")
        cost = (rs.sd_cm(res, drive) + rs.proximity_cm(cand.reshape(n * k, -1), opts)).reshape(n, k)
        stable = stable_flags(res).reshape(n, k)
        for i, e in enumerate(es):
            if k == len(asks[i]):
                e.tell(list(cand[i]), list(cost[i]))
            seen_d[i] += list(cand[i])
            seen_c[i] += list(cost[i])
            seen_s[i] += list(stable[i])
        left -= k
    d, c, s = np.array(seen_d), np.array(seen_c), np.array(seen_s)
    top = np.argsort(c, 1, kind="stable")[:, :opts.n_finalists]
    best = c.argmin(1)
    return {"d": d[np.arange(n), best], "drive_stable": s[np.arange(n), best],
            "top_d": np.take_along_axis(d, top[..., None], 1), "top_stable": np.take_along_axis(s, top, 1)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine_budget")
    ap.add_argument("--bank", default="out/bank")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--n", type=int, default=116)
    ap.add_argument("--budgets", type=int, nargs="+", default=[32, 64, 128])
    ap.add_argument("--local-workers", type=int, default=2)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.wait_for_workers(args.local_workers, 60)
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        hand, table, test, noise = held_out(out, Path(args.bank), labels, False)
        pred = predictions(hand, table, test, noise, 0)
        pred = {k: (v[:args.n] if isinstance(v, np.ndarray) and v.ndim and len(v) == len(pred["obj_name"]) else v)
                for k, v in pred.items()}
        topo = topology(pred)
        labels.add_assets(topo, *table.assets())
        for budget in args.budgets:
            opts = SearchOptions(budget=budget, seed=0)
            for method in ("cem", "cma"):
                cem = rs.cem
                if method == "cma":
                    rs.cem = lambda sim, idx, o, screen=None, **kw: cma_search(sim, idx, o)  # noqa: E731
                try:
                    res = refine_predictions(pred, labels, table, opts)
                finally:
                    rs.cem = cem
                s = res.summary
                rows.append({"method": method, "budget": budget, "n": s["n"], "SR_before_pct": s["SR_before_pct"],
                             "SR_after_pct": s["SR_after_pct"], "gained": s["gained"], "lost": s["lost"],
                             "s_per_sample": s["s_per_sample"]})
                say(f"  {method} at {budget} sims: SR {s['SR_before_pct']:.1f} -> {s['SR_after_pct']:.1f}% "
                    f"({s['gained']} gained, {s['lost']} lost), {s['s_per_sample']:.3f} s per sample")
    for d in [out] + ([Path(args.docs)] if args.docs else []):
        (d / "refine_cma.json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
