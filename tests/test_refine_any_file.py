"""Refinement for every estimator's output: a PREDICTIONS file of the required keys only, a mesh the project
does not know, DeepSim alone with no simulator, the tensor API and its example, and the README's refine
lines run as printed."""

import copy
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import run_trainer

from trainer.deepsim import bank as bk
from trainer.deepsim.noise import Noise
from trainer.hand import load_hand
from trainer.hand.remesh import remeshed_hand
from trainer.data.grasp_sets import grasp_arrays
from trainer.evaluation.predictions import REQUIRED, REST_FROM_FIRST_ROW, check_predictions, object_table, with_rest_pose
from trainer.refine import SearchOptions, refine, refine_predictions

ROOT = Path(__file__).resolve().parents[1]
OBJECTS = ["061_foam_brick", "005_tomato_soup_can", "025_mug"]
N = 10
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def hand():
    return load_hand("procedural")


@pytest.fixture(scope="module")
def full(hand):
    """N noisy synthetic grasps (the refinement benchmark's noise) as a PREDICTIONS dict with every key."""
    from trainer.data.synth import SynthGenerator

    gen = SynthGenerator(copy.deepcopy(hand), OBJECTS, 13, image_size=64)
    g = grasp_arrays(gen, range(N), sorted(OBJECTS))
    cfg, *_ = bk.chunk_configs(hand, g, bk.BankSpec(noisy=1, noisy_wide=0, perturbed=0), Noise(), 13, 0)
    noisy = cfg.select(slice(N, None))
    with torch.no_grad():
        out = hand(noisy.rot, noisy.betas, noisy.trans)
    return dict(hand_verts=out.verts.double().numpy(), joints3d=out.joints.double().numpy(),
                hand_faces=hand.faces.numpy(), hand_parts=hand.parts.numpy(),
                obj_name=np.array(sorted(OBJECTS))[noisy.obj_index.numpy()], obj_rot=noisy.obj_rot.double().numpy(),
                obj_trans=noisy.obj_trans.double().numpy(), pose=noisy.rot, betas=noisy.betas, trans=noisy.trans)


@pytest.fixture(scope="module")
def required(full, tmp_path_factory):
    """The same predictions with the required keys only (no joints, no rest pose, no articulation), and
    the file."""
    pred = {k: full[k] for k in REQUIRED}
    path = tmp_path_factory.mktemp("required") / "PREDICTIONS.npz"
    np.savez(path, **pred)
    return check_predictions(pred), path


def _run(capsys, *args):
    p = run_trainer(capsys, *args)
    return p.returncode, p.stdout, p.stderr


def _summary(path: Path) -> dict:
    return json.loads(path.with_suffix(".json").read_text())


def test_a_file_of_required_keys_gets_the_rest_pose_of_the_hand_it_is(required, hand):
    pred, _ = required
    done, where = with_rest_pose(pred)
    np.testing.assert_allclose(done["hand_rest_verts"], hand.topology().rest_verts)
    assert "procedural" in where and "hand_rest_verts" not in pred  # the caller's dict untouched
    other = dict(pred, hand_parts=np.roll(pred["hand_parts"], 1))  # a mesh the project does not know
    done, where = with_rest_pose(other)
    assert where == REST_FROM_FIRST_ROW and np.array_equal(done["hand_rest_verts"], pred["hand_verts"][0])


def test_the_readme_refine_lines_run_as_printed_on_a_file_of_required_keys(required, tmp_path, capsys, monkeypatch):
    """Every ``trainer refine`` line of the README's code blocks, with its own file names, in a folder
    that holds a PREDICTIONS.npz of the required keys only."""
    _, path = required
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```(?:bash|sh)\n(.*?)```", text, re.S)  # command lines; the synopsis is ```text
    lines = [line.split("#")[0].strip() for b in blocks for line in b.splitlines() if line.startswith("trainer refine ")]
    assert lines, "the README prints no trainer refine line"
    monkeypatch.chdir(tmp_path)
    (tmp_path / "PREDICTIONS.npz").write_bytes(path.read_bytes())
    for line in lines:
        args = shlex.split(line)[1:]
        assert "PREDICTIONS.npz" in args, line
        code, out, err = _run(capsys, *args, "--quiet")
        assert code == 0, (line, err)
        outp = Path(args[args.index("--out") + 1])
        assert outp.is_file() and _summary(outp)["n"] == N, line


def test_deepsim_alone_needs_no_simulator_and_says_sr_was_not_simulated(required, tmp_path, capsys):
    pred, path = required
    out = tmp_path / "r.npz"
    code, stdout, err = _run(capsys, "refine", str(path), "--out", str(out), "--procedural-objects", "--budget", "0", "--surrogate",
                                    "default", "--moves", "object+root", "--quiet")
    assert code == 0, err
    assert "SR not simulated" in stdout
    s = _summary(out)
    assert s["simulated"] is False and s["SR_after_pct"] is None and s["simulations_per_sample"] == 0
    assert "workers_busy_s_per_sample" not in s and s["client_cpu_s_per_sample"] > 0
    assert s["predicted_SD_after_cm"] < s["predicted_SD_before_cm"]
    assert s["rest_pose"] == "the procedural hand's rest pose"
    r = np.load(out)
    # the predicted cost never rises (the input is the first point the descent sees), and it moved something
    assert (r["refine_cost_after_cm"] <= r["refine_cost_before_cm"] + 1e-9).all()
    assert (r["refine_cost_after_cm"] < r["refine_cost_before_cm"] - 0.05).sum() >= N // 2
    assert np.abs(r["obj_trans"] - pred["obj_trans"]).max() > 1e-4
    assert set(r.files) >= set(pred) and "hand_rest_verts" not in r.files  # the input's keys, nothing derived


def test_deepsim_alone_with_workers_scores_its_output_and_evaluate_agrees(required, tmp_path, capsys):
    """With workers the input and DeepSim's answer are simulated, the input kept where the answer scores
    worse: checked against an independent scoring of the written file by ``trainer evaluate``."""
    pred, path = required
    out = tmp_path / "r.npz"
    code, stdout, err = _run(capsys, "refine", str(path), "--out", str(out), "--procedural-objects", "--budget", "0", "--surrogate",
                                    "default", "--moves", "object+root", "--local-workers", "2", "--quiet")
    assert code == 0, err
    s = _summary(out)
    assert s["simulated"] and s["simulations_per_sample"] == 2 and s["lost"] == 0
    # how busy each side was: the workers simulated 2 configurations a sample, the client descended
    assert s["workers_busy_s_per_sample"] > 0 and 0 < s["workers_busy_pct"] <= 100
    assert s["client_cpu_s_per_sample"] > 0 and "busy per sample" in stdout
    r = np.load(out)
    assert (r["refine_cost_after_cm"] <= r["refine_cost_before_cm"] + 1e-9).all()
    metrics = tmp_path / "m.json"
    code, _, err = _run(capsys, "evaluate", "--predictions", str(out), "--procedural-objects", "--local-workers", "2", "--json",
                               str(metrics))
    assert code == 0, err
    assert json.loads(metrics.read_text())["r"]["SR_pct"] == pytest.approx(s["SR_after_pct"])


def test_what_cannot_run_is_one_line_and_exit_2(required, tmp_path, capsys, hand):
    pred, path = required
    base = ["refine", str(path), "--out", str(tmp_path / "r.npz"), "--procedural-objects"]
    bad_parts = dict(pred, hand_parts=np.where(pred["hand_parts"] == 15, 14, pred["hand_parts"]))
    np.savez(tmp_path / "parts.npz", **bad_parts)
    for args, msg in ((base + ["--budget", "16", "--surrogate", "default"], "--local-workers"),
                      (base + ["--budget", "0"], "needs --surrogate"),
                      (["refine", str(tmp_path / "parts.npz"), "--out", str(tmp_path / "r.npz"), "--budget", "0", "--procedural-objects",
                        "--surrogate", "default"], "parts")):
        code, _, err = _run(capsys, *args)
        lines = [ln for ln in err.strip().splitlines() if not ln.startswith("warning:")]  # the look-alikes' warning
        assert code == 2 and len(lines) == 1 and msg in lines[0], (args, err)
    assert not (tmp_path / "r.npz").exists()


def test_a_mesh_the_project_does_not_know_is_refined_with_the_default_surrogate(full, hand, tmp_path, capsys):
    """A remeshed hand (four times the vertices, another face list and order), required keys only: its rest
    pose from the first row, the default surrogate reading it through the template's points, searched."""
    rhand = remeshed_hand(hand)
    with torch.no_grad():
        v = rhand(full["pose"], full["betas"], full["trans"]).verts.double().numpy()
    topo = rhand.topology()
    pred = dict(hand_verts=v, hand_faces=topo.faces, hand_parts=topo.parts,
                **{k: full[k] for k in ("obj_name", "obj_rot", "obj_trans")})
    np.savez(tmp_path / "remeshed.npz", **pred)
    out = tmp_path / "r.npz"
    code, _, err = _run(capsys, "refine", str(tmp_path / "remeshed.npz"), "--out", str(out), "--procedural-objects", "--budget", "8",
                               "--surrogate", "default", "--local-workers", "2", "--quiet")
    assert code == 0, err
    s = _summary(out)
    assert s["rest_pose"] == REST_FROM_FIRST_ROW and s["options"]["profile"] == "deepsimho-v1-fast"
    assert s["surrogate"]["screened_per_sample"] >= 128 and s["lost"] == 0
    assert np.load(out)["hand_verts"].shape == v.shape


def test_the_tensor_function_is_the_one_under_the_file(required, hand):
    """``refine`` on tensors and ``refine_predictions`` on the same rows give the same answer (DeepSim
    alone: no simulator), in the caller's dtype and device."""
    pred, _ = required
    table = object_table(pred, None)
    names = list(table.names)
    idx = torch.tensor([names.index(n) for n in pred["obj_name"]])
    t = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    out = refine(t(pred["hand_verts"]), t(pred["obj_rot"]), t(pred["obj_trans"]), names, hand=hand, obj_index=idx,
                 budget=0, moves="object+root")
    assert out.obj_trans.dtype == torch.float32 and out.hand_verts.shape == (N, hand.n_verts, 3)
    ref = refine_predictions(pred, None, table, SearchOptions(budget=0, moves="object+root", profile="deepsimho-v1-fast"),
                             surrogate="default")
    np.testing.assert_allclose(out.obj_trans.numpy(), ref.predictions["obj_trans"], atol=2e-4)
    np.testing.assert_allclose(out.report["predicted_sd_after_m"], ref.report["predicted_sd_after_m"], atol=2e-4)
    with pytest.raises(ValueError, match="label service"):
        refine(t(pred["hand_verts"]), t(pred["obj_rot"]), t(pred["obj_trans"]), names, hand=hand, obj_index=idx,
               budget=16)


def test_the_tensor_example_runs():
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "refine_tensors.py"), "--grasps", "4", "--budget", "8"],
                       capture_output=True, text=True, timeout=400, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "DeepSim alone: predicted SD" in r.stdout and "with the simulator: SR" in r.stdout


def test_mano_predictions_with_mano_dir_get_mano_s_rest_pose_and_the_default_surrogate(full, tmp_path, capsys):
    """MANO's code path with the fixture file (nobody here has MANO's): a file of MANO's mesh, required keys
    only; ``--mano-dir`` gives it MANO's rest pose and wrist, and the default surrogate reads it."""
    from test_mano import write_fixture
    from trainer.hand.mano import load_mano

    write_fixture(tmp_path / "MANO_RIGHT.pkl")
    mano = load_mano(tmp_path)
    n = 4
    with torch.no_grad():
        h = mano(0.1 * torch.randn(n, 48, generator=torch.Generator().manual_seed(0)), None, torch.zeros(n, 3))
    # the file's objects placed against the palm, about where a grasp would hold them
    trans = h.joints[:, 0].double().numpy() + np.array([0.0, 0.03, 0.04])
    pred = dict(hand_verts=h.verts.double().numpy(), hand_faces=mano.faces.numpy(), hand_parts=mano.parts.numpy(),
                obj_name=full["obj_name"][:n], obj_rot=full["obj_rot"][:n], obj_trans=trans)
    np.savez(tmp_path / "mano.npz", **pred)
    out = tmp_path / "r.npz"
    code, stdout, err = _run(capsys, "refine", str(tmp_path / "mano.npz"), "--out", str(out), "--procedural-objects",
                             "--budget", "0", "--surrogate", "default", "--moves", "object+root", "--mano-dir",
                             str(tmp_path), "--quiet")
    assert code == 0, err
    s = _summary(out)
    assert s["rest_pose"] == "the mano-right hand's rest pose" and s["simulated"] is False
    assert s["predicted_SD_after_cm"] <= s["predicted_SD_before_cm"]
    # without --mano-dir the mesh is one the project does not know: the first row is its rest pose
    code, _, err = _run(capsys, "refine", str(tmp_path / "mano.npz"), "--out", str(out), "--procedural-objects",
                        "--budget", "0", "--surrogate", "default", "--quiet")
    assert code == 0, err
    assert _summary(out)["rest_pose"] == REST_FROM_FIRST_ROW


def test_shards_merged_are_the_one_client_s_result(required, tmp_path, capsys):
    """Two clients on the blocks of 128 rows of one 260-row file (blocks 0 and 2, block 1), DeepSim first and
    then the screened search, then ``trainer merge``: bit for bit the refined arrays and report of one
    client's run of the whole file; a shard missing is one line and exit 2."""
    pred, _ = required
    reps = 26  # 260 rows: the ten noisy grasps, each copy's object moved by its own few tenths of a millimetre
    big = {k: (np.concatenate([v] * reps) if k in ("hand_verts", "obj_name", "obj_rot", "obj_trans") else v)
           for k, v in pred.items()}
    big["obj_trans"] = big["obj_trans"] + np.random.default_rng(0).normal(0, 3e-4, big["obj_trans"].shape)
    path = tmp_path / "big.npz"
    np.savez(path, **big)
    # 8 simulations: 5 driving, DeepSim's answer and 4 drawn candidates a row, so each row's generator counts;
    # 4 steps of DeepSim's descent (not 40): each block's descent still shapes the answer, at a tenth of the time
    common = ["--procedural-objects", "--budget", "8", "--surrogate", "default", "--moves", "object+root",
              "--descent-steps", "4",
              "--local-workers", "2", "--label-cache", str(tmp_path / "labels.sqlite"), "--quiet"]
    code, _, err = _run(capsys, "refine", str(path), "--out", str(tmp_path / "whole.npz"), *common)
    assert code == 0, err
    shards = [tmp_path / f"shard{i}.npz" for i in range(2)]
    for i, out in enumerate(shards):
        code, _, err = _run(capsys, "refine", str(path), "--out", str(out), "--shard", f"{i}/2", *common)
        assert code == 0, err
    assert [len(np.load(p)["obj_name"]) for p in shards] == [128 + 4, 128]
    code, _, err = _run(capsys, "merge", str(tmp_path / "merged.npz"), *map(str, shards[::-1]))
    assert code == 0, err
    whole, merged = np.load(tmp_path / "whole.npz"), np.load(tmp_path / "merged.npz")
    assert set(whole.files) == set(merged.files)
    for k in whole.files:  # bit-identical: every batch of a shard is the whole run's
        assert merged[k].dtype == whole[k].dtype and np.array_equal(merged[k], whole[k], equal_nan=whole[k].dtype.kind == "f"), k
    s, m = _summary(tmp_path / "whole.npz"), _summary(tmp_path / "merged.npz")
    assert s["start"] == "deepsim" and (m["n"], m["gained"], m["lost"]) == (s["n"], s["gained"], s["lost"])
    assert m["SR_after_pct"] == pytest.approx(s["SR_after_pct"])
    assert (tmp_path / "merged.csv").read_text() == (tmp_path / "whole.csv").read_text()
    code, _, err = _run(capsys, "merge", str(tmp_path / "bad.npz"), str(shards[0]))
    assert code == 2 and len(err.strip().splitlines()) == 1 and "missing" in err, err
    code, _, err = _run(capsys, "refine", str(path), "--out", str(tmp_path / "x.npz"), "--shard", "2/2", *common)
    assert code == 2 and "0 <= I < N" in err

def test_the_sheet_shows_the_largest_gains_one_kept_and_one_still_unstable():
    from trainer.refine.pictures import chosen_samples

    report = {"stable_before": np.array([0, 0, 0, 1, 0, 0], bool), "stable_after": np.array([1, 1, 0, 1, 1, 0], bool),
              "sd_before_m": np.array([0.05, 0.09, 0.04, 0.002, 0.03, 0.2]),
              "sd_after_m": np.array([0.004, 0.003, 0.05, 0.002, 0.001, 0.12]),
              "kept_input": np.array([0, 0, 0, 1, 0, 0], bool)}
    # gains by their drop in SD (8.7, 4.6, 2.9 cm), then the kept input, then the worst still unstable
    assert chosen_samples(report, n_gains=3) == [(1, "gained"), (0, "gained"), (4, "gained"), (3, "kept as it was"),
                                                 (5, "still unstable")]
    assert chosen_samples(report, n_gains=1)[:2] == [(1, "gained"), (3, "kept as it was")]


def test_refine_pictures_draws_the_chosen_samples_before_and_after(required, tmp_path, capsys):
    from PIL import Image

    from trainer.refine.pictures import TILE_PX, chosen_samples

    _, path = required
    out = tmp_path / "r.npz"
    code, _, err = _run(capsys, "refine", str(path), "--out", str(out), "--procedural-objects", "--local-workers", "2",
                        "--surrogate", "default", "--budget", "4", "--pictures", str(tmp_path / "pics"), "--quiet")
    assert code == 0, err
    with np.load(out) as d:
        report = {k: d[f"refine_{k}"] for k in ("stable_before", "stable_after", "sd_before_m", "sd_after_m",
                                               "kept_input")}
    rows = chosen_samples(report)
    sheet = tmp_path / "pics" / "refinement.png"
    assert rows and sheet.is_file() and f"wrote {sheet}" in err
    img = np.asarray(Image.open(sheet).convert("L"), np.float64)
    assert img.shape == (len(rows) * (TILE_PX + 22), 2 * TILE_PX)
    tiles = [img[k * (TILE_PX + 22) + 22:(k + 1) * (TILE_PX + 22), c * TILE_PX:(c + 1) * TILE_PX]
             for k in range(len(rows)) for c in (0, 1)]
    assert all((t < 200).mean() > 0.02 for t in tiles)  # every tile shows a hand and an object, not the background


def test_a_row_the_audit_could_not_repair_is_marked_and_the_command_exits_3(required, tmp_path, capsys, monkeypatch):
    """What ``trainer refine`` does with a row the audit's settle marks (a quarantined worker's label that
    could not be simulated again): the output is written, the row's ``refine_audit_unrepaired`` is set and
    the summary counts it, and the command exits with status 3. The audit's settle is the real one, with
    the first scored row of the run then marked as settle marks it (repairs.unrepaired_result)."""
    from trainer.labels import pool as pool_mod
    from trainer.labels.repairs import unrepaired_result

    real = pool_mod.SimPool.settle
    marked = []

    def settle(self, jobs, results, wait_s=0.0, timeout_s=None):
        out = real(self, jobs, results, wait_s, timeout_s)
        if wait_s != 0.0 and not marked:  # the scored rows the output reports (waited for)
            out.results[0] = unrepaired_result(out.results[0], "the label came from worker w, quarantined")
            out.unrepaired.append(0)
            marked.append(jobs[0].job_id)
        return out

    monkeypatch.setattr(pool_mod.SimPool, "settle", settle)
    _, path = required
    out = tmp_path / "r.npz"
    code, _, err = _run(capsys, "refine", str(path), "--out", out, "--budget", "4", "--local-workers", "2",
                        "--procedural-objects", "--profile", "deepsimho-v1-fast")
    assert code == 3 and marked, err[-2000:]
    with np.load(out) as d:
        assert d["refine_audit_unrepaired"].sum() == 1
    assert _summary(out)["unrepaired"] == 1
