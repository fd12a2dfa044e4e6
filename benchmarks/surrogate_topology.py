"""One surrogate for every hand with MANO's joints: the default surrogate on the procedural hand it was
trained on and on a remeshed procedural hand (trainer/hand/remesh.py: four times the vertices, another
face list and vertex order, the skinning weights carried over), read through the template's points found
on it (trainer/deepsim/hand_points.py).

    python benchmarks/surrogate_topology.py [--out out/surrogate_topology] [--seeds 0 1 2] [--docs docs]

1. The refinement benchmark's held-out inputs (benchmarks/refine_budget.py: 348 ground-truth-stable
   grasps, the calibrated noise, one draw per seed), posed on each hand by the same articulation.
2. Per hand: every input simulated under ``deepsimho-v1-fast`` (the surrogate's profile), and the
   surrogate's per-sample AE and ROC AUC (the SD head's) against those labels, beside one constant (the
   labels' median of the other draws) on the same inputs.
3. Per hand and draw: ``trainer refine``'s search at 16 simulations with the default surrogate (object
   moves, the defaults otherwise): SR before and after, scored by ``deepsimho-v1``.

Resumable: every finished run is kept in ``--out``/runs.jsonl and the label cache answers what was
simulated. Writes ``surrogate_topology.json`` (one entry per hand: ``hand``, ``n_verts``, ``AE_mm``,
``AUC``, ``SR_gain_16``, with the rest beside).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from benchmarks import refine_budget as rb  # noqa: E402
from protocol import get_profile  # noqa: E402
from trainer.deepsim.fit import constant_scores, scores  # noqa: E402
from trainer.deepsim.surrogates import load_surrogate  # noqa: E402
from trainer.hand.remesh import remeshed_hand  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.jobs import capped_sd_m, jobs_of  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.evaluation.predictions import topology  # noqa: E402
from trainer.refine import SearchOptions, refine_predictions  # noqa: E402
from trainer.refine.run import wrist_of  # noqa: E402

PROFILE = "deepsimho-v1-fast"
BUDGET = 16


def say(m: str) -> None:
    print(m, flush=True)


def on_hand(pred: dict, hand) -> dict:
    """The same predictions posed on ``hand`` (the articulation of the file through another mesh)."""
    n = len(pred["obj_name"])
    with torch.no_grad():
        out = hand(torch.as_tensor(pred["hand_pose"], dtype=torch.float32).reshape(n, 48),
                   torch.as_tensor(pred["hand_betas"], dtype=torch.float32),
                   torch.as_tensor(pred["hand_trans"], dtype=torch.float32))
    topo = hand.topology()
    keep = {k: pred[k] for k in ("obj_name", "obj_rot", "obj_trans", "gt_joints3d", "gt_obj_rot", "gt_obj_trans")}
    return {**keep, "hand_verts": out.verts.double().numpy(), "joints3d": out.joints.double().numpy(),
            "hand_faces": topo.faces, "hand_parts": topo.parts, "hand_rest_verts": topo.rest_verts}


def labels_of(labels, pred: dict, table, seed: int) -> np.ndarray:
    """(N,) the fast profile's SD (m, capped) of every input as it is."""
    topo = topology(pred)
    labels.add_assets(topo, *table.assets())
    prof = get_profile(PROFILE)
    models = [table.model_of(n) for n in pred["obj_name"]]
    jobs = jobs_of([f"topo{seed}-{i}" for i in range(len(models))], pred["hand_verts"], topo,
                   [m.hash for m in models], pred["obj_rot"], pred["obj_trans"], prof)
    return capped_sd_m([f.result() for f in labels.submit_many(jobs)], prof)


def predicted(sur, pred: dict, table) -> np.ndarray:
    topo = topology(pred)
    feats = sur.features(table, topo)
    idx = np.array([table.index[str(n)] for n in pred["obj_name"]])
    root = pred["joints3d"][:, 0] if "joints3d" in pred else wrist_of(pred["hand_verts"], topo, None, sur)
    sd, _ = sur.predict(feats, pred["hand_verts"], root, pred["obj_rot"], pred["obj_trans"], idx)
    return sd


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/surrogate_topology")
    ap.add_argument("--bank", default="out/bank")
    ap.add_argument("--budget-out", default="out/refine_budget", help="refine_budget's folder (its grasps, noise)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--docs", default=None)
    ap.add_argument("--quick", action="store_true", help="a tiny run (the test suite's)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs_path = out / "runs.jsonl"
    runs = [json.loads(line) for line in runs_path.read_text().splitlines()] if runs_path.is_file() else []
    done = {(r["hand"], r["seed"], r["what"]) for r in runs}
    sur = load_surrogate("default")
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.wait_for_workers(args.local_workers, 60)
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        native, table, test, noise = rb.held_out(Path(args.budget_out), Path(args.bank), labels, args.quick)
        hands = {"procedural": native, "procedural, remeshed": remeshed_hand(native)}
        for seed in args.seeds:
            base = rb.predictions(native, table, test, noise, seed)
            if args.quick:
                base = {k: (v[:6] if isinstance(v, np.ndarray) and v.ndim and len(v) == len(base["obj_name"]) else v)
                        for k, v in base.items()}
            for name, hand in hands.items():
                pred = on_hand(base, hand)
                if (name, seed, "labels") not in done:
                    t0 = time.perf_counter()
                    sd = labels_of(labels, pred, table, seed)
                    p = predicted(sur, pred, table)
                    r = {"hand": name, "seed": seed, "what": "labels", "n_verts": hand.n_verts, "sd_m": sd.tolist(),
                         "pred_m": p.tolist(), "s": time.perf_counter() - t0}
                    _keep(runs, runs_path, r)
                    say(f"{name} draw {seed}: {len(sd)} labels, AE {1e3 * np.abs(p - np.minimum(sd, 0.2)).mean():.2f} mm")
                if (name, seed, "search") not in done:
                    res = refine_predictions(pred, labels, table, SearchOptions(budget=BUDGET, profile=PROFILE, seed=seed),
                                             surrogate=sur)
                    s = res.summary
                    r = {"hand": name, "seed": seed, "what": "search", "n_verts": hand.n_verts, "n": s["n"],
                         "SR_before_pct": s["SR_before_pct"], "SR_after_pct": s["SR_after_pct"], "gained": s["gained"],
                         "lost": s["lost"], "surrogate": s["surrogate"]}
                    _keep(runs, runs_path, r)
                    say(f"{name} draw {seed}: SR {r['SR_before_pct']:.1f} -> {r['SR_after_pct']:.1f}% at {BUDGET} "
                        f"simulations ({r['gained']} gained, {r['lost']} lost)")
    report(runs, [out] + ([Path(args.docs)] if args.docs else []))


def _keep(runs: list, path: Path, r: dict) -> None:
    runs.append(r)
    with open(path, "a") as f:
        f.write(json.dumps(r) + "\n")


def report(runs: list[dict], dirs: list[Path]) -> None:
    entries = []
    thr = get_profile(PROFILE).stable_threshold_m
    for name in dict.fromkeys(r["hand"] for r in runs):
        lab = [r for r in runs if r["hand"] == name and r["what"] == "labels"]
        srch = [r for r in runs if r["hand"] == name and r["what"] == "search"]
        sd = np.concatenate([r["sd_m"] for r in lab])
        p = np.concatenate([r["pred_m"] for r in lab])
        sc = scores(p, sd, thr)
        # the constant: each draw's inputs scored by the median label of the other draws (of its own, with one)
        const = [constant_scores(np.concatenate([o["sd_m"] for o in lab if o is not r] or [r["sd_m"]]),
                                 np.asarray(r["sd_m"]))["AE_mm"] for r in lab]
        gains = [r["SR_after_pct"] - r["SR_before_pct"] for r in srch]
        entries.append({"hand": name, "n_verts": lab[0]["n_verts"], "AE_mm": sc["AE_mm"], "AUC": sc["auc"],
                        "SR_gain_16": float(np.mean(gains)) if gains else None,
                        "n": sc["n"], "draws": len(lab), "constant_AE_mm": float(np.mean(const)),
                        "balanced_acc_pct": sc["balanced_acc_pct"], "stable_pct": sc["stable_pct"],
                        "SR_before_pct": float(np.mean([r["SR_before_pct"] for r in srch])) if srch else None,
                        "SR_after_pct": float(np.mean([r["SR_after_pct"] for r in srch])) if srch else None,
                        "SR_gain_16_by_draw": gains, "gained": sum(r["gained"] for r in srch),
                        "lost": sum(r["lost"] for r in srch)})
    for e in entries:
        say(f"{e['hand']:<22} {e['n_verts']:>5} vertices: AE {e['AE_mm']:.2f} mm (constant {e['constant_AE_mm']:.2f}), "
            f"AUC {e['AUC']:.3f}, gain at {BUDGET} simulations {e['SR_gain_16'] if e['SR_gain_16'] is None else round(e['SR_gain_16'], 1)} "
            f"points (n = {e['n']})")
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        (d / "surrogate_topology.json").write_text(json.dumps(entries, indent=1) + "\n")


if __name__ == "__main__":
    main()
