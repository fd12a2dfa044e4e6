"""Does DeepSim's gradient, trained into a network's weights, make its predictions more stable at fixed
accuracy? The refinement benchmark: noisy ground-truth grasps at the paper's error level, a refiner
trained with and without DeepSim (trainer/refine.py), the paper's Table 1 columns, Table 3 and Figure 4.

    python benchmarks/refine_gain.py [--out out/refine] [--docs docs] [--quick]
        [--train-num 1500] [--test-num 600] [--seeds 0 1 2] [--warmup-steps 400] [--joint-steps 200]
        [--batch-size 32] [--lambda-s 1] [--noise-x 3] [--skip variants fd tto x3]

1. Grasp sets: ``--train-num`` training grasps of the synthetic generator (seed 0) and ``--test-num``
   held-out ones (seed 1000), their ground truth simulated; the held-out set keeps its
   ground-truth-stable grasps. Saved in ``--out`` and reused.
2. The noise (hand global rotation, finger angles, hand root offset, object rotation and translation) is
   scaled without simulation to the paper's DexYCB base network: MJE 1.12 cm, SMCE 1.7 cm on the held-out
   set; fresh noise every training step, fixed noise (seed 2000) on the held-out set. The calibration and
   the noisy inputs' own table are printed.
3. DeepSim's warm-up (Algorithm 1's stage 1: DeepSim alone on the three label groups of the untrained,
   identity refiner) once per variant, cached in ``--out`` and shared by every arm and seed; its AE on the
   held-out inputs is printed after 5k and 20k labels and at the end (38k labels at the defaults; the
   precondition: AE at most 3 mm).
4. The arms, same seeds, same batches, same number of refiner updates (``--joint-steps``): w/o DeepSim
   (accuracy losses alone), with DeepSim MLP+S (Algorithm 1), for every seed; MLP+T, MLP+RT, LSTM+T and the
   finite-difference gradient (mjd_transitionFD through the object's pose) for the first seed; the main
   pair again at ``--noise-x`` times the noise.
5. The table on the held-out inputs (MJE, SMCE, CP, PD, SD, SR, AE, n), McNemar's exact test on the
   per-sample stable flags and a bootstrap 95% interval of the SR difference against w/o DeepSim;
   Figure 4 (a: simulated SD of the training predictions over steps; b: log gradient norms of FD and
   DeepSim, both per sample and with respect to the object's 6-D pose).
6. Test-time optimisation from the same noisy held-out inputs (a subset): minimise the predicted SD plus a
   proximity term with DeepSim's gradient, with the finite-difference gradient, and with the cross-entropy
   method calling the simulator; SR, SD, distance moved and seconds per sample.

Training labels use ``--train-profile`` (deepsimho-v1-fast by default: the same physics with rigid hand
parts, 98.5% the same stable side as deepsimho-v1, twice as fast); every figure of the table is simulated
with deepsimho-v1. Writes ``refine_gain.json``, ``refine_gain_table.md`` and ``refine_gain_fig4.png`` to ``--out``
and, with ``--docs DIR``, to DIR.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from benchmarks import refinement as rf  # noqa: E402
from benchmarks.refinement import VARIANT_NAMES  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402

BASELINE, MAIN = "w/o DeepSim", "with DeepSim (MLP+S)"
KEYS = ("MJE_cm", "SMCE_cm", "CP_pct", "PD_cm", "SD_cm", "SR_pct", "AE_mm", "AE_aggregate_mm")


def main_name(variant: str, init: str | None) -> str:
    """The main arm's name: its DeepSim, and whether it started from a bank-trained one."""
    return f"with DeepSim ({VARIANT_NAMES[variant]}{', bank-trained' if init else ''})"


def noise_multiple_only(args, setup, base_rc, out: Path, say) -> None:
    """The main pair (first seed) at ``--noise-x`` times the calibrated noise: its own warm-up, both arms,
    the table and McNemar's test, to ``refine_gain_x3.json`` (in ``--out`` and ``--docs``)."""
    t0 = time.perf_counter()
    big = setup.scaled(args.noise_x)
    rows = {"noisy input": rf.evaluate_arm(big, None, "noisy-x")}
    warm = rf.warm_up_states(big, [base_rc], out, say)[base_rc.variant][0]
    for name, arm in ((BASELINE, "none"), (MAIN, "deepsim")):
        r = rf.run_arm(big, replace(base_rc, arm=arm, seed=args.seeds[0]), warm, say)
        rows[name] = rf.evaluate_arm(big, r, f"x{args.noise_x:g}-{name}")
    st = rf.mcnemar(rows[BASELINE]["stable"], rows[MAIN]["stable"])
    st["sr_diff_95"] = rf.bootstrap_sr_diff(rows[BASELINE]["stable"], rows[MAIN]["stable"])
    print(f"\nat {args.noise_x:g}x the noise (seed {args.seeds[0]}):")
    print(rf.format_rows(rows))
    print(f"McNemar p = {st['p_value']:.3g} (gained {st['gained']}, lost {st['lost']}), SR difference 95% "
          f"[{st['sr_diff_95'][0]:+.2f}, {st['sr_diff_95'][1]:+.2f}]; {time.perf_counter() - t0:.0f} s")
    report = {"noise_x": args.noise_x, "seed": args.seeds[0], "wall_s": time.perf_counter() - t0,
              "arms": {k: {kk: v.get(kk) for kk in (*KEYS, "n", "failed")} for k, v in rows.items()},
              "mcnemar": st}
    for d in [out] + ([Path(args.docs)] if args.docs else []):
        d.mkdir(parents=True, exist_ok=True)
        (d / "refine_gain_x3.json").write_text(json.dumps(report, indent=1, default=float) + "\n")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine")
    ap.add_argument("--docs", default=None, help="also write the table, JSON and figure here (e.g. docs)")
    ap.add_argument("--quick", action="store_true", help="a tiny run of every step (the test suite's)")
    ap.add_argument("--train-num", type=int, default=1500)
    ap.add_argument("--test-num", type=int, default=600)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--warmup-steps", type=int, default=400)
    ap.add_argument("--joint-steps", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lambda-s", type=float, default=1.0)
    ap.add_argument("--lr", type=float, default=1e-3, help="the refiner's learning rate")
    ap.add_argument("--noise-x", type=float, default=3.0, help="the noise multiple of the repeated main pair")
    ap.add_argument("--train-profile", default="deepsimho-v1-fast")
    ap.add_argument("--tto-num", type=int, default=64, help="held-out inputs for the test-time optimisation")
    ap.add_argument("--skip", nargs="*", default=[], choices=("variants", "fd", "tto", "x3"))
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--main-variant", default="mlp_s", choices=sorted(VARIANT_NAMES),
                    help="the main arm's DeepSim (a near-field one: point, summary)")
    ap.add_argument("--deepsim-init", default=None,
                    help="start the main arm's DeepSim from this bank-trained checkpoint (benchmarks/deepsim_learning.py)")
    ap.add_argument("--x3-only", action="store_true",
                    help="only the main pair at --noise-x times the noise (first seed); writes refine_gain_x3.json")
    args = ap.parse_args(argv)
    global MAIN
    MAIN = main_name(args.main_variant, args.deepsim_init)
    if args.quick:
        args.train_num, args.test_num, args.seeds = 24, 24, [0]
        args.warmup_steps, args.joint_steps, args.batch_size, args.tto_num = 4, 4, 6, 3
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    say = lambda m: print(m, flush=True)  # noqa: E731
    hidden = [64, 64, 64, 32, 16, 8] if args.quick else [1024, 1024, 1024, 512, 256, 128]
    base_rc = rf.RefineConfig(batch_size=args.batch_size, warmup_steps=args.warmup_steps, joint_steps=args.joint_steps,
                              lambda_s=args.lambda_s, lr=args.lr, deepsim_hidden=hidden,
                              sdf_resolution=24 if args.quick else 48, probe_every=2 if args.quick else 10,
                              variant=args.main_variant, init_checkpoint=args.deepsim_init)
    report = {"config": vars(args), "arms": {}, "stages_s": {}}
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.wait_for_workers(args.local_workers, 60)
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        setup = rf.prepare(out, labels, args.train_num, args.test_num, 0, DEFAULT_OBJECTS[:4] if args.quick else
                           DEFAULT_OBJECTS, get_profile(args.train_profile), get_profile("deepsimho-v1"), say,
                           base_rc.sdf_resolution)
        report["stages_s"]["grasps"] = time.perf_counter() - t_start
        cal = setup.calibration
        say(f"noise calibrated on {len(setup.test)} held-out ground-truth-stable grasps: MJE {cal['MJE_cm']:.2f} cm, "
            f"SMCE {cal['SMCE_cm']:.2f} cm (targets {rf.PAPER_MJE_CM} and {rf.PAPER_SMCE_CM}); "
            f"{json.dumps(setup.noise.to_dict())}")
        report["calibration"] = {**cal, "noise": setup.noise.to_dict(), "n_test": len(setup.test),
                                 "n_train": len(setup.train),
                                 "train_stable_pct": 100 * float(setup.train.gt_stable.mean())}
        if args.x3_only:
            return noise_multiple_only(args, setup, base_rc, out, say)
        rows = {"noisy input": rf.evaluate_arm(setup, None, "noisy")}
        say(rf.format_rows({"noisy input": rows["noisy input"]}))

        # the AE precondition: DeepSim's error on the held-out inputs against the labels it has seen
        ae_cfg = setup.noisy_test
        ae_res = rf.simulate_configs(labels, ae_cfg, setup.table.assets(), setup.hand.topology(), setup.train_profile,
                                     "ae", hand=setup.hand)
        ae_sd = np.array([x.displacement_m if x.status == "ok" else np.nan for x in ae_res])
        clamped = np.minimum(ae_sd[np.isfinite(ae_sd)], 0.2)
        # what DeepSim must beat: the error of one constant prediction (the median) for every input
        report["ae_constant_mm"] = 1e3 * float(np.abs(clamped - np.median(clamped)).mean())
        say(f"AE of one constant prediction (the median SD) on the held-out inputs: {report['ae_constant_mm']:.2f} mm")
        marks = (2 * 3 * args.batch_size,) if args.quick else (5000, 20000)
        others = [] if "variants" in args.skip else [v for v in ("mlp_s", "mlp_t", "mlp_rt", "lstm_t")
                                                        if v != args.main_variant]
        variants = [args.main_variant] + others
        t0 = time.perf_counter()
        states = rf.warm_up_states(setup, [base_rc] + [replace(base_rc, variant=v, init_checkpoint=None) for v in others],
                                   out, say, marks, (ae_cfg, ae_sd))
        warm = {v: states[v][0] for v in variants}
        curves = {v: states[v][1] for v in variants}
        report["stages_s"]["warmups"] = time.perf_counter() - t0
        report["ae_curves"] = curves

        runs, t0 = {}, time.perf_counter()
        for seed in args.seeds:
            for name, rc in ((BASELINE, replace(base_rc, arm="none", seed=seed)),
                             (MAIN, replace(base_rc, arm="deepsim", seed=seed))):
                r = rf.run_arm(setup, rc, warm[args.main_variant], say)
                runs[name, seed] = (r, rf.evaluate_arm(setup, r, f"{name}-{seed}"))
        report["stages_s"]["main_pair"] = time.perf_counter() - t0  # besides the shared warm-up
        first = args.seeds[0]
        t0 = time.perf_counter()
        for v in variants[1:]:
            name = f"with DeepSim ({VARIANT_NAMES[v]})"
            r = rf.run_arm(setup, replace(base_rc, arm="deepsim", variant=v, seed=first, init_checkpoint=None), warm[v],
                           say)
            runs[name, first] = (r, rf.evaluate_arm(setup, r, f"{name}-{first}"))
        if "fd" not in args.skip:
            r = rf.run_arm(setup, replace(base_rc, arm="finite_difference", seed=first), None, say)
            runs["with FD gradient", first] = (r, rf.evaluate_arm(setup, r, f"fd-{first}"))
        report["stages_s"]["other_arms"] = time.perf_counter() - t0

        x3 = {}
        if "x3" not in args.skip:
            t0 = time.perf_counter()
            big = setup.scaled(args.noise_x)
            x3["noisy input"] = rf.evaluate_arm(big, None, "noisy-x")
            w3 = rf.warm_up_states(big, [base_rc], out, say)[args.main_variant][0]
            for name, rc in ((BASELINE, replace(base_rc, arm="none", seed=first)),
                             (MAIN, replace(base_rc, arm="deepsim", seed=first))):
                r = rf.run_arm(big, rc, w3, say)
                x3[name] = rf.evaluate_arm(big, r, f"x3-{name}")
            x3["calibration"] = {"MJE_cm": x3["noisy input"]["MJE_cm"], "SMCE_cm": x3["noisy input"]["SMCE_cm"]}
            report["stages_s"]["x3"] = time.perf_counter() - t0

        tto = None
        if "tto" not in args.skip:
            t0 = time.perf_counter()
            tto = test_time_optimisation(setup, runs[MAIN, first][0], labels, args.tto_num, args.quick, say)
            report["stages_s"]["tto"] = time.perf_counter() - t0

    # ---------------------------------------------------------------------------------------- the table
    table = dict(rows)
    for (name, seed), (_, m) in runs.items():
        table[name if len(args.seeds) == 1 or name not in (BASELINE, MAIN) else f"{name}, seed {seed}"] = m
    for name in (BASELINE, MAIN):
        ms = [m for (n, _), (_, m) in runs.items() if n == name]
        if len(ms) > 1:
            table[f"{name}, mean of {len(ms)}"] = {**{k: mean_of(ms, k) for k in KEYS}, "n": ms[0]["n"],
                                                   "failed": int(sum(m["failed"] for m in ms))}
    stats = {}
    base_flags = {seed: runs[BASELINE, seed][1]["stable"] for seed in args.seeds}
    for (name, seed), (_, m) in runs.items():
        if name == BASELINE:
            continue
        stats[name, seed] = {**rf.mcnemar(base_flags[seed], m["stable"]),
                             "sr_diff_95": rf.bootstrap_sr_diff(base_flags[seed], m["stable"])}
    a = np.concatenate([base_flags[s] for s in args.seeds])
    b = np.concatenate([runs[MAIN, s][1]["stable"] for s in args.seeds])
    main_flags = {s: runs[MAIN, s][1]["stable"] for s in args.seeds}
    pooled = {**rf.mcnemar(a, b), "sr_diff_95": rf.paired_cluster_bootstrap(base_flags, main_flags)}
    print()
    print(rf.format_rows(table))
    print()
    for (name, seed), st in stats.items():
        print(f"{name} vs {BASELINE}, seed {seed}: gained {st['gained']}, lost {st['lost']} stable samples, McNemar "
              f"p = {st['p_value']:.3g}, SR difference 95% [{st['sr_diff_95'][0]:+.2f}, {st['sr_diff_95'][1]:+.2f}]")
    print(f"{MAIN} vs {BASELINE}, all {len(args.seeds)} seeds pooled ({len(a)} pairs): McNemar p = "
          f"{pooled['p_value']:.3g}, SR difference 95% [{pooled['sr_diff_95'][0]:+.2f}, {pooled['sr_diff_95'][1]:+.2f}]")
    if x3:
        print(f"\nat {args.noise_x:g}x the noise:")
        print(rf.format_rows({k: v for k, v in x3.items() if k != "calibration"}))
        st = rf.mcnemar(x3[BASELINE]["stable"], x3[MAIN]["stable"])
        x3["mcnemar"] = st
        print(f"McNemar p = {st['p_value']:.3g} (gained {st['gained']}, lost {st['lost']})")
    if tto:
        print("\ntest-time optimisation (object pose) from the noisy held-out inputs:")
        print(format_tto(tto))
    checks = targets(table, args.seeds, pooled)
    for k, ok in checks.items():
        print(f"  {'met' if ok else 'NOT met'}: {k}")
    wall = time.perf_counter() - t_start
    print(f"wall time {wall / 60:.1f} min on {args.local_workers} local workers; stages (s): "
          + ", ".join(f"{k} {v:.0f}" for k, v in report["stages_s"].items()))

    # ---------------------------------------------------------------------------------------- files
    report["arms"] = {}
    for name, m in table.items():
        arm = {k: m.get(k) for k in KEYS}
        arm.update(n=m.get("n"), failed=m.get("failed"), excluded=m.get("excluded", 0))
        key = arm_of(name)
        seeds = [s for (n, s) in runs if n == key]
        arm["seeds"] = [int(name.rsplit(" ", 1)[1])] if ", seed" in name else seeds
        if key != BASELINE and key != "noisy input":
            if ", seed" in name:
                st = stats[key, int(name.rsplit(" ", 1)[1])]
            elif (key, first) in stats and len(args.seeds) == 1:
                st = stats[key, first]
            elif key == MAIN:
                st = pooled
            else:
                st = stats.get((key, first))
            if st:
                arm.update(p_value=st["p_value"], sr_diff_95=st["sr_diff_95"], gained=st["gained"], lost=st["lost"])
        report["arms"][name] = arm
    report["pooled_main_pair"] = pooled
    report["checks"] = checks
    report["wall_s"] = wall
    if x3:
        report["x3"] = {k: ({kk: v.get(kk) for kk in (*KEYS, "n", "failed")} if k not in ("calibration", "mcnemar")
                            else v) for k, v in x3.items()}
    if tto:
        report["tto"] = tto
    fig4 = figure4(runs, MAIN, BASELINE, first, out / "refine_gain_fig4.png")
    report["figure4"] = fig4
    text = json.dumps(report, indent=2, default=float)
    md = markdown(report, table)
    for d in [out] + ([Path(args.docs)] if args.docs else []):
        d.mkdir(parents=True, exist_ok=True)
        (d / "refine_gain.json").write_text(text + "\n")
        (d / "refine_gain_table.md").write_text(md)
        if d != out:
            (d / "refine_gain_fig4.png").write_bytes((out / "refine_gain_fig4.png").read_bytes())
    print(f"wrote {out / 'refine_gain.json'}, {out / 'refine_gain_table.md'}, {out / 'refine_gain_fig4.png'}")


def arm_of(row: str) -> str:
    """The arm a table row belongs to: its name without ", seed N" or ", mean of N" (an arm's own name may
    hold commas: "with DeepSim (PointNet, bank-trained)")."""
    return re.sub(r", (seed \d+|mean of \d+)$", "", row)


def mean_of(ms, k):
    v = [m[k] for m in ms if m.get(k) is not None]
    return float(np.mean(v)) if v else None


def targets(table: dict, seeds, pooled) -> dict:
    key = (lambda n: n) if len(seeds) == 1 else (lambda n: f"{n}, mean of {len(seeds)}")
    b, d = table[key(BASELINE)], table[key(MAIN)]
    checks = {
        "SR up by >= 4.3 points": d["SR_pct"] - b["SR_pct"] >= 4.3,
        "paired p < 0.05, SR up": pooled["p_value"] < 0.05 and pooled["gained"] > pooled["lost"],
        "SD down by >= 0.3 cm": b["SD_cm"] - d["SD_cm"] >= 0.3,
        "CP not lower": d["CP_pct"] >= b["CP_pct"],
        "MJE at most 5% worse": d["MJE_cm"] <= 1.05 * b["MJE_cm"],
        "SMCE at most 5% worse": d["SMCE_cm"] <= 1.05 * b["SMCE_cm"],
        "DeepSim AE <= 3 mm": d.get("AE_mm") is not None and d["AE_mm"] <= 3.0,
    }
    arms = {n: m for n, m in table.items() if n.startswith("with DeepSim (") and ", seed" not in n
            and "mean of" not in n and m.get("AE_mm") is not None}
    if len(arms) > 1:
        best_ae = min(arms, key=lambda n: arms[n]["AE_mm"])
        best_gain = max(arms, key=lambda n: arms[n]["SR_pct"])
        checks[f"Table 3 order: lowest AE ({best_ae}) gives the largest SR ({best_gain})"] = best_ae == best_gain
    return checks


# ------------------------------------------------------------------------------------------ test-time optimisation


def test_time_optimisation(setup, r, labels, num, quick, say) -> dict:
    """Move each noisy held-out input's object (6-D pose) to minimise SD + a proximity term, three ways."""
    from benchmarks.refinement import Config, posed, simulate_configs
    from trainer.deepsim.stability import predicted_sd

    n = min(num, len(setup.test))
    sub = setup.noisy_test.select(slice(0, n))
    with torch.no_grad():
        verts, root, _ = posed(r, sub)
    objects, topo = setup.table.assets(), setup.hand.topology()
    train_p, eval_p = setup.train_profile, setup.eval_profile
    scale_m = 0.01  # proximity: a 1 cm move costs 1 cm of SD; a rotation counts as the arc at 5 cm

    def moved(d: torch.Tensor) -> Config:
        from trainer.hand.lbs import axis_angle_to_matrix

        return Config(sub.rot, sub.betas, sub.trans, sub.obj_rot @ axis_angle_to_matrix(d[:, 3:]),
                      sub.obj_trans + d[:, :3], sub.obj_index)

    def proximity(d):
        return ((d[:, :3] ** 2).sum(1) + ((0.05 * d[:, 3:]) ** 2).sum(1)) / scale_m

    def simulate(d, profile, tag, gradient=False):
        return simulate_configs(labels, moved(d), objects, topo, profile, tag, verts=verts, gradient=gradient)

    out = {}
    # DeepSim's gradient (no simulator in the loop)
    t0 = time.perf_counter()
    d = torch.zeros(n, 6, requires_grad=True)
    opt = torch.optim.Adam([d], lr=1e-3)
    for _ in range(10 if quick else 100):
        c = moved(d)
        sd_hat = predicted_sd(r.deepsim, r.features, verts, root, c.obj_rot, c.obj_trans, c.obj_index)
        loss = (sd_hat + proximity(d)).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    out["DeepSim gradient"] = (d.detach(), time.perf_counter() - t0)
    # the simulator's finite-difference gradient, one FD job per sample and iteration
    t0 = time.perf_counter()
    d = torch.zeros(n, 6)
    for it in range(2 if quick else 10):
        res = simulate(d, train_p, f"tto-fd-{it}", gradient=True)
        g = torch.tensor(np.stack([x.grad_obj if x.grad_obj is not None else np.zeros(6) for x in res]),
                         dtype=torch.float32)
        dd = d.clone().requires_grad_(True)
        (gp,) = torch.autograd.grad(proximity(dd).sum(), [dd])
        d = d - 0.005 * torch.nn.functional.normalize(g + gp, dim=1) * (g + gp).norm(dim=1, keepdim=True).clamp(max=1)
    out["FD gradient"] = (d, time.perf_counter() - t0)
    # the cross-entropy method: the simulator's SD itself, no gradient: the product's search
    # (trainer/refine/search.py; its object turns about the object's centre in the camera frame), object moves
    t0 = time.perf_counter()
    from trainer.refine import SearchOptions
    from trainer.refine.search import Rows, search

    rows = Rows.of(verts.double().numpy(), None, sub.obj_rot.double().numpy(), sub.obj_trans.double().numpy(),
                   [setup.table.models[int(i)] for i in sub.obj_index], sub.obj_index.numpy())
    found = search(labels, rows, topo, SearchOptions(budget=8 if quick else 128, moves="object", profile=train_p.name,
                                                     score_profile=eval_p.name))
    out["cross-entropy method (simulator)"] = (torch.tensor(found["d"]), time.perf_counter() - t0, found["after"])

    report = {"n": n}
    for name, d0 in (("noisy input", (torch.zeros(n, 6), 0.0)), *out.items()):
        d, secs = d0[:2]
        res = d0[2] if len(d0) > 2 else simulate(d, eval_p, f"tto-eval-{name}")  # the search scored its own answers
        sd = np.array([x.displacement_m if x.status == "ok" else eval_p.sd_cap_m for x in res])
        report[name] = {"SR_pct": 100 * float((sd < eval_p.stable_threshold_m).mean()), "SD_cm": 100 * float(sd.mean()),
                        "moved_mm": 1e3 * float(d[:, :3].norm(dim=1).mean()),
                        "turned_deg": float(np.degrees(float(d[:, 3:].norm(dim=1).mean()))),
                        "s_per_sample": secs / n}
        say(f"  tto {name}: SR {report[name]['SR_pct']:.1f}%, {report[name]['s_per_sample']:.3f} s per sample")
    t0 = time.perf_counter()
    with torch.no_grad():
        rf.refine(r, sub)
    report["refiner forward, s per sample"] = (time.perf_counter() - t0) / n
    return report


def format_tto(t: dict) -> str:
    lines = [f"{'method':<36}{'SR (%)':>9}{'SD (cm)':>9}{'moved (mm)':>12}{'turned (deg)':>14}{'s/sample':>10}"]
    for name, m in t.items():
        if isinstance(m, dict):
            lines.append(f"{name:<36}{m['SR_pct']:>9.2f}{m['SD_cm']:>9.2f}{m['moved_mm']:>12.2f}{m['turned_deg']:>14.2f}"
                         f"{m['s_per_sample']:>10.3f}")
    lines.append(f"(n = {t['n']}; the refiner's forward pass: {t['refiner forward, s per sample']:.5f} s per sample)")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ figure 4 and markdown


def figure4(runs, main, base, seed, path: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    curves = {}
    for label, key in (("base (w/o DeepSim)", base), ("FD", "with FD gradient"), ("DeepSim (MLP+S)", main)):
        if (key, seed) in runs:
            pts = runs[key, seed][0].probe_sd
            if pts:
                x, y = zip(*pts)
                curves[label] = {"step": list(x), "sd_cm": list(y)}
                k = max(1, len(y) // 30)
                ys = np.convolve(y, np.ones(k) / k, mode="valid") if len(y) >= k else np.asarray(y)
                axes[0].plot(np.asarray(x)[: len(ys)], ys, label=label, lw=1.5)
    axes[0].set_xlabel("training step")
    axes[0].set_ylabel("simulated SD of the training predictions (cm)")
    axes[0].set_title("(a) stability of the predictions during training")
    norms = {}
    for label, key in (("FD", "with FD gradient"), ("DeepSim (MLP+S)", main)):
        if (key, seed) in runs and runs[key, seed][0].grad_norms:
            raw = np.asarray(runs[key, seed][0].grad_norms, dtype=np.float64)
            with np.errstate(divide="ignore", over="ignore"):
                g = np.log10(np.clip(raw, 1e-8, None))
            finite = np.isfinite(g)
            norms[label] = {"median_log10": float(np.median(g[finite])) if finite.any() else None,
                            "p95_log10": float(np.percentile(g[finite], 95)) if finite.any() else None,
                            "n": len(g), "not_finite": int((~finite).sum())}
            g = g[finite]
            axes[1].hist(g, bins=40, histtype="step", lw=1.5, label=label, density=True)
    axes[1].set_xlabel("log10 |dSD/d(object pose)| per sample")
    axes[1].set_title("(b) gradient norms")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return {"sd_curves": curves, "grad_norms": norms}


def markdown(report: dict, table: dict) -> str:
    cols = [("MJE_cm", "MJE (cm)"), ("SMCE_cm", "SMCE (cm)"), ("CP_pct", "CP (%)"), ("PD_cm", "PD (cm)"),
            ("SD_cm", "SD (cm)"), ("SR_pct", "SR (%)"), ("AE_mm", "AE (mm)"), ("AE_aggregate_mm", "AE agg. (mm)"),
            ("n", "n"), ("failed", "failed")]
    lines = ["| arm | " + " | ".join(h for _, h in cols) + " | McNemar p | SR diff 95% |",
             "|---" * (len(cols) + 3) + "|"]
    for name, arm in report["arms"].items():
        cells = ["-" if arm.get(k) is None else (str(arm[k]) if isinstance(arm[k], int) else f"{arm[k]:.2f}")
                 for k, _ in cols]
        p = f"{arm['p_value']:.3g}" if "p_value" in arm else "-"
        ci = f"[{arm['sr_diff_95'][0]:+.2f}, {arm['sr_diff_95'][1]:+.2f}]" if "sr_diff_95" in arm else "-"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {p} | {ci} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
