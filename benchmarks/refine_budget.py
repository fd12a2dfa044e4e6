"""The refinement's budget curve: SR after, and the gain, against simulations per sample, for each thing
the search may move, without and with the default surrogate screening its candidates.

    python benchmarks/refine_budget.py [--out out/refine_budget] [--bank out/bank] [--docs docs]
        [--budgets 8 16 32 64 128 256] [--seeds 0 1 2] [--moves object object+root object+root+fingers]
        [--noise-scale 1] [--quick]

1. The refinement benchmark's held-out inputs: its 348 ground-truth-stable held-out grasps (seed 1000;
   read from ``--bank``, the DeepSim bank's data stage, which made them, else made here), the noise
   calibrated to the paper's DexYCB base network (MJE 1.12 cm, SMCE 1.70 cm), one draw per ``--seeds``
   (2000 + seed, the draws benchmarks/refine_search.py uses), as PREDICTIONS with the hand's articulation.
2. Every setting: ``trainer.refine.refine_predictions`` at each budget (simulations per sample in
   all, both profiles: deepsimho-v1-fast drives, deepsimho-v1 scores the input and the finalists), for
   each move set, without a surrogate and with ``--surrogate`` (default: the shipped one).
3. Per run: SR, MJE and SMCE before and after, gained and lost, wall seconds and core-seconds per sample
   on ``--local-workers`` local workers (the surrogate's features and forward included: they run in this
   process, beside the workers).

Each run is kept as it finishes (``--out``/runs.jsonl) and not redone: the benchmark resumes where it was
stopped, and the label cache (``--out``/labels.sqlite) answers what a cut-short run had simulated. Writes
``refine_budget.json`` (the named keys per run, noise x1), ``refine_budget_x<k>.json`` for other noise
scales, ``refine_budget_runs.json`` (every figure), ``refine_budget_table.md`` and ``refine_budget.png``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from trainer.training.batches import ObjectTable  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.evaluation.evaluate import accuracy_metrics, simulate  # noqa: E402
from trainer.hand import load_hand  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.data import grasp_sets as gsets  # noqa: E402
from trainer.labels import configs as rc  # noqa: E402
from benchmarks.refinement import experiment as rx  # noqa: E402
from trainer.deepsim.noise import Noise, calibrate  # noqa: E402
from trainer.evaluation.predictions import topology, with_rest_pose  # noqa: E402
from trainer.refine import SearchOptions, refine_predictions  # noqa: E402
from trainer.labels.jobs import stable_flags  # noqa: E402

KEYS = ("moves", "surrogate", "start", "sims_per_sample", "n", "SR_before_pct", "SR_after_pct", "MJE_before_cm", "MJE_after_cm",
        "SMCE_before_cm", "SMCE_after_cm", "gained", "lost", "s_per_sample")


def aggregate(runs: list[dict]) -> list[dict]:
    """One row per (noise scale, moves, surrogate, budget): means over the noise draws, gained and lost
    summed, the gain's spread over draws."""
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["noise_scale"], r["moves"], r["surrogate"], start_of(r), r["sims_per_sample"]), []).append(r)
    rows = []
    for (scale, moves, sur, start, sims), rs in sorted(groups.items(), key=lambda kv: (
            kv[0][0], MOVE_ORDER.index(kv[0][1]) if kv[0][1] in MOVE_ORDER else 9, kv[0][2], kv[0][3], kv[0][4])):
        m = lambda k: float(np.mean([r[k] for r in rs]))  # noqa: E731
        gains = [r["SR_after_pct"] - r["SR_before_pct"] for r in rs]
        rows.append({"noise_scale": scale, "moves": moves, "surrogate": sur, "start": start, "sims_per_sample": sims,
                     "draws": len(rs),
                     "n": sum(r["n"] for r in rs), **{k: m(k) for k in KEYS[5:11]}, "gain_pts": float(np.mean(gains)),
                     "gain_sd": float(np.std(gains, ddof=1)) if len(rs) > 1 else None,
                     "gained": sum(r["gained"] for r in rs), "lost": sum(r["lost"] for r in rs),
                     "s_per_sample": m("s_per_sample"), "core_s_per_sample": m("core_s_per_sample")})
    return rows


MOVE_ORDER = ("object", "object+root", "object+fingers", "object+root+fingers")


def start_of(r: dict) -> str:
    """Where a run's search started: "input", or "deepsim" (DeepSim's descent first; alone at 0 simulations).
    Runs kept before the key existed started from the input."""
    return r.get("start", "input")


def table_md(rows: list[dict]) -> str:
    head = ("| noise | moves | surrogate | start | sims/sample | draws x n | SR before | SR after | gain (pts) | gained / lost | "
            "MJE (cm) | SMCE (cm) | s/sample | core-s/sample |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        sd = f" (sd {r['gain_sd']:.1f})" if r["gain_sd"] is not None else ""
        lines.append(f"| x{r['noise_scale']:g} | {r['moves']} | {'yes' if r['surrogate'] else 'no'} | {r['start']} | "
                     f"{r['sims_per_sample']:.0f} | {r['draws']} x {r['n'] // r['draws']} | {r['SR_before_pct']:.1f} | {r['SR_after_pct']:.1f} | "
                     f"{r['gain_pts']:+.1f}{sd} | {r['gained']} / {r['lost']} | {r['MJE_before_cm']:.3f} -> "
                     f"{r['MJE_after_cm']:.3f} | {r['SMCE_before_cm']:.3f} -> {r['SMCE_after_cm']:.3f} | "
                     f"{r['s_per_sample']:.3f} | {r['core_s_per_sample']:.3f} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scales = sorted({r["noise_scale"] for r in rows})
    fig, axes = plt.subplots(1, len(scales), figsize=(7 * len(scales), 4.8), squeeze=False)
    zero_x = 4  # where the runs of no simulation sit on the log axis
    for ax, scale in zip(axes[0], scales):
        for c, moves in enumerate(MOVE_ORDER):
            for sur, start in ((False, "input"), (True, "input"), (True, "deepsim")):
                rs = [r for r in rows if r["noise_scale"] == scale and r["moves"] == moves and r["surrogate"] == sur
                      and r["start"] == start and r["sims_per_sample"] > 0]
                if rs:
                    ax.plot([r["sims_per_sample"] for r in rs], [r["SR_after_pct"] for r in rs],
                            {"input": "o-" if sur else "s--", "deepsim": "^:"}[start], color=f"C{c}",
                            label=f"{moves}{', surrogate' if sur else ''}{', DeepSim first' if start == 'deepsim' else ''}")
            zero = [r for r in rows if r["noise_scale"] == scale and r["moves"] == moves and r["sims_per_sample"] == 0]
            if zero:
                ax.plot([zero_x], [zero[0]["SR_after_pct"]], "*", ms=12, color=f"C{c}", label=f"{moves}, DeepSim alone")
        before = [r["SR_before_pct"] for r in rows if r["noise_scale"] == scale]
        if before:
            ax.axhline(np.mean(before), color="k", lw=1, ls=":", label="the input")
        ax.set(xscale="log", xlabel="simulations per sample (both profiles; 0: DeepSim alone, nothing simulated)",
               ylabel="SR after (%)", title=f"trainer refine on 348 held-out noisy inputs, noise x{scale:g}")
        ax.set_xticks([zero_x, 8, 16, 32, 64, 128, 256], ["0", "8", "16", "32", "64", "128", "256"])
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_reports(runs: list[dict], dirs: list[Path], plot_it: bool = False) -> None:
    rows = aggregate(runs)
    paired = paired_starts(runs)
    if plot_it:
        for c in paired:
            say(f"DeepSim first against the input's search, {c['moves']}, {c['sims_per_sample']:.0f} simulations, draws "
                f"{c['draws']}: SR {c['SR_input_start_pct']:.1f} -> {c['SR_deepsim_start_pct']:.1f}% ({c['gained']} gained, "
                f"{c['lost']} lost, p = {c['p_value']:.2g}, 95% [{c['sr_diff_95'][0]:+.1f}, {c['sr_diff_95'][1]:+.1f}])")
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        for scale in sorted({r["noise_scale"] for r in runs}):
            name = "refine_budget.json" if scale == 1 else f"refine_budget_x{scale:g}.json"
            entries = [{k: start_of(r) if k == "start" else r[k] for k in KEYS} for r in runs if r["noise_scale"] == scale]
            (d / name).write_text(json.dumps(entries, indent=1, default=float) + "\n")
        (d / "refine_budget_runs.json").write_text(json.dumps({"runs": runs, "table": rows, "paired_starts": paired},
                                                              indent=1, default=float) + "\n")
        (d / "refine_budget_table.md").write_text(table_md(rows))
        if plot_it and rows:
            plot(rows, d / "refine_budget.png")


def write_rounds(runs: list[dict], dirs: list[Path]) -> None:
    """The rounds study: one row per run, every figure, and its table."""
    head = ("| noise | draw | moves | surrogate | sims/sample | rounds | n | SR before | SR after | gain (pts) | "
            "gained / lost | p | MJE (cm) | SMCE (cm) | kept input | s/sample |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    order = lambda r: (r["noise_scale"], -hand_scale_of(r), r["noise_draw"], MOVE_ORDER.index(r["moves"]),  # noqa: E731
                       r["surrogate"], r["sims_per_sample"], r["rounds"])
    for r in sorted(runs, key=order):
        hs = hand_scale_of(r)
        lines.append(f"| x{r['noise_scale']:g}{'' if hs == r['noise_scale'] else f' (hand x{hs:g})'} | {r['noise_draw']} | {r['moves']} | {'yes' if r['surrogate'] else 'no'} | "
                     f"{r['sims_per_sample']:.0f} | {r['rounds']} | {r['n']} | {r['SR_before_pct']:.1f} | "
                     f"{r['SR_after_pct']:.1f} | {r['SR_after_pct'] - r['SR_before_pct']:+.1f} | {r['gained']} / {r['lost']} | "
                     f"{r['p_value']:.2g} | {r['MJE_before_cm']:.3f} -> {r['MJE_after_cm']:.3f} | {r['SMCE_before_cm']:.3f} -> "
                     f"{r['SMCE_after_cm']:.3f} | {r['kept_input']} | {r['s_per_sample']:.3f} |")
    checks = rounds_rule_check(runs)
    lines += ["", "The rounds rule (trainer/refine/options.py) against the rounds measured at each budget it decides:", ""]
    lines += [c["line"] for c in checks]
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        (d / "refine_rounds.json").write_text(json.dumps(sorted(runs, key=order), indent=1, default=float) + "\n")
        (d / "refine_rounds_table.md").write_text("\n".join(lines) + "\n")
        (d / "refine_rounds_check.json").write_text(json.dumps(checks, indent=1, default=float) + "\n")


def rounds_rule_check(runs: list[dict]) -> list[dict]:
    """Per (noise, draw, moves, surrogate, budget) with two or more round counts measured: the rounds the
    default rule picks, its SR, the best measured, and whether the rule's pick is the best (``ok``); a rule
    whose pick was not measured says so. The check the issue asks of every default the search picks by budget."""
    groups: dict[tuple, dict[int, float]] = {}
    for r in runs:
        key = (r["noise_scale"], hand_scale_of(r), r["noise_draw"], r["moves"], r["surrogate"], round(r["sims_per_sample"]))
        groups.setdefault(key, {})[r["rounds"]] = r["SR_after_pct"]
    out = []
    for (scale, hand_scale, draw, moves, sur, budget), by in sorted(
            groups.items(), key=lambda kv: (kv[0][0], -kv[0][1], kv[0][2], MOVE_ORDER.index(kv[0][3]), kv[0][4], kv[0][5])):
        if len(by) < 2:
            continue
        rule = SearchOptions(budget=budget, moves=moves).n_rounds
        best = max(by, key=by.get)
        ok = rule in by and by[rule] >= by[best]
        where = "; ".join(f"{k} round(s) {v:.1f}%" for k, v in sorted(by.items()))
        verdict = ("not measured" if rule not in by else "ok: the best measured" if ok
                   else f"WORSE by {by[best] - by[rule]:.1f} points than {best} round(s)")
        out.append({"noise_scale": scale, "hand_noise_scale": hand_scale, "noise_draw": draw, "moves": moves,
                    "surrogate": sur, "budget": budget,
                    "rule_rounds": rule, "SR_by_rounds": {str(k): v for k, v in sorted(by.items())},
                    "best_rounds": best, "ok": bool(ok),
                    "line": f"- x{scale:g}{'' if hand_scale == scale else f' (the hand x{hand_scale:g})'} draw {draw}, {moves}, {'with' if sur else 'without'} the surrogate, {budget} "
                            f"simulations: the rule picks {rule} round(s): {verdict} ({where})"})
    return out


def say(m: str) -> None:
    print(m, flush=True)


def held_out(out: Path, bank: Path, labels, quick: bool):
    """(hand, table, ground-truth-stable held-out grasps, calibrated noise)."""
    hand = load_hand("procedural")
    objects = DEFAULT_OBJECTS[:4] if quick else DEFAULT_OBJECTS
    num = 12 if quick else 600
    name = f"grasps-test-{num}-seed{rx.HELDOUT_SEED_OFFSET}.npz"
    path = bank / name if (bank / name).is_file() else out / name
    if not path.is_file():
        gsets.make_grasps(num, rx.HELDOUT_SEED_OFFSET, objects, hand, labels, get_profile("deepsimho-v1")).save(path)
    test = gsets.GraspSet.load(path)
    table = ObjectTable(objects, None, 24 if quick else 48)
    test.obj_index = np.array([table.names.index(test.names[i]) for i in test.obj_index])
    test.names = table.names
    test = test.subset(np.flatnonzero(test.gt_stable))
    noise_path, bank_cal = out / "noise.json", bank / f"calibration-{num}.json"
    if noise_path.is_file():
        noise = Noise(**json.loads(noise_path.read_text()))
    elif bank_cal.is_file():  # the bank's data stage calibrated it on the same grasps
        noise = Noise(**json.loads(bank_cal.read_text())["noise"])
        noise_path.write_text(json.dumps(noise.to_dict()))
    else:  # calibrated once (it takes minutes), as experiment.prepare calibrates it
        gt = rc.Config.of_grasps(test, hand)
        noise, _ = calibrate(Noise(), hand, table, gt, rx.PAPER_MJE_CM, rx.PAPER_SMCE_CM, rx.NOISE_SEED)
        noise_path.write_text(json.dumps(noise.to_dict()))
    return hand, table, test, noise


def predictions(hand, table, test, noise: Noise, seed: int) -> dict:
    """The noisy inputs of one draw as a PREDICTIONS dict with the ground truth and the articulation."""
    gt, noisy = rx.held_out_inputs(test, hand, noise, rx.NOISE_SEED + seed)
    return rx.predictions_of(type("S", (), {"hand": hand, "table": table}), noisy, gt, articulation=True)


def run_key(r: dict) -> tuple:
    return (r["noise_scale"], r["noise_draw"], r["moves"], r["surrogate"], start_of(r), r["sims_per_sample"],
            hand_scale_of(r))


def hand_scale_of(r: dict) -> float:
    """The scale of the hand's articulation noise of a run (the noise scale, unless the rounds study set it)."""
    return r.get("hand_noise_scale", r["noise_scale"])


def run_one(pred: dict, labels, table, opts: SearchOptions, surrogate) -> dict:
    """One setting on one draw. At a budget of 0 the refinement runs with no label service at all (DeepSim's
    descent alone, as ``trainer refine --budget 0`` without workers) and its raw answers are then scored
    apart, input and answer under the scoring profile: the honest figure of no simulation (with workers the
    command would also keep the input where the answer scores worse, at 2 simulations a sample)."""
    before = accuracy_metrics(pred, table)
    t0, c0 = time.perf_counter(), _cpu_s()
    res = refine_predictions(pred, None if opts.budget == 0 else labels, table, opts, surrogate=surrogate)
    wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
    after = accuracy_metrics(res.predictions, table)
    s, rep = res.summary, res.report
    n = s["n"]
    if opts.budget == 0:
        prof = get_profile(opts.score_profile)
        stable_before, stable_after = (stable_flags(simulate(labels, p, topology(with_rest_pose(p)[0]), table, prof))
                                       for p in (pred, res.predictions))
        sims = 0.0
    else:
        stable_before, stable_after, sims = rep["stable_before"], rep["stable_after"], float(rep["simulations"].mean())
    st = rx.mcnemar(stable_before, stable_after)
    return {"moves": opts.moves, "surrogate": surrogate is not None, "start": opts.starts_from, "sims_per_sample": sims,
            "n": n, "SR_before_pct": 100 * float(np.mean(stable_before)), "SR_after_pct": 100 * float(np.mean(stable_after)),
            "MJE_before_cm": before["MJE_cm"], "MJE_after_cm": after["MJE_cm"], "SMCE_before_cm": before["SMCE_cm"],
            "SMCE_after_cm": after["SMCE_cm"], "gained": st["gained"], "lost": st["lost"], "s_per_sample": wall / n,
            # beyond the named keys (refine_budget_runs.json): the paired test, the cores, what moved
            "p_value": st["p_value"], "core_s_per_sample": cpu / n, "obj_moved_mm": s["obj_moved_mm"],
            "hand_moved_mm": s["hand_moved_mm"], "joints_moved_mm": s["joints_moved_mm"],
            "fingers_curl_deg": s["fingers_curl_deg"], "kept_input": s["kept_input"],
            "profiles_disagree_pct": s["profiles_disagree_pct"], "surrogate_stats": s["surrogate"],
            "predicted_SD_before_cm": s["predicted_SD_before_cm"], "predicted_SD_after_cm": s["predicted_SD_after_cm"],
            "descent_s_per_sample": s["descent_s_per_sample"], "options": s["options"],
            # per sample, for the paired comparisons of two settings on the same draw
            "stable_before_flags": flags(stable_before), "stable_after_flags": flags(stable_after)}


def flags(a) -> str:
    return "".join("1" if x else "0" for x in np.asarray(a, bool))


def paired_starts(runs: list[dict]) -> list[dict]:
    """DeepSim first against the search from the input (both screened), at each budget where the same
    draws have both with their per-sample flags: McNemar's exact test pooled over the draws and the
    cluster bootstrap's 95% interval of the SR difference."""
    by: dict[tuple, dict[str, dict[int, np.ndarray]]] = {}
    for r in runs:
        if r["surrogate"] and r["sims_per_sample"] > 0 and "stable_after_flags" in r:
            key = (r["noise_scale"], r["moves"], r["sims_per_sample"])
            by.setdefault(key, {}).setdefault(start_of(r), {})[r["noise_draw"]] = np.array(
                [c == "1" for c in r["stable_after_flags"]])
    out = []
    for (scale, moves, sims), arms in sorted(by.items(), key=lambda kv: (kv[0][0], MOVE_ORDER.index(kv[0][1]), kv[0][2])):
        draws = sorted(set(arms.get("input", {})) & set(arms.get("deepsim", {})))
        if not draws:
            continue
        st = rx.pooled_mcnemar({d: arms["input"][d] for d in draws}, {d: arms["deepsim"][d] for d in draws})
        sr = lambda a: 100 * float(np.mean([a[d].mean() for d in draws]))  # noqa: E731
        out.append({"noise_scale": scale, "moves": moves, "sims_per_sample": sims, "draws": draws,
                    "SR_input_start_pct": sr(arms["input"]), "SR_deepsim_start_pct": sr(arms["deepsim"]), **st})
    return out


def _cpu_s() -> float:
    """CPU seconds so far of this process and every process under it (the local workers), from /proc:
    what a run costs in core-seconds, the surrogate's features and forward included."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            stats[int(d.name)] = (int(f[1]), (int(f[11]) + int(f[12])) / tick)  # ppid, utime + stime
    tree, total, frontier = {os.getpid()}, 0.0, [os.getpid()]
    while frontier:
        p = frontier.pop()
        total += stats.get(p, (0, 0.0))[1]
        kids = [c for c, (pp, _) in stats.items() if pp == p and c not in tree]
        tree.update(kids)
        frontier += kids
    return total


# The allocation study (--design): which choices matter, on the first third of the first draw's inputs
DESIGN = [  # (name, budget, surrogate?, options)
    ("one round, random", 16, False, {}),
    ("two rounds, random", 16, False, {"rounds": 2, "elite": 2}),
    ("screen 32", 16, True, {"screen": 32}),
    ("screen 128", 16, True, {"screen": 128}),
    ("screen 512", 16, True, {"screen": 512}),
    ("screen 128, spread x1.5", 16, True, {"screen": 128, "screen_spread": 1.5}),
    ("screen 128, spread x2", 16, True, {"screen": 128, "screen_spread": 2.0}),
    ("screen 128, class head", 16, True, {"screen": 128, "screen_by": "stable"}),
    ("screen 512, class head", 16, True, {"screen": 512, "screen_by": "stable"}),
    ("one round, random", 32, False, {}),
    ("two rounds, random", 32, False, {"rounds": 2}),
    ("screen 128, one round", 32, True, {}),
    ("screen 128, two rounds", 32, True, {"rounds": 2}),
    ("one round, random", 64, False, {"rounds": 1}),
    ("three rounds, random", 64, False, {"rounds": 3}),
    ("screen 128, one round", 64, True, {"rounds": 1}),
    ("screen 128, three rounds", 64, True, {"rounds": 3}),
]


def design_study(out: Path, pred: dict, labels, table, surrogate, n: int, docs: Path | None) -> None:
    path = out / "design.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    done = {(r["name"], r["budget"]) for r in rows}
    sub = {k: (v[:n] if isinstance(v, np.ndarray) and v.ndim and len(v) == len(pred["obj_name"]) else v)
           for k, v in pred.items()}
    for name, budget, sur, kw in DESIGN:
        if (name, budget) in done:
            continue
        r = run_one(sub, labels, table, SearchOptions(budget=budget, seed=0, **kw), surrogate if sur else None)
        r.update(name=name, budget=budget)
        rows.append(r)
        with open(path, "a") as f:
            f.write(json.dumps(r, default=float) + "\n")
        say(f"  design {name:<28} {budget:>3} sims: SR {r['SR_before_pct']:.1f} -> {r['SR_after_pct']:.1f}% "
            f"({r['gained']} gained, {r['lost']} lost), {r['s_per_sample']:.3f} s per sample")
    head = "| budget | setting | n | SR before | SR after | gain (pts) | gained / lost | surrogate AE on the simulated (mm) | simulated fast-stable | s/sample |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in sorted(rows, key=lambda r: (r["budget"], [d[0] for d in DESIGN].index(r["name"]))):
        st = r["surrogate_stats"] or {}
        lines.append(f"| {r['budget']} | {r['name']} | {r['n']} | {r['SR_before_pct']:.1f} | {r['SR_after_pct']:.1f} | "
                     f"{r['SR_after_pct'] - r['SR_before_pct']:+.1f} | {r['gained']} / {r['lost']} | "
                     f"{st.get('AE_mm', float('nan')):.1f} | {st.get('simulated_stable_pct', float('nan')):.1f}% | "
                     f"{r['s_per_sample']:.3f} |")
    md = "\n".join(lines) + "\n"
    print(md)
    for d in [out] + ([docs] if docs else []):
        (d / "refine_budget_design.md").write_text(md)
        (d / "refine_budget_design.json").write_text(json.dumps(rows, indent=1, default=float) + "\n")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine_budget")
    ap.add_argument("--bank", default="out/bank", help="the DeepSim bank's folder, whose held-out grasps to reuse")
    ap.add_argument("--docs", default=None)
    ap.add_argument("--budgets", type=int, nargs="+", default=[8, 16, 32, 64, 128, 256])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--moves", nargs="+", default=["object", "object+root", "object+root+fingers"])
    ap.add_argument("--surrogate", default="default")
    ap.add_argument("--arms", choices=("both", "with", "without"), default="both",
                    help="the search with the surrogate, without it, or both (the costly budgets one arm at a time)")
    ap.add_argument("--noise-scale", type=float, default=1.0)
    ap.add_argument("--hand-noise-scale", type=float, default=None,
                    help="with --rounds: the hand articulation's noise scale apart (0: the object's pose and the "
                         "hand's root noisy, the fingers exact); default: --noise-scale")
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--design", type=int, default=0, metavar="N",
                    help="instead of the curve: the allocation study on the first N inputs of the first draw")
    ap.add_argument("--rounds", type=int, nargs="+", default=None, metavar="R",
                    help="instead of the curve: the rounds study, every setting with each number of rounds R "
                         "(kept in --out/rounds.jsonl, written as refine_rounds.json and refine_rounds_table.md)")
    ap.add_argument("--starts", nargs="+", choices=("input", "deepsim"), default=["input"],
                    help="where the search starts: the input, or DeepSim's answer (with the surrogate only); "
                         "a budget of 0 is DeepSim alone")
    ap.add_argument("--from-runs", default=None, metavar="FILE",
                    help="an earlier refine_budget_runs.json whose runs count as done (seeds an empty --out)")
    ap.add_argument("--add-flags", action="store_true",
                    help="for the runs of these settings kept without per-sample flags (before they were kept): "
                         "run them again (the label cache answers their simulations) and add the flags alone, "
                         "their figures kept, for the paired comparisons")
    ap.add_argument("--quick", action="store_true", help="a tiny run (the test suite's)")
    args = ap.parse_args(argv)
    if args.quick:
        args.budgets, args.seeds, args.moves = [0, 8], [0], ["object", "object+root+fingers"]
        args.starts = ["input", "deepsim"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs_path = out / ("rounds.jsonl" if args.rounds else "runs.jsonl")
    runs = [json.loads(line) for line in runs_path.read_text().splitlines()] if runs_path.is_file() else []
    if not runs and args.from_runs and not args.rounds:
        runs = [dict(r, start=start_of(r)) for r in json.loads(Path(args.from_runs).read_text())["runs"]]
        runs_path.write_text("".join(json.dumps(r, default=float) + "\n" for r in runs))
        say(f"{len(runs)} runs taken from {args.from_runs}")
    elif not runs and args.from_runs and args.rounds:
        runs = json.loads(Path(args.from_runs).read_text())
        runs_path.write_text("".join(json.dumps(r, default=float) + "\n" for r in runs))
        say(f"{len(runs)} runs taken from {args.from_runs}")
    done = {run_key(r) + ((r["rounds"],) if args.rounds else ()) for r in runs}
    from trainer.deepsim.surrogates import load_surrogate

    surrogate = load_surrogate(args.surrogate)
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.wait_for_workers(args.local_workers, 60)
        labels = CachedLabeller(pool, LabelCache(out / "labels.sqlite"))
        hand, table, test, noise = held_out(out, Path(args.bank), labels, args.quick)
        hand_scale = args.noise_scale if args.hand_noise_scale is None else args.hand_noise_scale
        if hand_scale != args.noise_scale and not args.rounds:
            raise SystemExit("--hand-noise-scale is for the rounds study (--rounds): the curve's files are by noise scale")
        noise = noise.scaled(hand_scale, args.noise_scale)
        say(f"{len(test)} held-out ground-truth-stable grasps; noise x{args.noise_scale:g}: {json.dumps(noise.to_dict())}")
        if args.design:
            design_study(out, predictions(hand, table, test, noise, args.seeds[0]), labels, table, surrogate,
                         args.design, Path(args.docs) if args.docs else None)
            return
        # cheap settings first: every setting at a budget before the next budget, the first draw first
        for seed in args.seeds:
            pred = predictions(hand, table, test, noise, seed)
            for budget in args.budgets:
                for moves in args.moves:
                    arms = {"both": (None, surrogate), "with": (surrogate,), "without": (None,)}[args.arms]
                    for sur, start, rounds in itertools.product(arms, args.starts, args.rounds or [None]):
                        if budget == 0:  # no simulation is DeepSim alone, once per move set
                            if sur is None or start != args.starts[0]:
                                continue
                            start = "deepsim"
                        elif sur is None and start == "deepsim":
                            continue  # DeepSim first needs the surrogate
                        key = (args.noise_scale, seed, moves, sur is not None, start, 0.0 if budget == 0 else float(budget),
                               hand_scale)
                        opts = SearchOptions(budget=budget, moves=moves, seed=seed, rounds=rounds,
                                             start=None if budget == 0 else start)
                        if args.add_flags and not args.rounds:
                            old = [r for r in runs if run_key(r) == key and "stable_after_flags" not in r]
                            if old:
                                again = run_one(pred, labels, table, opts, sur)
                                old[0].update({k: again[k] for k in ("stable_before_flags", "stable_after_flags")})
                                runs_path.write_text("".join(json.dumps(r, default=float) + "\n" for r in runs))
                                say(f"  flags of draw {seed} {moves} start {start} {budget} sims: SR after "
                                    f"{again['SR_after_pct']:.1f}% again (kept: {old[0]['SR_after_pct']:.1f}%)")
                            continue
                        if key + ((rounds,) if args.rounds else ()) in done:
                            continue
                        r = run_one(pred, labels, table, opts, sur)
                        r.update(noise_scale=args.noise_scale, noise_draw=seed, rounds=opts.n_rounds)
                        if hand_scale != args.noise_scale:
                            r["hand_noise_scale"] = hand_scale
                        runs.append(r)
                        with open(runs_path, "a") as f:
                            f.write(json.dumps(r, default=float) + "\n")
                        say(f"  x{args.noise_scale:g} draw {seed} {moves:<20} surrogate {str(sur is not None):<5} start {start} "
                            f"{opts.n_rounds} round(s) "
                            f"{budget:>3} sims: SR {r['SR_before_pct']:.1f} -> {r['SR_after_pct']:.1f}% "
                            f"(+{r['SR_after_pct'] - r['SR_before_pct']:.1f}; {r['gained']} gained, {r['lost']} lost), "
                            f"MJE {r['MJE_before_cm']:.3f} -> {r['MJE_after_cm']:.3f}, SMCE {r['SMCE_before_cm']:.3f} -> "
                            f"{r['SMCE_after_cm']:.3f} cm, {r['s_per_sample']:.3f} s per sample")
                        write(args, out, runs)
    write(args, out, runs, final=True)


def write(args, out: Path, runs: list[dict], final: bool = False) -> None:
    """The files so far (after every run: a stopped benchmark keeps what it measured)."""
    if args.rounds:
        write_rounds(runs, [out] + ([Path(args.docs)] if args.docs and final else []))
        return
    write_reports(runs, [out] + ([Path(args.docs)] if args.docs and final else []), plot_it=final)


if __name__ == "__main__":
    main()
