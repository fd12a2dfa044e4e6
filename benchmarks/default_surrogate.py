"""The surrogate that ships (trainer/deepsim/surrogates/default.pt): fitted on a label bank, scored on held-out
grasps beside a constant and the jitter floor, written with its card.

    python benchmarks/deepsim_learning.py --out out/bank --stage data --grasps 2000   # the bank (resumable)
    python benchmarks/default_surrogate.py --bank out/bank [--steps 4000] [--out trainer/deepsim/surrogates]

1. The bank's rows (``--bank``: the data stage's folder: chunks, held-out inputs, the floor) and their
   near-field features (cached in ``--bank``/features, as deepsim_learning.py's fit stage caches them).
2. The near-field PointNet (trainer/deepsim/nearfield.py, ``point``) fitted for ``--steps`` Adam steps, the
   weights kept at the best validation AE (200 grasps of another seed, 5 noise draws each).
3. Scored on the held-out inputs (the refinement benchmark's 348 ground-truth-stable grasps x 4 noise
   draws): per-sample AE, aggregate AE, balanced accuracy and ROC AUC of both heads, beside one constant
   (the bank's median) and the floor (|SD - median of 8 jitters|), and against deepsimho-v1's labels.
4. ``default.pt`` (weights and card) and ``default.md`` (the card for a reader) in ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from trainer.deepsim import bank as bk  # noqa: E402
from trainer.deepsim import fit as sf  # noqa: E402
from trainer.training.batches import ObjectTable  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.hand import load_hand  # noqa: E402
from trainer.deepsim.nearfield import K_HAND, K_OBJ, NearFieldFeatures, make_surrogate  # noqa: E402
from trainer.deepsim.surrogates import DEFAULT_NAME, topology_key  # noqa: E402

VARIANT = "point"


def say(m: str) -> None:
    print(m, flush=True)


def features_of(path: Path, rows, hand, near) -> torch.Tensor:
    if path.is_file():
        return torch.load(path, weights_only=True)
    t0 = time.perf_counter()
    f = sf.bank_features(rows, hand, near)
    torch.save(f, path)
    say(f"  features {path.name}: {tuple(f.shape)} in {time.perf_counter() - t0:.0f} s")
    return f


def other_hands_markdown(path: Path = Path(__file__).resolve().parents[1] / "docs" / "surrogate_topology.json") -> str:
    """The card's rows for other hands, from benchmarks/surrogate_topology.py's results where they exist (they
    are measured with the shipped surrogate: remade, it needs that benchmark run again)."""
    if not path.is_file():
        return ""
    rows = json.loads(path.read_text())
    lines = ["", "## On other hands", "",
             "Read through this hand's points found on another mesh with MANO's 16 parts",
             "(`benchmarks/surrogate_topology.py`, `docs/surrogate_topology.json`; 3 x 348 held-out inputs,",
             "`deepsimho-v1-fast` labels):", "",
             "| hand | vertices | AE (mm) | one constant (mm) | ROC AUC | the search's gain at 16 simulations |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['hand']} | {r['n_verts']} | {r['AE_mm']:.2f} | {r['constant_AE_mm']:.2f} | {r['AUC']:.3f} | "
                     f"{r['SR_gain_16']:+.1f} points |")
    return "\n".join(lines) + "\n"


def card_markdown(card: dict) -> str:
    h, c, e = card["heldout"], card["constant"], card["heldout_vs_exact"]
    fl = card["floor"]
    b = card["bank"]
    return f"""# The default surrogate: `{card['variant']}` near-field PointNet

`trainer refine --surrogate default` and `trainer.deepsim.surrogates.load_surrogate("default")` load it.

- **For**: the {card['hand_model']} hand ({card['hand_verts']} vertices, topology `{card['hand_topology'][:16]}`), labels of
  `{card['profile']}` (hash `{card['profile_hash']}`, {card['simulator']}). Any other mesh with MANO's 16
  parts (MANO, a remeshed hand) is read through this hand's points found on it
  (`trainer/deepsim/hand_points.py`; measured: `docs/surrogate_topology.json`); a hand with other parts,
  or another driving profile, is refused with one line.
- **Trained on**: a label bank of {b['grasps']:,} grasps of the synthetic generator (seed {b['seed']}, the {len(card['objects'])}
  default objects), {b['labels']:,} labels: per grasp the ground truth, {b['spec']['noisy']} noisy inputs at the
  refinement benchmark's calibrated noise (MJE 1.12 cm, SMCE 1.70 cm), {b['spec']['noisy_wide']} at 0.5-2x of it and
  {b['spec']['perturbed']} of the reference's easy group (5 cm, any rotation). Near-field features of the {card['k_hand']}
  hand vertices and {card['k_obj']} object points nearest the other surface, SDF grids at {card['sdf_resolution']}^3.
- **Fit**: {card['fit']['steps']} AdamW steps of {card['fit']['batch']} (lr {card['fit']['lr']:g}, cosine), turned about
  gravity at random, kept at the best validation AE (step {card['fit']['best_step']}; {card['fit']['seconds']:.0f} s on 2 CPU cores).

## How well it predicts the simulator

On the held-out inputs (the refinement benchmark's {card['heldout_grasps']} ground-truth-stable grasps x 4 noise draws,
n = {h['n']}, {h['stable_pct']:.1f}% stable; `{card['profile']}` labels, SD clamped at 0.2 m):

| | per-sample AE (mm) | aggregate AE (mm) | balanced acc. (%) | ROC AUC |
|---|---|---|---|---|
| this surrogate, SD head | {h['AE_mm']:.2f} | {h['AE_aggregate_mm']:.2f} | {h['balanced_acc_pct']:.1f} | {h['auc']:.3f} |
| this surrogate, class head | | | {card['heldout_class_head']['balanced_acc_pct']:.1f} | {card['heldout_class_head']['auc']:.3f} |
| one constant ({1e3 * c['constant_m']:.1f} mm, the median of the bank's calibrated noisy inputs) | {c['AE_mm']:.2f} | {c['AE_aggregate_mm']:.2f} | 50.0 | 0.5 |
| the jitter floor (object moved by 1 mm / 0.01 rad, k = {fl['object']['k']}) | {fl['object']['floor_mm']:.2f} | | {100 - fl['object']['flip_pct']:.1f} (same side) | |
| the jitter floor (the hand about its root) | {fl['hand']['floor_mm']:.2f} | | {100 - fl['hand']['flip_pct']:.1f} (same side) | |

Against `deepsimho-v1`'s labels of the first draw (n = {e['n']}): AE {e['AE_mm']:.2f} mm, balanced accuracy
{e['balanced_acc_pct']:.1f}%, AUC {e['auc']:.3f} (`{card['profile']}`'s own SD predicts them with AE
{card['fast_vs_exact']['AE_mm']:.2f} mm and AUC {card['fast_vs_exact']['auc']:.3f}).
{other_hands_markdown()}
## Make it again

```
{card['remake']}
```
"""


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bank", default="out/bank", help="deepsim_learning.py --stage data's --out folder")
    ap.add_argument("--grasps", type=int, default=2000, help="the bank's grasps (its chunks 0..)")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "trainer" / "deepsim" / "surrogates"))
    ap.add_argument("--name", default=DEFAULT_NAME)
    ap.add_argument("--local-workers", type=int, default=2, help="for the validation labels, if not made yet")
    ap.add_argument("--quick", action="store_true", help="a tiny run on deepsim_learning.py --quick's bank")
    args = ap.parse_args(argv)
    bank_dir, out = Path(args.bank), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    profile = get_profile("deepsimho-v1-fast")
    spec = bk.BankSpec(noisy=15, noisy_wide=5, perturbed=4, grasps_per_chunk=8) if args.quick else bk.BankSpec()
    objects = DEFAULT_OBJECTS[:4] if args.quick else DEFAULT_OBJECTS
    sdf_res = 24 if args.quick else 48
    hand = load_hand("procedural")
    table = ObjectTable(objects, None, sdf_res)
    n_chunks = -(-args.grasps // spec.grasps_per_chunk)
    paths = [bk.chunk_path(bank_dir, 0, spec, c) for c in range(n_chunks)]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise SystemExit(f"the bank is not complete: {len(missing)} of {n_chunks} chunks missing, first {missing[0]}")
    near = NearFieldFeatures(table.geometry, hand.faces, hand.n_verts, K_HAND, K_OBJ)
    fdir = bank_dir / "features"
    fdir.mkdir(exist_ok=True)
    parts, sds, grasps, groups = [], [], [], []
    for p in paths:
        rows = bk.BankRows.load(p)
        ok = rows.subset(np.flatnonzero(rows.ok))
        parts.append(features_of(fdir / f"near-{p.stem}.pt", ok, hand, near))
        sds.append(ok.sd_m)
        grasps.append(ok.grasp)
        groups.append(ok.group)
    bank_f, bank_sd, bank_group = torch.cat(parts), np.concatenate(sds), np.concatenate(groups)
    heldout = bk.BankRows.load(bank_dir / "heldout.npz")
    exact = bk.BankRows.load(bank_dir / "heldout-exact.npz")
    n_first = len(exact)
    ho_f = features_of(fdir / "near-heldout.pt", heldout, hand, near)
    # validation: other grasps (seed 500), made by deepsim_learning.py's fit stage or here
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from deepsim_learning import floor_figures, heldout_setup, validation_rows

    from trainer.labels.cache import CachedLabeller, LabelCache
    from trainer.labels.pool import PoolOptions, SimPool

    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        labels = CachedLabeller(pool, LabelCache(bank_dir / "labels.sqlite"))
        # the held-out set and its calibrated noise, as the data stage made them (read back from the folder)
        _, _, test, noise, _ = heldout_setup(bank_dir, labels, 16 if args.quick else 600, objects, sdf_res)
        val = validation_rows(bank_dir, labels, hand, table, noise, profile, 16 if args.quick else 200,
                              2 if args.quick else 5)
    val_ok = np.isfinite(val.sd_m)
    val_f = features_of(fdir / "near-validation.pt", val, hand, near)[torch.from_numpy(val_ok)]
    say(f"bank: {len(bank_sd)} labels of {len(np.unique(np.concatenate(grasps)))} grasps; held-out {len(heldout)}, "
        f"validation {int(val_ok.sum())}")
    model = make_surrogate(VARIANT, near.n_points, near.k_hand)
    fit = sf.fit(model, bank_f, torch.tensor(bank_sd, dtype=torch.float32), 20 if args.quick else args.steps,
                 batch=args.batch, lr=args.lr, val=(val_f, torch.tensor(val.sd_m[val_ok], dtype=torch.float32)),
                 eval_every=10 if args.quick else 250, say=say)
    pred = sf.predict(model, ho_f)
    with np.load(bank_dir / "floor-k8.npz" if not args.quick else next(bank_dir.glob("floor-k*.npz"))) as f:
        floor = {w: floor_figures(f["sd"], f[w], profile.stable_threshold_m) for w in ("object", "hand")}
    topo = hand.topology()
    remake = (f"python benchmarks/deepsim_learning.py --out out/bank --stage data --grasps {args.grasps}\n"
              f"python benchmarks/default_surrogate.py --bank out/bank --grasps {args.grasps} --steps {args.steps}")
    card = {"variant": VARIANT, "model_options": {}, "hand_model": hand.name, "hand_verts": hand.n_verts,
            "hand_topology": topology_key(topo.faces, topo.parts), "profile": profile.name, "profile_hash": profile.hash,
            "simulator": f"mujoco {__import__('mujoco').__version__}", "sdf_resolution": sdf_res, "k_hand": near.k_hand,
            "k_obj": near.k_obj, "objects": list(table.names),
            "bank": {"grasps": args.grasps, "labels": int(len(bank_sd)), "seed": 0, "spec": dataclasses.asdict(spec),
                     "groups": list(bk.GROUPS)},
            "fit": {"steps": args.steps, "batch": args.batch, "lr": args.lr, "best_step": fit["best_step"],
                    "best_val_AE_mm": fit["best_val_AE_mm"], "seconds": fit["seconds"]},
            "heldout_grasps": len(test), "heldout": sf.scores(pred, heldout.sd_m),
            "heldout_class_head": sf.class_scores(sf.predict_logit(model, ho_f), heldout.sd_m),
            # the constant: the median of the bank's calibrated noisy inputs, the held-out inputs' distribution
            "constant": sf.constant_scores(bank_sd[bank_group == bk.GROUPS.index("noisy")], heldout.sd_m),
            "floor": floor,
            "heldout_vs_exact": sf.scores(pred[:n_first], exact.sd_m),
            "fast_vs_exact": sf.scores(np.minimum(heldout.sd_m[:n_first], 0.2), exact.sd_m), "remake": remake}
    h, c = card["heldout"], card["constant"]
    say(f"held-out AE {h['AE_mm']:.2f} mm (constant {c['AE_mm']:.2f}, floor {floor['object']['floor_mm']:.2f}), "
        f"aggregate {h['AE_aggregate_mm']:.2f} mm, balanced accuracy {h['balanced_acc_pct']:.1f}%, AUC {h['auc']:.3f}; "
        f"class head {card['heldout_class_head']['balanced_acc_pct']:.1f}%, AUC {card['heldout_class_head']['auc']:.3f}")
    sf.save_surrogate(out / f"{args.name}.pt", VARIANT, model, {"card": card}, hand=hand)
    (out / f"{args.name}.md").write_text(card_markdown(card))
    say(f"wrote {out / (args.name + '.pt')} and {out / (args.name + '.md')}")


if __name__ == "__main__":
    main()
