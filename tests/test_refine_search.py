"""``trainer refine`` and the search behind it (trainer/refine/search.py): moves that do what they say, a
search that never returns anything worse than its input and gains stable predictions, results that do not
depend on how the rows are split, and one check of a PREDICTIONS file shared with ``trainer evaluate``."""

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import run_benchmark, run_trainer
from scipy.spatial.transform import Rotation

from trainer.deepsim import bank as bk
from trainer.data.grasp_sets import grasp_arrays
from trainer.cli import main as trainer_main
from trainer.hand import load_hand
from trainer.evaluation.predictions import PredictionsError, check_predictions, load_predictions
from trainer.deepsim.noise import Noise
from trainer.refine.search import Rows, proximity_cm
from trainer.refine.options import SearchOptions
from trainer.refine.run import refine_predictions

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = ["061_foam_brick", "005_tomato_soup_can", "025_mug"]
N = 16
pytestmark = pytest.mark.timeout(600)
QUICK = dict(budget=16, rounds=2, elite=3, profile="deepsimho-v1-fast", score_profile="deepsimho-v1-fast")


@pytest.fixture(scope="module")
def predictions(tmp_path_factory):
    """N noisy synthetic grasps at the refinement benchmark's noise level as a PREDICTIONS dict, the last
    row's object put 50 cm from the hand (it falls whatever small move it gets), and the file."""
    from trainer.data.synth import SynthGenerator

    hand = load_hand("procedural")
    gen = SynthGenerator(copy.deepcopy(hand), OBJECTS, 11, image_size=64)
    g = grasp_arrays(gen, range(N), sorted(OBJECTS))
    cfg, *_ = bk.chunk_configs(hand, g, bk.BankSpec(noisy=1, noisy_wide=0, perturbed=0), Noise(), 11, 0)
    gt, noisy = cfg.select(slice(0, N)), cfg.select(slice(N, None))
    with torch.no_grad():
        out, gt_out = hand(noisy.rot, noisy.betas, noisy.trans), hand(gt.rot, gt.betas, gt.trans)
    names = np.array(sorted(OBJECTS))[noisy.obj_index.numpy()]
    pred = dict(hand_verts=out.verts.double().numpy(), joints3d=out.joints.double().numpy(),
                hand_faces=hand.faces.numpy(), hand_parts=hand.parts.numpy(), obj_name=names,
                obj_rot=noisy.obj_rot.double().numpy(), obj_trans=noisy.obj_trans.double().numpy(),
                gt_joints3d=gt_out.joints.double().numpy(), gt_obj_rot=gt.obj_rot.double().numpy(),
                gt_obj_trans=gt.obj_trans.double().numpy(), data_kind=np.array("synthetic"),
                hand_rest_verts=hand.topology().rest_verts)
    pred["obj_trans"][-1] = pred["joints3d"][-1, 0] + [0.0, 0.0, 0.5]
    path = tmp_path_factory.mktemp("refine") / "pred.npz"
    np.savez(path, **pred)
    return check_predictions(pred), path


@pytest.fixture(scope="module")
def pool(shared_pool):
    return shared_pool


def test_moves_turn_the_object_about_its_centre_and_the_hand_rigidly_about_its_root():
    rng = np.random.default_rng(0)
    rot = Rotation.random(3, random_state=0).as_matrix()
    verts = rng.standard_normal((3, 50, 3)) * 0.05
    joints = rng.standard_normal((3, 21, 3)) * 0.05
    rows = Rows(verts, joints, joints[:, 0], rot, rng.standard_normal((3, 3)) * 0.1,
                rng.standard_normal((3, 3)) * 0.02, ["a"] * 3)
    d = np.concatenate([rng.standard_normal((3, 3)) * 0.01, rng.standard_normal((3, 3)) * 0.3,
                        rng.standard_normal((3, 3)) * 0.01, rng.standard_normal((3, 3)) * 0.3], 1)
    v, j, r, t = rows.moved(np.arange(3), d)
    centre = lambda R, T: np.einsum("kij,kj->ki", R, rows.obj_centre) + T  # noqa: E731
    np.testing.assert_allclose(centre(r, t) - centre(rot, rows.obj_trans), d[:, :3], atol=1e-12)
    turned = np.degrees(np.arccos(np.clip((np.trace(r @ np.swapaxes(rot, 1, 2), axis1=1, axis2=2) - 1) / 2, -1, 1)))
    np.testing.assert_allclose(turned, np.degrees(np.linalg.norm(d[:, 3:6], axis=1)), atol=1e-6)
    np.testing.assert_allclose(j[:, 0] - joints[:, 0], d[:, 6:9], atol=1e-12)  # the root moves by the shift
    pair = lambda x: np.linalg.norm(x[:, :, None] - x[:, None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(pair(v), pair(verts), atol=1e-12)  # rigid
    # the 6-D move leaves the hand where it was
    v6, j6, _, _ = rows.moved(np.arange(3), d[:, :6])
    assert np.array_equal(v6, verts) and np.array_equal(j6, joints)
    # proximity: a 1 cm move costs 1 cm, a 0.2 rad turn at the 5 cm lever sweeps 1 cm and costs 1 cm
    opts = SearchOptions(moves="object+root")
    one = np.zeros((4, 12))
    one[0, 0], one[1, 3], one[2, 8], one[3, 11] = 0.01, 0.2, 0.01, 0.2
    np.testing.assert_allclose(proximity_cm(one, opts), 1.0)
    np.testing.assert_allclose(proximity_cm(0.3 * one, SearchOptions(moves="object+root", proximity_weight=2.0)), 2 * 0.09)


def test_the_search_never_returns_worse_gains_stability_and_is_independent_of_chunking(predictions, pool, tmp_path):
    from protocol import get_profile
    from trainer.evaluation.evaluate import evaluate_predictions
    from trainer.labels.cache import CachedLabeller, LabelCache
    from trainer.evaluation.predictions import object_table

    pred, _ = predictions
    table = object_table(pred, None)
    labels = CachedLabeller(pool, LabelCache(tmp_path / "labels.sqlite"))
    opts = SearchOptions(**QUICK, chunk=5)
    r = refine_predictions(pred, labels, table, opts)
    refined, rep, s = r.predictions, r.report, r.summary
    print(f"\nsearch on {N} noisy inputs: SR {s['SR_before_pct']:.0f}% -> {s['SR_after_pct']:.0f}%, gained {s['gained']}, "
          f"lost {s['lost']}, kept {s['kept_input']}, moved {s['obj_moved_mm']:.1f} mm")
    # the objective (SD + proximity, under the scoring profile) is never worse than the input's
    assert (rep["cost_after_cm"] <= rep["cost_before_cm"] + 1e-9).all()
    assert s["lost"] == 0 and s["gained"] >= 1 and s["SR_after_pct"] > s["SR_before_pct"]
    assert (rep["simulations"] == 16).all()  # the budget: 11 driving, then the input and 4 finalists scored
    # the object 50 cm away falls whatever the move: returned bit for bit
    assert rep["kept_input"][-1] or rep["obj_moved_mm"][-1] == 0.0
    for k in ("hand_verts", "obj_rot", "obj_trans", "joints3d"):
        assert np.array_equal(refined[k][-1], pred[k][-1])
    # unmoved rows are the input; the hand does not move in the 6-D search
    assert np.array_equal(refined["hand_verts"], pred["hand_verts"])
    # other chunks, another number of chunks in flight: the same answers (the label cache answers them)
    r2 = refine_predictions(pred, labels, table, SearchOptions(**QUICK, chunk=16, parallel_chunks=1))
    again, rep2 = r2.predictions, r2.report
    for k in ("obj_rot", "obj_trans"):
        assert np.array_equal(again[k], refined[k])
    assert np.array_equal(rep2["stable_after"], rep["stable_after"])
    # the refined predictions score as the report says when simulated again
    m = evaluate_predictions(refined, labels, "deepsimho-v1-fast")
    assert m["SR_pct"] == pytest.approx(s["SR_after_pct"])
    assert get_profile("deepsimho-v1-fast").name == s["options"]["profile"]


def test_the_hand_search_moves_the_hand_rigidly_and_keeps_the_guarantee(predictions, pool):
    from trainer.evaluation.predictions import object_table

    pred, _ = predictions
    sub = {k: (v[:6] if k in ("hand_verts", "joints3d", "obj_name", "obj_rot", "obj_trans", "gt_joints3d",
                              "gt_obj_rot", "gt_obj_trans") else v) for k, v in pred.items()}
    r = refine_predictions(sub, pool, object_table(sub, None), SearchOptions(**{**QUICK, "moves": "object+root"}))
    refined, rep, s = r.predictions, r.report, r.summary
    assert (rep["cost_after_cm"] <= rep["cost_before_cm"] + 1e-9).all() and s["lost"] == 0
    moved = rep["hand_moved_mm"] > 0
    assert moved.any() and (rep["hand_moved_mm"][rep["kept_input"]] == 0).all()
    pair = lambda x: np.linalg.norm(x[:, ::40, None] - x[:, None, ::40], axis=-1)  # noqa: E731
    np.testing.assert_allclose(pair(refined["hand_verts"]), pair(sub["hand_verts"]), atol=1e-9)  # rigid
    shift = np.linalg.norm(refined["joints3d"][:, 0] - sub["joints3d"][:, 0], axis=1)
    np.testing.assert_allclose(1e3 * shift, rep["hand_moved_mm"], atol=1e-6)  # the root moved as reported


def test_trainer_refine_writes_predictions_that_trainer_evaluate_scores(predictions, tmp_path, capsys):
    _, path = predictions
    out = tmp_path / "refined.npz"
    p = run_trainer(capsys, "refine", path, "--out", out, "--local-workers", "2", "--budget", "12", "--rounds", "2",
                    "--elite", "2", "--profile", "deepsimho-v1-fast", "--score-profile", "deepsimho-v1-fast",
                    "--label-cache", tmp_path / "labels.sqlite")
    assert p.returncode == 0, p.stderr
    assert "simulations per sample" in p.stdout and "SR" in p.stdout
    refined = load_predictions(out)
    assert refined["refine_simulations"].tolist() == [12] * N  # 9 driving, the input and 2 finalists scored
    summary = json.loads(out.with_suffix(".json").read_text())
    rows = out.with_suffix(".csv").read_text().splitlines()
    assert len(rows) == N + 1 and rows[0].startswith("row,obj_name,sd_before_m")
    assert summary["n"] == N and summary["lost"] == 0
    p = run_trainer(capsys, "evaluate", "--predictions", out, "--local-workers", "1", "--json", tmp_path / "m.json")
    assert p.returncode == 0, p.stderr
    m = next(iter(json.loads((tmp_path / "m.json").read_text()).values()))
    assert m["n"] == N and np.isfinite(m["MJE_cm"]) and np.isfinite(m["SMCE_cm"])


def _bad(pred: dict, tmp_path: Path, kind: str) -> Path:
    a = {k: np.array(v, copy=True) for k, v in pred.items()}
    path = tmp_path / f"{kind}.npz"
    if kind == "text":
        path.write_text("hand_verts,obj_name\n1,2\n")
        return path
    if kind == "missing":
        del a["obj_rot"]
    elif kind == "nan":
        a["hand_verts"][3, 5, 1] = np.nan
    elif kind == "ten_vertices":
        a["hand_verts"] = a["hand_verts"][:, :10]
    elif kind == "unknown_object":
        a["obj_name"][2] = "999_teapot"
    elif kind == "not_a_rotation":
        a["obj_rot"][4] *= 2.0
    elif kind == "objects":
        a["obj_name"] = a["obj_name"].astype(object)
    np.savez(path, **a)
    return path


BAD = {"text": "not an .npz file", "missing": "missing array 'obj_rot'", "nan": "'hand_verts' row 3 is not finite",
       "ten_vertices": "the topology has 1", "unknown_object": "'obj_name' row 2: unknown object '999_teapot'",
       "not_a_rotation": "'obj_rot' row 4 is not a rotation", "objects": "Python objects"}


@pytest.mark.parametrize("kind", sorted(BAD))
@pytest.mark.parametrize("command", ["refine", "evaluate"])
def test_a_bad_predictions_file_is_one_line_exit_2_and_nothing_written(predictions, tmp_path, capsys, kind, command):
    pred, _ = predictions
    bad = _bad(pred, tmp_path, kind)
    out = tmp_path / "out.npz"
    args = (["refine", str(bad), "--out", str(out)] if command == "refine"
            else ["evaluate", "--predictions", str(bad), "--json", str(tmp_path / "m.json")])
    code = trainer_main([*args, "--local-workers", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert BAD[kind] in err[0] and str(bad) in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [bad.name]  # nothing written


def test_wrong_search_options_are_one_line_exit_2(predictions, tmp_path, capsys):
    _, path = predictions
    for extra, msg in ((["--budget", "3"], "cannot fill"), (["--elite", "40", "--rounds", "4"], "elite"),
                       (["--proximity-weight", "-1"], "proximity_weight"), (["--out", str(tmp_path / "x.txt")], ".npz")):
        args = ["refine", str(path), "--out", str(tmp_path / "r.npz"), "--local-workers", "1", *extra]
        assert trainer_main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
    assert list(tmp_path.iterdir()) == []  # nothing written (a file without a rest pose: test_refine_any_file.py)


def test_the_rounds_follow_the_measured_rule_and_explicit_rounds_win():
    """docs/refine.md's rounds study: the object alone, one wide round below 128 driving simulations; the
    hand too, one round at 32 simulations, 2 at 64, 4 at 128; every round's sizes add up to the drive."""
    rounds = {m: [SearchOptions(budget=b, moves=m).n_rounds for b in (16, 32, 64, 128, 256)]
              for m in ("object", "object+root", "object+root+fingers")}
    assert rounds == {"object": [1, 1, 1, 1, 4], "object+root": [1, 1, 2, 4, 4], "object+root+fingers": [1, 1, 2, 4, 4]}
    o = SearchOptions(budget=128, moves="object+root+fingers")
    assert sum(o.round_sizes) == o.drive == 128 - 1 - 4 and min(o.round_sizes) > o.n_elite
    assert SearchOptions(budget=128, moves="object+root", rounds=1).n_rounds == 1


def test_check_predictions_accepts_float32_and_carries_other_keys(predictions):
    pred, _ = predictions
    a = {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in pred.items()}
    a["score"] = np.arange(N)
    out = check_predictions(a)
    assert out["score"] is a["score"] and out["obj_name"].dtype.kind == "U"
    with pytest.raises(PredictionsError, match="'joints3d' has shape"):
        check_predictions({**a, "joints3d": a["joints3d"][:, :20]})


def test_the_search_benchmark_runs_end_to_end_quickly(tmp_path, capsys):
    p = run_benchmark(capsys, "refine_search", "--quick", "--out", tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    report = json.loads((tmp_path / "refine_search.json").read_text())
    assert [r["seed"] for r in report["runs"]] == [0, 1]
    for r in report["runs"]:
        assert r["lost"] == 0 and r["SR_after_pct"] >= r["SR_before_pct"] and r["simulations_per_sample"] == 8 + 1 + 4
    assert (tmp_path / "refine_search_table.md").read_text().startswith("| budget |")


def test_trainer_refine_loads_the_search_and_nothing_of_the_benchmark():
    # what the command imports when it runs
    code = ("import sys, trainer.cli, trainer.commands.refine, trainer.refine.search, trainer.labels.pool, trainer.evaluation.predictions, "
            "trainer.evaluation.evaluate, trainer.labels.cache; "
            "bad = [m for m in ('benchmarks.refinement.experiment', 'benchmarks.refinement.refiner', 'trainer.deepsim.noise', "
            "'trainer.training.algorithm') if m in sys.modules]; assert not bad, bad")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr


def test_the_budget_benchmark_runs_end_to_end_quickly(tmp_path, capsys):
    p = run_benchmark(capsys, "refine_budget", "--quick", "--out", tmp_path, "--bank", tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    entries = json.loads((tmp_path / "refine_budget.json").read_text())
    keys = {"moves", "surrogate", "start", "sims_per_sample", "n", "SR_before_pct", "SR_after_pct", "MJE_before_cm",
            "MJE_after_cm", "SMCE_before_cm", "SMCE_after_cm", "gained", "lost", "s_per_sample"}
    assert all(set(e) == keys for e in entries)
    moves = ("object", "object+root+fingers")
    assert sorted((e["moves"], e["surrogate"], e["start"], e["sims_per_sample"]) for e in entries) == sorted(
        [(m, s, "input", 8) for m in moves for s in (False, True)] + [(m, True, "deepsim", 8) for m in moves]
        + [(m, True, "deepsim", 0) for m in moves])
    for e in entries:
        if e["sims_per_sample"]:  # the search keeps the input where its answer scores worse
            assert e["lost"] == 0 and e["SR_after_pct"] >= e["SR_before_pct"]
    # a second run resumes: nothing is redone, the runs kept as they were
    kept = (tmp_path / "runs.jsonl").read_text()
    p = run_benchmark(capsys, "refine_budget", "--quick", "--out", tmp_path, "--bank", tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    assert (tmp_path / "runs.jsonl").read_text() == kept and len(kept.splitlines()) == len(entries)
    assert json.loads((tmp_path / "refine_budget.json").read_text()) == entries
    assert (tmp_path / "refine_budget_table.md").read_text().startswith("| noise |")


def test_enough_chunks_are_in_flight_for_every_worker():
    """Two chunks at least (one screened while another is simulated); as many as fill every worker's job
    slots twice over with one round each, up to the cap and the number of chunks; a given number stands."""
    from trainer.refine.options import MAX_CHUNKS_IN_FLIGHT

    o = SearchOptions(budget=16)
    per_chunk = o.chunk * min(o.round_sizes)
    assert o.chunks_in_flight(job_slots=2 * 16 * 2, n_chunks=100) == 2  # two local workers
    assert o.chunks_in_flight(job_slots=64 * 16 * 2, n_chunks=100) == -(-2 * 64 * 16 * 2 // per_chunk)  # 64 workers
    assert o.chunks_in_flight(job_slots=10 ** 6, n_chunks=100) == MAX_CHUNKS_IN_FLIGHT
    assert o.chunks_in_flight(job_slots=10 ** 6, n_chunks=3) == 3
    assert SearchOptions(budget=16, parallel_chunks=5).chunks_in_flight(0, 100) == 5
    with pytest.raises(ValueError, match="parallel_chunks"):
        SearchOptions(parallel_chunks=0)


def test_with_a_surrogate_the_search_starts_from_deepsim_unless_told():
    assert SearchOptions(budget=16).with_surrogate().starts_from == "deepsim"
    assert SearchOptions(budget=16, start="input").with_surrogate().starts_from == "input"
    assert SearchOptions(budget=16).starts_from == "input" and SearchOptions(budget=0).starts_from == "deepsim"
