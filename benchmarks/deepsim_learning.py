"""Can DeepSim imitate the simulator on held-out grasps? A label bank, the floor, and learning curves.

    python benchmarks/deepsim_learning.py [--out out/bank] [--stage data|fit|all] [--grasps 10000]
        [--test-num 600] [--jitters 8] [--quick] [--docs docs]

Stages (each resumable: the label cache and the chunk files in ``--out``):

1. ``data``. The held-out set: the refinement benchmark's held-out grasps (``--test-num`` of the
   generator's seed 1000, their ground truth simulated with deepsimho-v1, the stable ones kept), the
   noise calibrated on them as that benchmark does (MJE 1.12 cm, SMCE 1.7 cm), and ``--draws`` noise draws
   per grasp (the first is the benchmark's own held-out inputs), labelled with the training profile
   (deepsimho-v1-fast) and, for the first draw, with deepsimho-v1 too. The floor: every input of the
   first draw with ``--jitters`` small moves of the object (N(0, 1 mm) per axis, N(0, 0.01 rad) per
   rotation axis) and, separately, of the hand root (the whole hand moved and turned by as much): |SD -
   median of the jitters| and the rate at which a jitter flips the stable side. The bank
   (trainer/deepsim/bank.py): ``--grasps`` training grasps of seed 0, 50 labels each (ground truth, 30 noisy at
   the calibrated level, 10 at 0.5-2x, 9 perturbed as the reference does).
2. ``fit``. Each surrogate (trainer/deepsim/nearfield.py and the paper's MLP+S) trained on growing
   subsets of the bank, scored on the held-out inputs beside the constant and the floor; the ablation;
   the gradient check. Writes ``deepsim_learning.json`` and ``deepsim_learning.png``.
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
from protocol import get_profile  # noqa: E402
from trainer.deepsim import bank as bk
from trainer.data.grasp_sets import grasp_arrays  # noqa: E402
from benchmarks import refinement as rf  # noqa: E402
from trainer.training.batches import ObjectTable  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.hand import load_hand  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.deepsim.models import HIDDEN  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402

JITTER_TRANS_M = 0.001
QUICK_HIDDEN = [64, 64, 64, 32, 16, 8]  # the paper's MLP, shrunk for --quick
JITTER_ROT_RAD = 0.01


def say(m: str) -> None:
    print(m, flush=True)


def heldout_setup(out: Path, labels, test_num: int, objects, sdf_resolution: int):
    """(hand, table, held-out ground-truth-stable grasps, calibrated noise, calibration): the refinement
    benchmark's held-out set and noise, made as rf.prepare makes them."""
    hand = load_hand("procedural")
    path = out / f"grasps-test-{test_num}-seed{rf.HELDOUT_SEED_OFFSET}.npz"
    if not path.is_file():
        t0 = time.perf_counter()
        rf.make_grasps(test_num, rf.HELDOUT_SEED_OFFSET, objects, hand, labels, get_profile("deepsimho-v1")).save(path)
        say(f"held-out grasps: {test_num} in {time.perf_counter() - t0:.0f} s")
    test = rf.GraspSet.load(path)
    table = ObjectTable(objects, None, sdf_resolution)
    test.obj_index = np.array([table.names.index(test.names[i]) for i in test.obj_index])
    test.names = table.names
    test = test.subset(np.flatnonzero(test.gt_stable))
    gt = rf.Config.of_grasps(test, hand)
    cal_path = out / f"calibration-{test_num}.json"  # the bisection takes minutes: done once per folder
    if cal_path.is_file():
        cal = json.loads(cal_path.read_text())
        noise = rf.Noise(**cal.pop("noise"))
    else:
        noise, cal = rf.calibrate(rf.Noise(), hand, table, gt, rf.PAPER_MJE_CM, rf.PAPER_SMCE_CM, rf.NOISE_SEED)
        cal_path.write_text(json.dumps({**cal, "noise": noise.to_dict()}))
    return hand, table, test, noise, cal


def label_rows(labels, hand, table, cfg, profile, tag, group=1, grasp=None, scale=1.0) -> bk.BankRows:
    futures = rf.submit_configs(labels, cfg, table.assets(), hand.topology(), profile, tag, hand)
    n = len(cfg)
    grasp = np.arange(n) if grasp is None else grasp
    return bk.rows_of(cfg, np.full(n, group), grasp, np.full(n, scale), [f.result() for f in futures])


def jittered(cfg, gen: torch.Generator, what: str):
    """``cfg`` with the object (``what`` = "object") or the whole hand about its root ("hand") moved by
    N(0, JITTER_TRANS_M) per axis and turned by N(0, JITTER_ROT_RAD) per axis."""
    from trainer.hand.lbs import axis_angle_to_matrix

    b = len(cfg)
    d_rot = axis_angle_to_matrix(torch.randn(b, 3, generator=gen) * JITTER_ROT_RAD)
    d_t = torch.randn(b, 3, generator=gen) * JITTER_TRANS_M
    if what == "object":
        return rf.Config(cfg.rot, cfg.betas, cfg.trans, d_rot @ cfg.obj_rot, cfg.obj_trans + d_t, cfg.obj_index)
    rot = torch.cat([d_rot[:, None] @ cfg.rot[:, :1], cfg.rot[:, 1:]], 1)  # the global rotation turns about the root
    return rf.Config(rot, cfg.betas, cfg.trans + d_t, cfg.obj_rot, cfg.obj_trans, cfg.obj_index)


def floor_figures(sd: np.ndarray, jit: np.ndarray, threshold_m: float) -> dict:
    """|SD - median of jitters| (mm, SDs clamped at 0.2 m) and the stable-side flip rate of the jitters."""
    ok = np.isfinite(sd) & np.isfinite(jit).all(1)
    c, j = np.minimum(sd[ok], 0.2), np.minimum(jit[ok], 0.2)
    med = np.median(j, axis=1)
    return {"n": int(ok.sum()), "k": int(jit.shape[1]), "floor_mm": 1e3 * float(np.abs(c - med).mean()),
            "mean_abs_change_mm": 1e3 * float(np.abs(j - c[:, None]).mean()),
            "flip_pct": 100 * float(((j < threshold_m) != (c < threshold_m)[:, None]).mean())}


def data_stage(args, out: Path, labels) -> dict:
    t_start = time.perf_counter()
    train_profile, exact = get_profile(args.train_profile), get_profile("deepsimho-v1")
    objects = DEFAULT_OBJECTS[:4] if args.quick else DEFAULT_OBJECTS
    hand, table, test, noise, cal = heldout_setup(out, labels, args.test_num, objects, args.sdf_resolution)
    say(f"held-out: {len(test)} ground-truth-stable grasps; noise calibrated to MJE {cal['MJE_cm']:.2f} cm, "
        f"SMCE {cal['SMCE_cm']:.2f} cm: {json.dumps(noise.to_dict())}")
    report = {"calibration": {**cal, "noise": noise.to_dict()}, "n_test_grasps": len(test)}
    heldout_path = out / "heldout.npz"
    gt = rf.Config.of_grasps(test, hand)
    if not heldout_path.is_file():
        t0 = time.perf_counter()
        parts = []
        for d in range(args.draws):
            noisy = noise.apply(gt, torch.Generator().manual_seed(rf.NOISE_SEED + d))
            parts.append(label_rows(labels, hand, table, noisy, train_profile, f"ho{d}", grasp=np.arange(len(gt))))
        rows = bk.BankRows.concat(parts)
        rows.save(heldout_path)
        exact_rows = label_rows(labels, hand, table, parts[0].config(), exact, "ho-exact")
        exact_rows.save(out / "heldout-exact.npz")
        say(f"held-out inputs: {len(rows)} labelled in {time.perf_counter() - t0:.0f} s")
    floor_path = out / f"floor-k{args.jitters}.npz"
    if not floor_path.is_file():
        t0 = time.perf_counter()
        first = bk.BankRows.load(heldout_path).subset(slice(0, len(gt)))
        base = first.config()
        res = {}
        for what in ("object", "hand"):
            sds = []
            for j in range(args.jitters):
                cfg = jittered(base, torch.Generator().manual_seed(rf.NOISE_SEED + 100 + 10 * j + (what == "hand")), what)
                sds.append(label_rows(labels, hand, table, cfg, train_profile, f"jit-{what}{j}").sd_m)
            res[what] = np.stack(sds, 1)
        np.savez(floor_path, sd=first.sd_m, object=res["object"], hand=res["hand"])
        say(f"floor: {2 * args.jitters} jitters of {len(base)} inputs in {time.perf_counter() - t0:.0f} s")
    with np.load(floor_path) as f:
        report["floor"] = {w: floor_figures(f["sd"], f[w], train_profile.stable_threshold_m) for w in ("object", "hand")}
    for w, fl in report["floor"].items():
        say(f"floor ({w} jitters, k = {fl['k']}, n = {fl['n']}): |SD - median of jitters| {fl['floor_mm']:.2f} mm, "
            f"mean |change| {fl['mean_abs_change_mm']:.2f} mm, stable side flipped {fl['flip_pct']:.1f}%")
    t0 = time.perf_counter()
    spec = QUICK_SPEC if args.quick else bk.BankSpec()
    paths = bk.build_bank(out, labels, hand, table, noise, train_profile, args.grasps, 0, spec, say)
    report["bank"] = {"grasps": args.grasps, "labels": int(sum(len(bk.BankRows.load(p)) for p in paths)),
                      "chunks": len(paths), "spec": vars(spec) if hasattr(spec, "__dict__") else str(spec),
                      "this_run_s": time.perf_counter() - t0}
    report["data_stage_s"] = time.perf_counter() - t_start
    say(f"bank: {report['bank']['labels']} labels of {args.grasps} grasps ({len(paths)} chunks)")
    return report


# --quick: 25 labels per grasp (16 grasps, 400 labels) in chunks of 8 grasps; fits at 100 and 200 labels
# and the whole bank
QUICK_SPEC = bk.BankSpec(noisy=15, noisy_wide=5, perturbed=4, grasps_per_chunk=8)
QUICK_SIZES = (100, 200)
PAPER_MAX_LABELS = 30_000  # the paper's MLP reads 8,408 values a row: its features are kept for this many rows
VALIDATION_SEED = 500  # the validation grasps' generator seed: neither the bank's (0) nor the held-out's (1000)


def validation_rows(out: Path, labels, hand, table, noise, profile, num: int, draws: int) -> bk.BankRows:
    """Noisy inputs of ``num`` grasps of another seed, ``draws`` each: what a fit is stopped on."""
    from trainer.data.synth import SynthGenerator

    path = out / f"validation-{num}x{draws}.npz"
    if path.is_file():
        return bk.BankRows.load(path)
    import copy

    gen = SynthGenerator(copy.deepcopy(hand), table.names, VALIDATION_SEED, image_size=64)
    g = grasp_arrays(gen, range(num), table.names)
    cfg, group, grasp, scale = bk.chunk_configs(hand, g, bk.BankSpec(noisy=draws, noisy_wide=0, perturbed=0), noise,
                                                VALIDATION_SEED, 0)
    keep = group == 1
    cfg = cfg.select(torch.from_numpy(keep))
    futures = rf.submit_configs(labels, cfg, table.assets(), hand.topology(), profile, "val", hand)
    rows = bk.rows_of(cfg, group[keep], grasp[keep], scale[keep], [f.result() for f in futures])
    rows.save(path)
    return rows


def cached_features(path: Path, rows, hand, features, say) -> torch.Tensor:
    if path.is_file():
        return torch.load(path, weights_only=True)
    t0 = time.perf_counter()
    from trainer.deepsim.fit import bank_features

    f = bank_features(rows, hand, features)
    torch.save(f, path)
    say(f"  features {path.name}: {tuple(f.shape)} in {time.perf_counter() - t0:.0f} s")
    return f


def gradient_check(name: str, path: Path, hand, table, rows, labels, profile, step_m: float, quick: bool) -> dict:
    """Move each input's object ``step_m`` down a fitted surrogate's gradient of SD (with respect to the
    object's position), up it and in a random direction; simulate each; the fraction whose SD drops."""
    from trainer.deepsim import fit as sf
    from trainer.deepsim.nearfield import build_deepsim, deepsim_features

    d = torch.load(path, weights_only=True)
    variant = d["variant"]
    model = build_deepsim(variant, hand.n_verts, QUICK_HIDDEN if quick else HIDDEN)
    model.load_state_dict(d["deepsim"])
    model.eval()
    features = deepsim_features(variant, table.geometry, hand.faces, hand.n_verts)
    cfg = rows.config()
    with torch.no_grad():
        out = hand(cfg.rot, cfg.betas, cfg.trans)
    trans = cfg.obj_trans.clone().requires_grad_(True)
    model.requires_grad_(False)
    sd_hat = model.predict_sd(features(out.verts, out.joints[:, 0], cfg.obj_rot, trans, cfg.obj_index))
    (grad,) = torch.autograd.grad(sd_hat.sum(), [trans])
    moves = sf.gradient_moves(cfg.obj_trans.double().numpy(), grad.double().numpy(), step_m)
    sims = {}
    for move, t in moves.items():
        moved = rf.Config(cfg.rot, cfg.betas, cfg.trans, cfg.obj_rot, torch.tensor(t, dtype=torch.float32), cfg.obj_index)
        sims[move] = label_rows(labels, hand, table, moved, profile, f"grad-{name}-{move}").sd_m
    res = sf.summarise_moves(rows.sd_m, sims)
    res["grad_norm_median"] = float(grad.norm(dim=1).median())
    res["zero_grad_pct"] = 100 * float((grad.norm(dim=1) == 0).float().mean())
    say(f"  gradient check of {name} ({len(rows)} held-out inputs, {1e3 * step_m:g} mm): SD lower after the descent "
        f"step {res['descent']['lower_pct']:.1f}%, the ascent {res['ascent']['lower_pct']:.1f}%, a random step "
        f"{res['random']['lower_pct']:.1f}%; SR {res['descent']['SR_pct']:.1f}% / {res['ascent']['SR_pct']:.1f}% / "
        f"{res['random']['SR_pct']:.1f}% (as given {100 * float(np.nanmean(rows.sd_m < 0.01)):.1f}%)")
    return res


def paired_ae_difference(pred_a: np.ndarray, pred_b: np.ndarray, sd_m: np.ndarray, cluster: np.ndarray,
                         n: int = 10000) -> dict:
    """AE of b minus AE of a on the same inputs (mm), with a 95% bootstrap interval that resamples whole
    grasps (each held-out grasp has several noise draws, which are not independent)."""
    ok = np.isfinite(sd_m)
    s = np.minimum(sd_m[ok], 0.2)
    ea, eb, c = np.abs(pred_a[ok] - s), np.abs(pred_b[ok] - s), cluster[ok]
    ids = np.unique(c)
    da = np.array([(eb[c == i] - ea[c == i]).sum() for i in ids])
    cnt = np.array([(c == i).sum() for i in ids])
    rng = np.random.default_rng(0)
    pick = rng.integers(0, len(ids), (n, len(ids)))
    boot = 1e3 * da[pick].sum(1) / cnt[pick].sum(1)
    return {"AE_a_mm": 1e3 * float(ea.mean()), "AE_b_mm": 1e3 * float(eb.mean()),
            "diff_95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))], "n": int(ok.sum()),
            "grasps": int(len(ids))}


def fit_stage(args, out: Path, labels, report_path: Path) -> dict:
    """Learning curves, the ablation and the gradient check (see the module's docstring); each fit's
    result is kept in ``fits.json`` and not redone."""
    from trainer.deepsim import fit as sf
    from trainer.deepsim.models import DeepSimFeatures, feature_dim, make_deepsim
    from trainer.deepsim.nearfield import K_HAND, K_OBJ, NearFieldFeatures, make_surrogate

    t_start = time.perf_counter()
    train_profile = get_profile(args.train_profile)
    objects = DEFAULT_OBJECTS[:4] if args.quick else DEFAULT_OBJECTS
    hand, table, test, noise, cal = heldout_setup(out, labels, args.test_num, objects, args.sdf_resolution)
    spec = QUICK_SPEC if args.quick else bk.BankSpec()
    n_chunks = -(-args.grasps // spec.grasps_per_chunk)
    paths = [p for p in (bk.chunk_path(out, 0, spec, c) for c in range(n_chunks)) if p.is_file()]
    bank = bk.load_bank(paths)
    keep = np.flatnonzero(bank.ok)
    bank = bank.subset(keep)
    heldout = bk.BankRows.load(out / "heldout.npz")
    n_first = len(test)
    exact = bk.BankRows.load(out / "heldout-exact.npz")
    val = validation_rows(out, labels, hand, table, noise, train_profile, 16 if args.quick else 200,
                          2 if args.quick else 5)
    say(f"bank: {len(bank)} labels ({len(paths)}/{n_chunks} chunks), {len(np.unique(bank.grasp))} grasps; "
        f"held-out inputs {len(heldout)}, validation {len(val)}")
    near = NearFieldFeatures(table.geometry, hand.faces, hand.n_verts, K_HAND, K_OBJ)
    fdir = out / "features"
    fdir.mkdir(exist_ok=True)
    # bank features by chunk (so that a growing bank adds only its new chunks)
    parts = []
    for p in paths:
        rows = bk.BankRows.load(p)
        parts.append(cached_features(fdir / f"near-{p.stem}.pt", rows.subset(np.flatnonzero(rows.ok)), hand, near, say))
    bank_f = torch.cat(parts)
    ho_ok = np.isfinite(heldout.sd_m)
    ho_f = cached_features(fdir / "near-heldout.pt", heldout, hand, near, say)
    val_ok = np.isfinite(val.sd_m)
    val_f = cached_features(fdir / "near-validation.pt", val, hand, near, say)[torch.from_numpy(val_ok)]
    val_sd = torch.tensor(val.sd_m[val_ok], dtype=torch.float32)
    bank_sd = torch.tensor(bank.sd_m, dtype=torch.float32)
    ho_sd = heldout.sd_m

    fits_path = out / "fits.json"
    fits = json.loads(fits_path.read_text()) if fits_path.is_file() else {}
    floor = json.loads(report_path.read_text()).get("data", {}).get("floor", {}) if report_path.is_file() else {}
    report = {"n_bank": len(bank), "n_heldout": int(ho_ok.sum()), "n_validation": len(val_sd),
              "constant": sf.constant_scores(bank.sd_m[bank.group == 1], ho_sd),
              "constant_first_draw": sf.constant_scores(bank.sd_m[bank.group == 1], ho_sd[:n_first]),
              # how far the training profile is from the exact one on the same inputs: no surrogate of the
              # fast profile can be closer than this to deepsimho-v1's labels
              "fast_vs_exact": sf.scores(np.minimum(heldout.sd_m[:n_first], 0.2), exact.sd_m), "floor": floor}
    c = report["constant"]
    say(f"held-out noisy inputs: n = {c['n']}, {c['stable_pct']:.1f}% stable; constant ({1e3 * c['constant_m']:.1f} mm): "
        f"AE {c['AE_mm']:.2f} mm, aggregate {c['AE_aggregate_mm']:.2f} mm; floor (object jitters) "
        f"{floor.get('object', {}).get('floor_mm', float('nan')):.2f} mm")

    def run_fit(name, variant, n_rows=None, grasps=None, steps=None, seed=0, **kw):
        if name in fits:
            # figures added after a fit was made (its predictions, the class head's scores): from its weights
            saved, pred_path = fdir.parent / f"model-{name}.pt", fdir.parent / f"pred-{name}.npy"
            missing = not pred_path.is_file() or "heldout_class_head" not in fits[name]
            if variant != "mlp_s" and missing and saved.is_file():
                model = make_surrogate(variant, near.n_points, near.k_hand, **kw)
                model.load_state_dict(torch.load(saved, weights_only=True)["deepsim"])
                np.save(pred_path, sf.predict(model, ho_f))
                fits[name]["heldout_class_head"] = sf.class_scores(sf.predict_logit(model, ho_f), ho_sd)
                fits_path.write_text(json.dumps(fits, indent=1))
            return fits[name]
        rng = np.random.default_rng(0)
        if grasps is not None:  # n_rows labels drawn from the rows of the first `grasps` grasps
            pool_rows = np.flatnonzero(bank.grasp < grasps)
            idx = np.sort(rng.choice(pool_rows, min(n_rows, len(pool_rows)), replace=False))
        else:  # the first n_rows rows: the bank as it grows
            idx = np.arange(min(n_rows or len(bank), len(bank)))
        if variant == "mlp_s":
            paper = DeepSimFeatures(table.geometry, hand.faces, hand.n_verts)
            # the paper's 4V + 4P features, once for the first PAPER_MAX_LABELS rows (1.7 GB in float16)
            n_paper = min(len(bank), QUICK_SIZES[0] if args.quick else PAPER_MAX_LABELS)
            if idx.max() >= n_paper or grasps is not None:
                raise ValueError(f"the paper's MLP is fitted on the first {n_paper} rows only")
            f_tr = cached_features(fdir / f"paper-first{n_paper}.pt", bank.subset(np.arange(n_paper)), hand, paper,
                                   say)[:len(idx)]
            f_ho = cached_features(fdir / "paper-heldout.pt", heldout, hand, paper, say)
            f_val = cached_features(fdir / "paper-validation.pt", val, hand, paper, say)[torch.from_numpy(val_ok)]
            model = make_deepsim("mlp_s", feature_dim(hand.n_verts, len(table.geometry[0].points)),
                                 QUICK_HIDDEN if args.quick else HIDDEN)
            lr = kw.pop("lr", 1e-4)
        else:
            f_tr, f_ho, f_val = bank_f[idx], ho_f, val_f
            model = make_surrogate(variant, near.n_points, near.k_hand, **kw)
            lr = 1e-3
        n = len(idx)
        steps = steps or (10 if args.quick else int(np.clip(8 * n / 512, 800, 4000)))
        say(f"  fit {name}: {variant} on {n} labels of {len(np.unique(bank.grasp[idx]))} grasps, {steps} steps")
        res = sf.fit(model, f_tr, bank_sd[torch.from_numpy(idx)], steps, lr=lr, val=(f_val, val_sd),
                     eval_every=max(10, steps // 8), say=say, seed=seed)
        pred = sf.predict(model, f_ho)
        np.save(fdir.parent / f"pred-{name}.npy", pred)  # per held-out input: the ablation's paired comparison
        r = {"variant": variant, "labels": n, "grasps": int(len(np.unique(bank.grasp[idx]))), "steps": steps,
             "options": {k: v for k, v in kw.items()}, "seconds": res["seconds"], "best_step": res["best_step"],
             "val_AE_mm": res["best_val_AE_mm"], "heldout": sf.scores(pred, ho_sd),
             "heldout_first_draw": sf.scores(pred[:n_first], ho_sd[:n_first]),
             "vs_exact_first_draw": sf.scores(pred[:n_first], exact.sd_m),
             "train_AE_mm": sf.scores(sf.predict(model, f_tr[:20000]), bank.sd_m[idx[:20000]])["AE_mm"]}
        if hasattr(model, "stable_logit"):  # the class head's side (p > 0.5) instead of the SD head's
            r["heldout_class_head"] = sf.class_scores(sf.predict_logit(model, f_ho), ho_sd)
        h = r["heldout"]
        say(f"  {name}: held-out AE {h['AE_mm']:.2f} mm (constant {c['AE_mm']:.2f}), aggregate {h['AE_aggregate_mm']:.2f} "
            f"mm, balanced accuracy {h['balanced_acc_pct']:.1f}%, AUC {h['auc']:.3f}; training AE {r['train_AE_mm']:.2f} mm; "
            f"{res['seconds']:.0f} s")
        fits[name] = r
        fits_path.write_text(json.dumps(fits, indent=1))
        torch.save({"variant": variant, "options": kw, "deepsim": model.state_dict()}, fdir.parent / f"model-{name}.pt")
        return r

    sizes = [s for s in (QUICK_SIZES if args.quick else (10_000, 30_000, 100_000, 300_000, 500_000)) if s <= len(bank)]
    if len(paths) == n_chunks and len(bank) > (sizes[-1] if sizes else 0) * 1.05:  # the whole bank, once complete
        sizes.append(len(bank))
    for n in sizes:
        run_fit(f"point-{n}", "point", n)
        run_fit(f"summary-{n}", "summary", n)
    for n in [s for s in sizes if s <= (QUICK_SIZES[0] if args.quick else PAPER_MAX_LABELS)]:
        run_fit(f"mlp_s-{n}", "mlp_s", n, steps=(10 if args.quick else int(np.clip(4 * n / 512, 400, 1200))))
    # the ablation, at 30k labels: one choice off at a time
    ab_n = QUICK_SIZES[1] if args.quick else 30_000
    if len(bank) >= ab_n:
        run_fit(f"point-{ab_n}-no-augment", "point", ab_n, augment=False)
        run_fit(f"point-{ab_n}-sd-head", "point", ab_n, heads="sd")
        run_fit(f"summary-{ab_n}-no-augment", "summary", ab_n, augment=False)
        run_fit(f"summary-{ab_n}-sd-head", "summary", ab_n, heads="sd")
        run_fit(f"point-{ab_n}-seed1", "point", ab_n, seed=1)  # what a second seed alone changes
        run_fit(f"summary-{ab_n}-seed1", "summary", ab_n, seed=1)
        report["ablation"] = {}
        for base in ("point", "summary"):
            for other in ("no-augment", "sd-head", "seed1"):
                a, b = fdir.parent / f"pred-{base}-{ab_n}.npy", fdir.parent / f"pred-{base}-{ab_n}-{other}.npy"
                if a.is_file() and b.is_file():
                    d = paired_ae_difference(np.load(a), np.load(b), ho_sd, heldout.grasp)
                    report["ablation"][f"{base}-{ab_n}-{other}"] = d
                    say(f"  ablation {base} {other}: AE {d['AE_b_mm'] - d['AE_a_mm']:+.2f} mm against the full model "
                        f"(95% [{d['diff_95'][0]:+.2f}, {d['diff_95'][1]:+.2f}], grasps resampled)")
    if len(paths) == n_chunks and sizes:  # the ablation's better AE choice, on the whole bank
        run_fit(f"point-{sizes[-1]}-sd-head", "point", sizes[-1], heads="sd")
        if args.long_steps:  # the same bank, more optimisation: is the curve's flattening data or compute?
            run_fit(f"point-{sizes[-1]}-steps{args.long_steps}", "point", sizes[-1], steps=args.long_steps)
    # distinct grasps at a fixed label count
    fix_n = QUICK_SIZES[0] if args.quick else 30_000
    for g in ((8, 16) if args.quick else (600, 2000, 10000)):
        if bank.grasp.max() + 1 >= g:
            run_fit(f"point-{fix_n}-g{g}", "point", fix_n, grasps=g)
    report["fits"] = fits
    # does the gradient point the right way? the best near-field fit and the paper's, at their largest size
    grads = json.loads((out / "gradient.json").read_text()) if (out / "gradient.json").is_file() else {}
    for family in ("point", "summary", "mlp_s"):
        done = [k for k, v in fits.items() if v["variant"] == family and on_curve(k, v)]
        if not done or (len(paths) < n_chunks and family != "mlp_s"):
            continue
        name = max(done, key=lambda k: fits[k]["labels"])
        if name in grads:
            continue
        grads[name] = gradient_check(name, fdir.parent / f"model-{name}.pt", hand, table, heldout.subset(
            np.arange(n_first)), labels, train_profile, 0.002, args.quick)
        (out / "gradient.json").write_text(json.dumps(grads, indent=1))
    report["gradient"] = grads
    # the best near-field surrogate on the whole bank, as the checkpoint deepsim.init_checkpoint takes
    plain = {k: v for k, v in fits.items() if v["variant"] != "mlp_s" and (on_curve(k, v) or "-steps" in k)}
    if plain and len(paths) == n_chunks:
        top = max(v["labels"] for v in plain.values())
        best = min((k for k, v in plain.items() if v["labels"] == top), key=lambda k: plain[k]["heldout"]["AE_mm"])
        d = torch.load(fdir.parent / f"model-{best}.pt", weights_only=True)
        model = make_surrogate(plain[best]["variant"], near.n_points, near.k_hand)
        model.load_state_dict(d["deepsim"])
        path = out / f"deepsim-{plain[best]['variant']}-bank.pt"
        sf.save_surrogate(path, plain[best]["variant"], model, {"fit": best, **plain[best]})
        report["best"] = {"fit": best, "checkpoint": str(path)}
        say(f"best surrogate: {best}, written to {path}")
    report["fit_stage_s"] = time.perf_counter() - t_start
    return report


NAMES = {"point": "near-field PointNet", "summary": "contact-summary MLP", "mlp_s": "paper's MLP+S"}


def on_curve(name: str, fit: dict) -> bool:
    """Whether a fit is a point of its variant's learning curve against labels: default options, seed 0,
    the first rows of the bank (not a grasp-count or ablation fit)."""
    return not fit["options"] and "-g" not in name and "-seed" not in name and "-steps" not in name


def curve(fits: dict, variant: str) -> list[tuple[int, dict]]:
    """(labels, fit) of a variant's learning curve against labels, by labels."""
    return sorted(((v["labels"], v) for k, v in fits.items() if v["variant"] == variant and on_curve(k, v)),
                  key=lambda t: t[0])


def plot(fit: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fits, const = fit["fits"], fit["constant"]
    floor = fit.get("floor", {}).get("object", {}).get("floor_mm")
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.6))
    for variant, colour in (("point", "C0"), ("summary", "C1"), ("mlp_s", "C2")):
        c = curve(fits, variant)
        if not c:
            continue
        x = [n for n, _ in c]
        ax[0].plot(x, [v["heldout"]["AE_mm"] for _, v in c], "o-", color=colour, label=NAMES[variant])
        ax[0].plot(x, [v["train_AE_mm"] for _, v in c], ":", color=colour, lw=1)
        ax[1].plot(x, [v["heldout"]["balanced_acc_pct"] for _, v in c], "o-", color=colour, label=NAMES[variant])
        ax[1].plot(x, [100 * v["heldout"]["auc"] for _, v in c], "s--", color=colour, lw=1)
    ax[0].axhline(const["AE_mm"], color="k", ls="--", lw=1, label=f"one constant ({const['AE_mm']:.1f} mm)")
    ax[0].axhline(const["AE_mm"] / 2, color="grey", ls="-.", lw=1, label="target: half the constant")
    if floor:
        ax[0].axhline(floor, color="r", ls="--", lw=1, label=f"jitter floor ({floor:.2f} mm)")
        ax[0].axhline(4 * floor, color="r", ls=":", lw=1, label="4x the floor")
    ax[0].set(xscale="log", xlabel="training labels", ylabel="per-sample AE on held-out grasps (mm)",
              title="error against labels (dotted: training error)")
    ax[0].legend(fontsize=8)
    ax[1].axhline(80, color="grey", ls="-.", lw=1)
    ax[1].axhline(90, color="grey", ls=":", lw=1)
    ax[1].set(xscale="log", xlabel="training labels", ylabel="%", ylim=(45, 100),
              title="balanced accuracy (solid; target 80) and ROC AUC x 100 (dashed; target 90)")
    ax[1].legend(fontsize=8)
    g = sorted(((v["grasps"], v) for k, v in fits.items() if "-g" in k), key=lambda t: t[0])
    if g:
        ax[2].plot([n for n, _ in g], [v["heldout"]["AE_mm"] for _, v in g], "o-", color="C0",
                   label=f"{NAMES['point']}, {g[0][1]['labels']} labels")
        ax[2].axhline(const["AE_mm"], color="k", ls="--", lw=1)
        if floor:
            ax[2].axhline(floor, color="r", ls="--", lw=1)
        ax[2].set(xscale="log", xlabel="distinct training grasps", ylabel="per-sample AE (mm)",
                  title="error against grasps at a fixed label count")
        ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(fit: dict) -> str:
    """The figures of every fit, beside the constant and the floor, as a markdown table."""
    c, fl = fit["constant"], fit.get("floor", {})
    lines = ["| fit | labels | grasps | AE (mm) | aggregate AE (mm) | balanced acc. (%) | AUC | balanced acc., class "
             "head (%) | training AE (mm) | AE vs deepsimho-v1, first draw (mm) | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, v in sorted(fit["fits"].items(), key=lambda kv: (kv[1]["variant"], "-g" in kv[0], bool(kv[1]["options"]),
                                                               kv[1]["labels"], kv[0])):
        h = v["heldout"]
        head = f"{v['heldout_class_head']['balanced_acc_pct']:.1f}" if "heldout_class_head" in v else "-"
        lines.append(f"| {name} | {v['labels']} | {v['grasps']} | {h['AE_mm']:.2f} | {h['AE_aggregate_mm']:.2f} | "
                     f"{h['balanced_acc_pct']:.1f} | {h['auc']:.3f} | {head} | {v['train_AE_mm']:.2f} | "
                     f"{v['vs_exact_first_draw']['AE_mm']:.2f} | {v['seconds']:.0f} |")
    lines.append(f"| one constant ({1e3 * c['constant_m']:.1f} mm) | | | {c['AE_mm']:.2f} | {c['AE_aggregate_mm']:.2f} | "
                 f"{c['balanced_acc_pct']:.1f} | 0.5 | | | | |")
    for w in ("object", "hand"):
        if w in fl:
            lines.append(f"| jitter floor ({w}, k = {fl[w]['k']}) | | | {fl[w]['floor_mm']:.2f} | | "
                         f"{100 - fl[w]['flip_pct']:.1f} (same side) | | | | | |")
    fe = fit["fast_vs_exact"]
    lines.append(f"| deepsimho-v1-fast's SD as a predictor of deepsimho-v1's (first draw) | | | {fe['AE_mm']:.2f} | "
                 f"{fe['AE_aggregate_mm']:.2f} | {fe['balanced_acc_pct']:.1f} | {fe['auc']:.3f} | | | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/bank")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--stage", choices=("data", "fit", "all"), default="all")
    ap.add_argument("--grasps", type=int, default=10000)
    ap.add_argument("--test-num", type=int, default=600)
    ap.add_argument("--draws", type=int, default=4, help="noise draws per held-out grasp")
    ap.add_argument("--jitters", type=int, default=8)
    ap.add_argument("--sdf-resolution", type=int, default=48)
    ap.add_argument("--train-profile", default="deepsimho-v1-fast")
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--long-steps", type=int, default=0,
                    help="also fit the PointNet on the whole bank for this many steps (default 8 passes, at most 4000)")
    ap.add_argument("--quick", action="store_true", help="a tiny run of every stage (the test suite's)")
    args = ap.parse_args(argv)
    if args.quick:
        args.grasps, args.test_num, args.draws, args.jitters, args.sdf_resolution = 16, 16, 2, 2, 24
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report_path = out / "deepsim_learning.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    if args.stage in ("data", "all"):
        with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
            pool.wait_for_workers(args.local_workers, 60)
            labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
            report["data"] = data_stage(args, out, labels)
        report_path.write_text(json.dumps(report, indent=1))
    if args.stage in ("fit", "all"):
        with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
            pool.wait_for_workers(args.local_workers, 60)
            labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
            report["fit"] = fit_stage(args, out, labels, report_path)
        report_path.write_text(json.dumps(report, indent=1))
        plot(report["fit"], out / "deepsim_learning.png")
        (out / "deepsim_learning_table.md").write_text(table(report["fit"]) + "\n")
        print(table(report["fit"]))
        if args.docs:
            for name in ("deepsim_learning.json", "deepsim_learning.png", "deepsim_learning_table.md"):
                Path(args.docs, name).write_bytes((out / name).read_bytes())


if __name__ == "__main__":
    main()
