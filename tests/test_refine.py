"""The refinement benchmark's pieces (trainer/refine/) against known answers, and the benchmark end to end."""

import json
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import run_benchmark

from benchmarks import refinement as rf
from trainer.training.batches import ObjectTable
from trainer.hand import load_hand

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def hand():
    return load_hand("procedural")


def random_configs(hand, n=200, seed=0):
    """Hand poses of the model's own range with objects in front of them: no simulation needed."""
    g = torch.Generator().manual_seed(seed)
    from trainer.hand.lbs import axis_angle_to_matrix

    rot = axis_angle_to_matrix(hand.axis_angle(hand.random_pose(n, g)))
    obj_rot = axis_angle_to_matrix(torch.randn(n, 3, generator=g))
    return rf.Config(rot, torch.zeros(n, hand.n_shape), torch.randn(n, 3, generator=g) * 0.05,
                     obj_rot, torch.randn(n, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.5]),
                     torch.randint(0, 2, (n,), generator=g))


def test_the_noise_has_the_stated_spread(hand):
    c = random_configs(hand, 4000)
    noise = rf.Noise(hand_rot_rad=0.0, finger_rad=0.0, root_m=0.004, obj_rot_rad=0.0, obj_trans_m=0.01)
    noisy = noise.apply(c, torch.Generator().manual_seed(1))
    np.testing.assert_allclose((noisy.obj_trans - c.obj_trans).std(0).numpy(), [0.01] * 3, rtol=0.05)
    np.testing.assert_allclose((noisy.trans - c.trans).std(0).numpy(), [0.004] * 3, rtol=0.05)
    assert torch.equal(noisy.rot, c.rot) and torch.allclose(noisy.obj_rot, c.obj_rot)
    turned = rf.Noise(0.0, 0.0, 0.0, 0.05, 0.0).apply(c, torch.Generator().manual_seed(2))
    rel = turned.obj_rot @ c.obj_rot.transpose(1, 2)
    angle = torch.arccos(((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    # the angle of a rotation vector with N(0, s^2) per axis is Maxwell distributed: mean 2 s sqrt(2 / pi)
    assert angle.mean().item() == pytest.approx(2 * 0.05 * np.sqrt(2 / np.pi), rel=0.05)


def test_calibration_lands_on_the_targets_without_simulation(hand):
    table = ObjectTable(["061_foam_brick", "004_sugar_box"], sdf_resolution=16)
    gt = random_configs(hand, 300)
    noise, cal = rf.calibrate(rf.Noise(), hand, table, gt, 1.12, 1.7, seed=5)
    assert cal["MJE_cm"] == pytest.approx(1.12, abs=0.01) and cal["SMCE_cm"] == pytest.approx(1.7, abs=0.01)
    mje, smce = rf.errors_cm(hand, table, noise.apply(gt, torch.Generator().manual_seed(5)), gt)
    assert (mje, smce) == pytest.approx((cal["MJE_cm"], cal["SMCE_cm"]))
    # no noise, no error: up to float32 rounding of R c + t against R (S c) + t with S the identity
    # (a few nm; how many depends on the CPU's matrix-product kernels)
    assert rf.errors_cm(hand, table, gt, gt) == pytest.approx((0.0, 0.0), abs=1e-5)


def test_an_untrained_refiner_returns_its_input(hand):
    c = random_configs(hand, 8)
    ref = rf.Refiner(16, hand.n_shape, 2, 50)
    out = ref(c, torch.zeros(8, 3), torch.randn(8, 50))
    for a, b in ((out.rot, c.rot), (out.trans, c.trans), (out.obj_rot, c.obj_rot), (out.obj_trans, c.obj_trans)):
        assert torch.allclose(a, b, atol=1e-6)


def test_mcnemar_and_the_bootstrap_on_known_answers():
    a = np.zeros(100, bool)
    b = a.copy()
    b[:8] = True  # eight samples became stable, none was lost
    m = rf.mcnemar(a, b)
    assert (m["gained"], m["lost"]) == (8, 0) and m["p_value"] == pytest.approx(2 * 0.5 ** 8)
    assert rf.mcnemar(a, a)["p_value"] == 1.0
    lo, hi = rf.bootstrap_sr_diff(a, b)
    assert lo < 8.0 < hi and lo >= 0.0  # the difference is 8 points; never negative when nothing was lost


@pytest.fixture(scope="module")
def quick_grasps(tmp_path_factory):
    """The quick benchmarks' folder: the first one makes the grasp sets, the next ones read them."""
    return tmp_path_factory.mktemp("refine_quick")


# A guard against a hang, not a speed check: the first quick benchmark makes the shared grasp sets (its
# fixture), and on 2 cores shared with a benchmark the whole took over 180 s.
@pytest.mark.timeout(360)
def test_the_benchmark_runs_end_to_end_quickly(quick_grasps, capsys):
    tmp_path = quick_grasps
    t0 = time.perf_counter()
    p = run_benchmark(capsys, "refine_gain", "--quick", "--out", tmp_path)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    report = json.loads((tmp_path / "refine_gain.json").read_text())
    arms = report["arms"]
    for name in ("noisy input", "w/o DeepSim", "with DeepSim (MLP+S)", "with DeepSim (MLP+T)",
                 "with DeepSim (MLP+RT)", "with DeepSim (LSTM+T)", "with FD gradient"):
        assert name in arms and arms[name]["n"] == report["calibration"]["n_test"] > 0, name
        assert all(k in arms[name] for k in ("MJE_cm", "SMCE_cm", "CP_pct", "PD_cm", "SD_cm", "SR_pct", "seeds"))
    assert 0.0 <= arms["with DeepSim (MLP+S)"]["p_value"] <= 1.0 and len(arms["with FD gradient"]["sr_diff_95"]) == 2
    assert report["calibration"]["MJE_cm"] == pytest.approx(1.12, abs=0.01)
    assert set(report["tto"]) >= {"DeepSim gradient", "FD gradient", "cross-entropy method (simulator)", "n"}
    assert (tmp_path / "refine_gain_fig4.png").stat().st_size > 0 and "McNemar" in p.stdout
    print(f"refine_gain.py --quick: {time.perf_counter() - t0:.0f} s")


def _scale_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("refine_scale", ROOT / "benchmarks" / "refine_scale.py")
    scale = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scale)
    return scale


def test_the_held_arms_weight_is_the_best_one_that_keeps_the_accuracy_within_5_percent():
    """choose_lambda on rows made by hand: the answer is known without the code."""
    scale = _scale_module()
    runs = {}

    def put(arm, steps, seed, mje, smce, sr):
        runs[arm, steps, seed] = {"MJE_cm": mje, "SMCE_cm": smce, "SR_pct": sr, "SD_cm": 1.0, "CP_pct": 90.0,
                                  "PD_cm": 1.0}

    for seed, (d_mje, d_sr) in enumerate(((0.0, 0.0), (0.02, 2.0))):  # two seeds: the rule reads their means
        put("base", 10, seed, 1.00 + d_mje, 1.70, 30.0 + d_sr)
        put("base", 20, seed, 1.00 + d_mje, 1.70, 31.0 + d_sr)
        put("tuned@0.25", 10, seed, 1.02 + d_mje, 1.71, 31.0 + d_sr)  # holds; SR 33 at 20
        put("tuned@0.25", 20, seed, 1.03 + d_mje, 1.72, 32.0 + d_sr)
        put("tuned@0.5", 10, seed, 1.04 + d_mje, 1.74, 33.0 + d_sr)  # holds; the best SR that holds: 35 at 20
        put("tuned@0.5", 20, seed, 1.05 + d_mje, 1.75, 34.0 + d_sr)
        put("tuned", 10, seed, 1.20 + d_mje, 1.72, 36.0 + d_sr)  # the best SR, MJE 19% worse at the first mark
        put("tuned", 20, seed, 1.04 + d_mje, 1.72, 37.0 + d_sr)
    chosen, table = scale.choose_lambda(runs, [0.25, 0.5, 1.0], [10, 20], [0, 1])
    assert chosen == 0.5
    frozen = {(a.replace("tuned", "frozen"), m, s): r for (a, m, s), r in runs.items()}  # the frozen arm's rows alike
    assert scale.choose_lambda(frozen, [0.25, 0.5, 1.0], [10, 20], [0, 1], arm="frozen")[0] == 0.5
    # 1.0 is rejected at 10 and has no row at 20 in the table
    assert [(t["lambda_s"], t["steps"]) for t in table] == [(0.25, 10), (0.25, 20), (0.5, 10), (0.5, 20), (1.0, 10)]
    assert table[3]["MJE_cm_vs_base_pct"] == pytest.approx(100 * (1.06 / 1.01 - 1))  # the means over the seeds
    # SMCE counts too: 0.5's SMCE 6% worse at one mark leaves 0.25
    for seed in (0, 1):
        runs["tuned@0.5", 10, seed]["SMCE_cm"] = 1.80
    assert scale.choose_lambda(runs, [0.25, 0.5, 1.0], [10, 20], [0, 1])[0] == 0.25
    # none holds: None, whatever the SR
    assert scale.choose_lambda(runs, [1.0], [10, 20], [0, 1])[0] is None
    # a weight that misses at its first mark is rejected there and needs no rows after it
    for seed in (0, 1):
        put("tuned@2", 10, seed, 1.30, 1.70, 40.0)
    chosen, table = scale.choose_lambda(runs, [0.25, 2.0], [10, 20], [0, 1])
    assert chosen == 0.25 and [t["steps"] for t in table if t["lambda_s"] == 2.0] == [10]
    # one that held so far with a seed's row missing is not decided: an error, not a guess
    del runs["tuned@0.25", 20, 1]
    with pytest.raises(ValueError, match="tuned@0.25"):
        scale.choose_lambda(runs, [0.25], [10, 20], [0, 1])


def test_the_scale_benchmarks_targets_are_the_searched_answer_only_where_it_was_made_stable():
    scale = _scale_module()
    g = torch.Generator().manual_seed(0)
    data = {}
    for prefix, shift in (("noisy", 0.0), ("answer", 1.0)):
        data.update({f"{prefix}_rot": torch.eye(3).expand(4, 16, 3, 3).numpy() + shift,
                     f"{prefix}_betas": np.zeros((4, 10), np.float32),
                     f"{prefix}_trans": torch.randn(4, 3, generator=g).numpy() + shift,
                     f"{prefix}_obj_rot": torch.eye(3).expand(4, 3, 3).numpy() + shift,
                     f"{prefix}_obj_trans": torch.randn(4, 3, generator=g).numpy() + shift,
                     f"{prefix}_obj_index": np.arange(4)})
    data["stable_after"] = np.array([True, False, True, False])
    noisy, target = scale.distill_targets(data, 3)
    assert len(noisy) == len(target) == 3
    for k in (0, 2):  # the search made them stable: its answer
        assert torch.equal(target.trans[k], torch.as_tensor(data["answer_trans"][k]))
        assert torch.equal(target.obj_rot[k], torch.as_tensor(data["answer_obj_rot"][k]))
    assert torch.equal(target.trans[1], noisy.trans[1]) and torch.equal(target.rot[1], noisy.rot[1])
    assert torch.equal(target.obj_trans[1], noisy.obj_trans[1])
    assert not np.array_equal(data["answer_trans"][1], data["noisy_trans"][1])  # the data set itself is untouched


def _state_files(folder) -> dict:
    """Every file a benchmark keeps its work in (not its reports, nor the label cache), with its size and
    modification time: a resumed run that redoes anything writes one of them again."""
    from pathlib import Path

    report = (".json", ".md", ".png", ".log")
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in Path(folder).rglob("*")
            if p.is_file() and not p.name.endswith(report) and ".sqlite" not in p.name}


@pytest.mark.timeout(300)
def test_the_scale_benchmark_runs_end_to_end_quickly(tmp_path, quick_grasps, capsys):
    """The search data set, the distilled refiner and its baseline, the named JSON (benchmarks/refine_scale.py)."""
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--grasps-from", quick_grasps)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    report = json.loads((tmp_path / "refine_scale.json").read_text())
    assert set(report) == {"noisy input", "w/o DeepSim (12 grasps)", "distilled refiner (12 pairs)",
                           "w/o DeepSim (24 grasps)", "distilled refiner (24 pairs)",
                           "distilled refiner, targets alone (24 pairs)", "distilled refiner, squared (24 pairs)"}
    for name, arm in report.items():
        assert {"SR_pct", "MJE_cm", "SMCE_cm"} <= set(arm), name
        assert ("pooled" in arm) == name.startswith("distilled"), name
    assert set(report["distilled refiner (24 pairs)"]["pooled"]) == {"p_value", "gained", "lost"}
    stats = json.loads((tmp_path / "refine_scale_runs.json").read_text())["search_data"]
    assert stats["pairs"] == 24 and stats["lost"] == 0 and stats["SR_after_pct"] >= stats["SR_before_pct"]
    assert stats["sims_per_sample"] == 8
    # a second run resumes: no chunk searched, no refiner trained again (no state file written again, whatever
    # the log says)
    before = _state_files(tmp_path)
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path)
    assert p.returncode == 0 and "pairs chunk" not in p.stdout and "trained in" not in p.stdout
    assert before and _state_files(tmp_path) == before
    # Algorithm 1 at scale: its rows merged into the same JSON, each arm at each mark, then resumed
    # the fine-tuned arm first: its labels are the first this process asks for (the assets served by it)
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1", "--alg1-arms", "tuned",
                      "base", "frozen")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    merged = json.loads((tmp_path / "refine_scale.json").read_text())
    alg1 = {f"{arm} ({m} steps)" for m in (2, 4) for arm in ("w/o DeepSim, Algorithm 1's batches",
                                                             "Algorithm 1, bank DeepSim frozen",
                                                             "Algorithm 1, bank DeepSim fine-tuned")}
    assert set(merged) == set(report) | alg1 and merged["distilled refiner (24 pairs)"] == report["distilled refiner (24 pairs)"]
    for name in alg1:
        assert ("pooled" in merged[name]) == name.startswith("Algorithm 1"), name
    runs = json.loads((tmp_path / "refine_scale_runs.json").read_text())
    tuned = runs["alg1"]["arms"]["Algorithm 1, bank DeepSim fine-tuned (4 steps)"]["seeds"]["0"]
    assert tuned["labels"] == 4 * 4 * 3 and tuned["labels_failed"] == 0  # 4 steps of 4, three groups each
    # the other arms simulate nothing
    assert runs["alg1"]["arms"]["Algorithm 1, bank DeepSim frozen (4 steps)"]["seeds"]["0"]["labels"] == 0
    before = _state_files(tmp_path)
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1")
    assert p.returncode == 0 and " steps: SR" not in p.stdout
    assert _state_files(tmp_path) == before
    # and the distillation's report, written again, keeps Algorithm 1's rows
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path)
    assert p.returncode == 0 and set(json.loads((tmp_path / "refine_scale.json").read_text())) == set(merged)
    assert "alg1" in json.loads((tmp_path / "refine_scale_runs.json").read_text())
    # the accuracy-held arm: no weight before the validation split chose one (one line, exit 2)
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1", "--alg1-arms", "held")
    assert p.returncode == 2 and "alg1-select" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1-select",
                      "--select-lambdas", "0.5", "1")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    sel = json.loads((tmp_path / "refine_scale_select.json").read_text())
    grasps = np.load(tmp_path / "grasps-train-24-seed0.npz")
    # the last 8 training grasps are the split: its stable ones the validation inputs, the other 16 (one draw
    # each) the runs' training inputs; none of the held-out inputs
    assert sel["val_inputs"] == int(grasps["gt_stable"][16:].sum()) and sel["train_inputs"] == 16
    assert {r["n"] for r in sel["rows"]} == {sel["val_inputs"]}
    rows = {(r["arm"], r["steps"]): r for r in sel["rows"]}
    assert set(rows) == {(a, m) for a in ("base", "tuned@0.5", "tuned") for m in (2, 4)}

    def holds(arm):  # the rule, from the rows: MJE and SMCE within 5% of w/o DeepSim's at every mark
        return all(rows[arm, m][k] <= 1.05 * rows["base", m][k] for m in (2, 4) for k in ("MJE_cm", "SMCE_cm"))

    held = [(rows[a, 4]["SR_pct"], lam) for a, lam in (("tuned@0.5", 0.5), ("tuned", 1.0)) if holds(a)]
    assert held, "four steps of batch 4 should not move the accuracy by 5%"
    assert sel["chosen_lambda_s"] == max(held)[1]
    # a weight that misses at its first mark (its row made here: MJE twice w/o DeepSim's) is not run on, and
    # its row stays in the report when a later run does not list it
    bad = dict(rows["base", 2], arm="tuned@2", lambda_s=2.0, MJE_cm=2 * rows["base", 2]["MJE_cm"])
    with open(tmp_path / "alg1-select.jsonl", "a") as f:
        f.write(json.dumps(bad) + "\n")
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1-select",
                      "--select-lambdas", "2")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    assert "misses the accuracy at 2 steps, not run on" in p.stdout and " steps: SR" not in p.stdout
    assert not (tmp_path / "alg1-select-tuned@2-0-4.pt").exists()
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1-select",
                      "--select-lambdas", "0.5", "1")
    again = json.loads((tmp_path / "refine_scale_select.json").read_text())
    assert p.returncode == 0 and again["chosen_lambda_s"] == sel["chosen_lambda_s"]
    assert {(r["arm"], r["steps"]) for r in again["rows"]} == set(rows) | {("tuned@2", 2)}
    assert [t["steps"] for t in again["table"] if t["lambda_s"] == 2] == [2]
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1", "--alg1-arms", "held",
                      "--docs", tmp_path / "docs")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    merged = json.loads((tmp_path / "docs" / "refine_scale.json").read_text())
    for m in (2, 4):
        entry = merged[f"Algorithm 1, bank DeepSim fine-tuned, accuracy held ({m} steps)"]
        assert {"SR_pct", "MJE_cm", "SMCE_cm", "SD_cm", "pooled"} <= set(entry) and entry["seeds"] == 1
        assert set(entry["pooled"]) == {"p_value", "gained", "lost"}
    arms = json.loads((tmp_path / "docs" / "refine_scale_runs.json").read_text())["alg1"]["arms"]
    assert arms["Algorithm 1, bank DeepSim fine-tuned, accuracy held (4 steps)"]["seeds"]["0"]["lambda_s"] == \
        sel["chosen_lambda_s"]
    # the frozen arm's own held weight: chosen apart (its file), the held arm's untouched; trained frozen (no labels)
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1", "--alg1-arms", "frozen-held")
    assert p.returncode == 2 and "--select-arm frozen" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    # at marks 3 and 4: w/o DeepSim's row at 4 and its state there are kept, its row at 3 is made from the start
    base4 = tmp_path / "alg1-select-base-0-4.pt"
    kept4 = base4.read_bytes()
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1-select", "--select-arm",
                      "frozen", "--select-lambdas", "0.5", "--select-marks", "3", "4", "--docs", tmp_path / "docs")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    made = [line for line in p.stdout.splitlines() if "Algorithm 1's batches" in line]
    assert len(made) == 1 and "at      3 steps" in made[0] and base4.read_bytes() == kept4
    fsel = json.loads((tmp_path / "docs" / "refine_scale_select_frozen.json").read_text())
    assert fsel["arm"] == "frozen" and {(r["arm"], r["steps"]) for r in fsel["rows"]} == \
        {(a, m) for a in ("base", "frozen@0.5") for m in (3, 4)}
    assert json.loads((tmp_path / "refine_scale_select.json").read_text())["chosen_lambda_s"] == sel["chosen_lambda_s"]
    assert fsel["chosen_lambda_s"] == 0.5, "four steps of batch 4 should not move the accuracy by 5%"
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1", "--alg1-arms", "frozen-held",
                      "--docs", tmp_path / "docs")
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    arms = json.loads((tmp_path / "docs" / "refine_scale_runs.json").read_text())["alg1"]["arms"]
    row = arms["Algorithm 1, bank DeepSim frozen, accuracy held (4 steps)"]["seeds"]["0"]
    assert row["lambda_s"] == 0.5 and row["labels"] == 0
    table = (tmp_path / "docs" / "refine_scale_alg1_table.md").read_text()
    assert table.index("DeepSim frozen, accuracy held | 4 ") < table.index("DeepSim fine-tuned | 4 ")
    # the rows kept in --docs outlive out/'s: with the rows file and every kept state gone, nothing is run again
    for f in list(tmp_path.glob("alg1-*.pt")) + [tmp_path / "alg1-runs.jsonl"]:
        f.unlink()
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1", "--alg1-arms", "held",
                      "base", "--docs", tmp_path / "docs")
    assert p.returncode == 0 and " steps: SR" not in p.stdout and not list(tmp_path.glob("alg1-*.pt"))
    # a selection cut off mid-run has kept its rows in --docs one by one (no table, no choice yet): from them
    # alone, with out/'s rows and states gone, it runs nothing again and chooses as before
    cut = tmp_path / "cut" / "refine_scale_select_frozen.json"
    for r in fsel["rows"] + fsel["rows"][:1]:  # the first twice: replaced, not doubled
        _scale_module().keep_select_row(cut, r)
    assert json.loads(cut.read_text()) == {"rows": fsel["rows"][1:] + fsel["rows"][:1]}
    for f in list(tmp_path.glob("alg1-select*")):
        f.unlink()
    p = run_benchmark(capsys, "refine_scale", "--quick", "--out", tmp_path, "--stage", "alg1-select", "--select-arm",
                      "frozen", "--select-lambdas", "0.5", "--select-marks", "3", "4", "--docs", cut.parent)
    assert p.returncode == 0 and " steps: SR" not in p.stdout, p.stdout[-3000:] + p.stderr[-3000:]
    assert json.loads(cut.read_text())["chosen_lambda_s"] == 0.5


@pytest.mark.timeout(400)
def test_the_distillation_benchmark_runs_end_to_end_quickly(tmp_path, quick_grasps, capsys):
    """The distilled refiner's arm and the table beside test-time search (benchmarks/refine_distill.py)."""
    p = run_benchmark(capsys, "refine_distill", "--quick", "--out", tmp_path, "--grasps-from", quick_grasps)
    assert p.returncode == 0, p.stderr[-3000:]
    report = json.loads((tmp_path / "refine_distill.json").read_text())
    table = report["table"]
    assert list(table) == ["noisy input", "w/o DeepSim", "distilled refiner", "test-time search on the input (8)",
                           "distilled, then test-time search (8)"]
    d = report["seeds"]["distilled refiner, seed 0"]
    assert d["labels"] == 6 * 6 * 16 and d["searched"] == 6 * 6  # steps x rows searched x budget
    assert report["seeds"]["w/o DeepSim, seed 0"]["labels"] == 0
    # test-time search never loses a stable sample, from the input or from the distilled output
    assert table["test-time search on the input (8)"]["SR_pct"] >= table["noisy input"]["SR_pct"]
    assert table["distilled, then test-time search (8)"]["SR_pct"] >= table["distilled refiner"]["SR_pct"]
