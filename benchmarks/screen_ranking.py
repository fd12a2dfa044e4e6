"""Does the surrogate's ranking pick the candidates the search simulates? The same search three ways on the
budget curve's held-out inputs: screened by the default surrogate, screened by the same surrogate with its
predictions shuffled among the candidates of each call (a screen that ignores the ranking), and without a
screen. The search starts from the input (``--start input``), so DeepSim's descent plays no part.

    python benchmarks/screen_ranking.py [--out out/refine_budget] [--seeds 0 1 2] [--budget 16]
        [--moves object object+root] [--screen 64 256]

Per run: SR after, gained and lost against the input, and of the candidates the screen sent to be
simulated, the share the simulator found stable; paired tests (the same samples) of ranked against
shuffled. Runs are kept in ``--out``/screen_ranking.jsonl and not redone; the label cache answers what a
cut-short run simulated. Writes ``docs/screen_ranking.json``.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import refine_budget as rb  # noqa: E402
from benchmarks.refinement import experiment as rx  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.refine import SearchOptions  # noqa: E402


def shuffled(sur, seed: int = 0):
    """A copy of the surrogate whose predictions are shuffled among the candidates of each call."""
    rng, out = np.random.default_rng(seed), copy.copy(sur)

    def shuffling(fn):
        def call(*a, **k):
            sd, logit = fn(*a, **k)
            p = rng.permutation(len(sd))
            return sd[p], logit[p]
        return call

    out.predict, out.predict_rigid = shuffling(sur.predict), shuffling(sur.predict_rigid)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine_budget")
    ap.add_argument("--bank", default="out/bank")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--budget", type=int, default=16)
    ap.add_argument("--moves", nargs="+", default=["object", "object+root"])
    ap.add_argument("--screen", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--docs", default="docs")
    args = ap.parse_args(argv)
    from trainer.deepsim.surrogates import load_surrogate

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "screen_ranking.jsonl"
    runs = [json.loads(x) for x in path.read_text().splitlines()] if path.is_file() else []
    done = {(r["seed"], r["moves"], r["arm"], r["screen"]) for r in runs}
    sur = load_surrogate("default")
    with SimPool(PoolOptions(local_workers=args.local_workers, audit_fraction=0.0)) as pool:
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        hand, table, test, noise = rb.held_out(out, Path(args.bank), labels, False)
        for seed in args.seeds:
            pred = rb.predictions(hand, table, test, noise, seed)
            for moves in args.moves:
                for screen in args.screen:
                    for arm, s in (("ranked", sur), ("shuffled", shuffled(sur, seed)), ("none", None)):
                        key = (seed, moves, arm, 0 if s is None else screen)
                        if key in done:
                            continue
                        opts = SearchOptions(budget=args.budget, moves=moves, start="input",
                                             **({"screen": screen} if s is not None else {}))
                        r = rb.run_one(pred, labels, table, opts, s)
                        st = r["surrogate_stats"] or {}
                        row = {"seed": seed, "moves": moves, "arm": arm, "screen": key[3], "n": r["n"],
                               "SR_before_pct": r["SR_before_pct"], "SR_after_pct": r["SR_after_pct"],
                               "gained": r["gained"], "lost": r["lost"],
                               "simulated_stable_pct": st.get("simulated_stable_pct"), "AE_mm": st.get("AE_mm"),
                               "stable_after_flags": r["stable_after_flags"], "s_per_sample": r["s_per_sample"]}
                        runs.append(row)
                        done.add(key)
                        with path.open("a") as f:
                            f.write(json.dumps(row, default=float) + "\n")
                        rb.say(f"seed {seed} {moves} {arm:8s} screen {key[3]:3d}: SR {row['SR_before_pct']:.1f} -> "
                               f"{row['SR_after_pct']:.1f}, screened candidates simulated stable "
                               f"{row['simulated_stable_pct']}")
    write(runs, Path(args.docs))


def write(runs: list[dict], docs: Path) -> None:
    """Means over the draws per (moves, arm, screen), and ranked against shuffled, paired, pooled."""
    rows, paired = [], []
    for moves in sorted({r["moves"] for r in runs}):
        for screen in sorted({r["screen"] for r in runs if r["moves"] == moves}):
            for arm in ("ranked", "shuffled", "none"):
                sel = [r for r in runs if r["moves"] == moves and r["screen"] == screen and r["arm"] == arm]
                if not sel:
                    continue
                sr = [r["SR_after_pct"] for r in sel]
                st = [r["simulated_stable_pct"] for r in sel if r["simulated_stable_pct"] is not None]
                rows.append({"moves": moves, "arm": arm, "screen": screen, "draws": len(sel), "n": sel[0]["n"],
                             "SR_before_pct": float(np.mean([r["SR_before_pct"] for r in sel])),
                             "SR_after_pct": float(np.mean(sr)), "SR_after_sd": float(np.std(sr)),
                             "simulated_stable_pct": float(np.mean(st)) if st else None})
            a = {r["seed"]: r for r in runs if r["moves"] == moves and r["screen"] == screen and r["arm"] == "ranked"}
            b = {r["seed"]: r for r in runs if r["moves"] == moves and r["screen"] == screen and r["arm"] == "shuffled"}
            seeds = sorted(set(a) & set(b))
            if seeds and screen:
                fa = np.concatenate([np.array(list(a[s]["stable_after_flags"])) == "1" for s in seeds])
                fb = np.concatenate([np.array(list(b[s]["stable_after_flags"])) == "1" for s in seeds])
                t = rx.mcnemar(fb, fa)
                paired.append({"moves": moves, "screen": screen, "draws": len(seeds), "n": int(len(fa)),
                               "ranked_SR_pct": 100 * float(fa.mean()), "shuffled_SR_pct": 100 * float(fb.mean()),
                               "ranked_only_stable": t["gained"], "shuffled_only_stable": t["lost"],
                               "p_value": t["p_value"]})
    (docs / "screen_ranking.json").write_text(json.dumps({"rows": rows, "ranked_vs_shuffled": paired}, indent=1))
    for r in rows:
        print(f"{r['moves']:12s} {r['arm']:8s} screen {r['screen']:3d}: SR {r['SR_before_pct']:.1f} -> "
              f"{r['SR_after_pct']:.1f} (sd {r['SR_after_sd']:.1f} over {r['draws']}), screened simulated stable "
              f"{r['simulated_stable_pct']}")
    for p in paired:
        print(f"{p['moves']:12s} screen {p['screen']:3d}: ranked {p['ranked_SR_pct']:.1f} vs shuffled "
              f"{p['shuffled_SR_pct']:.1f} (n {p['n']}: {p['ranked_only_stable']} / {p['shuffled_only_stable']}, "
              f"p {p['p_value']:.3g})")


if __name__ == "__main__":
    main()
