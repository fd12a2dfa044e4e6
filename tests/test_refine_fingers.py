"""The search's wider reach (trainer/refine/fingers.py, trainer/deepsim/surrogates): fingers that curl through the
hand model and stay within its limits, the hand's parameters fitted where a file has only vertices, a
surrogate that screens candidates without breaking the guarantee, and surrogates refused for another
hand or profile."""

import copy

import numpy as np
import pytest
import torch
from helpers import run_trainer
from scipy.spatial.transform import Rotation

from trainer.deepsim import bank as bk
from trainer.data.grasp_sets import grasp_arrays
from trainer.hand import load_hand
from protocol import get_profile
from trainer.evaluation.evaluate import simulate
from trainer.evaluation.predictions import PredictionsError, check_predictions, object_table, topology
from trainer.labels.jobs import stable_flags
from trainer.refine.fingers import FINGER_JOINTS, FINGERS, Articulation, fit_articulation, flexion_axes, palm_frame
from trainer.deepsim.noise import Noise
from trainer.refine.options import Layout, SearchOptions
from trainer.refine.search import Rows
from trainer.refine.run import refine_predictions
from trainer.deepsim.surrogates import SurrogateError, load_surrogate

OBJECTS = ["061_foam_brick", "005_tomato_soup_can", "025_mug"]
N = 10
FAST = dict(profile="deepsimho-v1-fast", score_profile="deepsimho-v1-fast")
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def hand():
    return load_hand("procedural")


@pytest.fixture(scope="module")
def predictions(hand, tmp_path_factory):
    """N noisy synthetic grasps (the refinement benchmark's noise) as a PREDICTIONS dict with the hand's
    articulation, and its file."""
    from trainer.data.synth import SynthGenerator

    gen = SynthGenerator(copy.deepcopy(hand), OBJECTS, 12, image_size=64)
    g = grasp_arrays(gen, range(N), sorted(OBJECTS))
    cfg, *_ = bk.chunk_configs(hand, g, bk.BankSpec(noisy=1, noisy_wide=0, perturbed=0), Noise(), 12, 0)
    gt, noisy = cfg.select(slice(0, N)), cfg.select(slice(N, None))
    with torch.no_grad():
        out, gt_out = hand(noisy.rot, noisy.betas, noisy.trans), hand(gt.rot, gt.betas, gt.trans)
    pose = Rotation.from_matrix(noisy.rot.double().numpy().reshape(-1, 3, 3)).as_rotvec().reshape(N, 16, 3)
    pred = dict(hand_verts=out.verts.double().numpy(), joints3d=out.joints.double().numpy(),
                hand_faces=hand.faces.numpy(), hand_parts=hand.parts.numpy(),
                obj_name=np.array(sorted(OBJECTS))[noisy.obj_index.numpy()], obj_rot=noisy.obj_rot.double().numpy(),
                obj_trans=noisy.obj_trans.double().numpy(), gt_joints3d=gt_out.joints.double().numpy(),
                gt_obj_rot=gt.obj_rot.double().numpy(), gt_obj_trans=gt.obj_trans.double().numpy(),
                hand_rest_verts=hand.topology().rest_verts, hand_model=np.array("procedural"), hand_pose=pose,
                hand_betas=noisy.betas.double().numpy(), hand_trans=noisy.trans.double().numpy(),
                data_kind=np.array("synthetic"))
    path = tmp_path_factory.mktemp("fingers") / "pred.npz"
    np.savez(path, **pred)
    return check_predictions(pred), path


def _beyond(pose_aa: np.ndarray, hand) -> np.ndarray:
    """(N, 15, 3) how far each finger joint's axis-angle is outside its limits (0 inside)."""
    lim = hand.joint_limits.double().numpy()
    f = pose_aa.reshape(-1, 16, 3)[:, 1:]
    return np.maximum(lim[..., 0] - f, 0.0) + np.maximum(f - lim[..., 1], 0.0)


def _within(pose_aa: np.ndarray, hand) -> bool:
    lim = hand.joint_limits.double().numpy()
    f = pose_aa.reshape(-1, 16, 3)[:, 1:]
    return bool(((f >= lim[..., 0] - 1e-9) & (f <= lim[..., 1] + 1e-9)).all())


def test_the_fingers_curl_towards_the_palm_about_their_flexion_axes(hand):
    axes = flexion_axes(hand)
    # the four fingers bend about the model's +z (bone along +x, the palm facing +y: procedural.py)
    four = [j - 1 for f in FINGERS[1:] for j in FINGER_JOINTS[f]]
    assert (axes[four, 2] > 0.95).all()
    # curling a flat hand's finger by 0.3 rad moves its tip towards the palm (+y) and nothing else
    art = Articulation(hand, np.zeros((5, 16, 3)), np.zeros((5, hand.n_shape)), np.zeros((5, 3)), np.zeros(5))
    curl = 0.3 * np.eye(5)
    dv, dj = art.displacement(np.arange(5), curl)
    tips = [4, 8, 12, 16, 20]  # the 21 keypoints' fingertips: thumb, index, middle, ring, little
    for f in range(5):
        moved = np.linalg.norm(dj[f], axis=-1) > 1e-6
        assert moved[tips[f]] and moved.sum() <= 4  # its own joints and tip, no other finger's
        if f > 0:
            assert dj[f, tips[f], 1] > 0.01  # at least 1 cm towards the palm
    # the thumb turns towards the grasp centre in front of the palm
    _, centre = palm_frame(hand)
    with torch.no_grad():
        tip = hand.rest().joints[0, 4].double().numpy()
    assert np.linalg.norm(tip + dj[0, 4] - centre) < np.linalg.norm(tip - centre) - 0.005
    # no move is no change at all
    dv0, dj0 = art.displacement(np.arange(5), np.zeros((5, 5)))
    assert not dv0.any() and not dj0.any()


def test_curled_fingers_stay_within_the_joint_limits(hand):
    g = torch.Generator().manual_seed(3)
    pose = hand.axis_angle(hand.random_pose(16, g)).double().numpy()  # within the limits by construction
    assert _within(pose, hand)
    art = Articulation(hand, pose, np.zeros((16, hand.n_shape)), np.zeros((16, 3)), np.zeros(16))
    for c in (1.5, -1.5):
        assert _within(art.curled(np.arange(16), np.full((16, 5), c)).numpy(), hand)
    # a joint the input had outside its limits goes no further out
    out = pose.copy()
    out[:, 2, 2] = hand.joint_limits[1, 2, 1].item() + 0.3  # index PIP flexed past its limit
    art = Articulation(hand, out, np.zeros((16, hand.n_shape)), np.zeros((16, 3)), np.zeros(16))
    bent = art.curled(np.arange(16), np.full((16, 5), 1.0)).numpy()
    assert np.allclose(bent[:, 2, 2], out[:, 2, 2])


def test_the_hand_model_is_fitted_to_vertices_alone(hand):
    g = torch.Generator().manual_seed(5)
    pose = hand.random_pose(6, g)
    pose[:, :3] *= 0.5
    betas, trans = torch.randn(6, hand.n_shape, generator=g), torch.randn(6, 3, generator=g) * 0.1
    with torch.no_grad():
        verts = hand(pose, betas, trans).verts.double().numpy()
    art = fit_articulation(hand, verts)
    assert art.fit_error_mm.max() < 4.0, art.fit_error_mm  # mm, mean over the vertices
    v, _ = art.base()
    assert 1e3 * np.linalg.norm(v - verts, axis=-1).mean() < 4.0


def test_finger_moves_go_through_the_hand_model_and_keep_the_guarantee(hand, predictions, shared_pool):
    pred, _ = predictions
    table = object_table(pred, None)
    res = refine_predictions(pred, shared_pool, table, SearchOptions(budget=16, moves="object+root+fingers", **FAST))
    rep, out = res.report, res.predictions
    assert (rep["cost_after_cm"] <= rep["cost_before_cm"] + 1e-9).all() and res.summary["lost"] == 0
    assert (rep["simulations"] == 16).all()
    assert (rep["fingers_curl_deg"] > 0).any() and (rep["joints_moved_mm"][rep["kept_input"]] == 0).all()
    # the refined file's parameters reproduce its mesh through the model, within the limits
    with torch.no_grad():
        v = hand(torch.tensor(out["hand_pose"]).float(), torch.tensor(out["hand_betas"]).float(),
                 torch.tensor(out["hand_trans"]).float()).verts.double().numpy()
    assert np.abs(v - out["hand_verts"]).max() < 1e-5
    # every joint of every moved hand within its limits, or no further out than the input had it
    moved_fingers = rep["fingers_curl_deg"] > 0
    assert (_beyond(out["hand_pose"][moved_fingers], hand) <= _beyond(pred["hand_pose"][moved_fingers], hand) + 1e-9).all()
    # never worse, simulated again from the file: every input stable under the scoring profile still is
    again = stable_flags(simulate(shared_pool, out, topology(out), table, get_profile(res.summary["options"]["score_profile"])))
    assert (again | ~rep["stable_before"]).all() and (again == rep["stable_after"]).all()
    # a file with vertices alone: the articulation is fitted, and a zero move is still the input exactly
    bare = {k: v for k, v in pred.items() if k not in ("hand_model", "hand_pose", "hand_betas", "hand_trans")}
    from trainer.refine.fingers import articulation_of

    art = articulation_of(bare, hand)
    rows = Rows.of(bare["hand_verts"], bare["joints3d"], bare["obj_rot"], bare["obj_trans"],
                   [table.model_of(n) for n in bare["obj_name"]], articulation=art)
    m = rows.move(np.arange(N), np.zeros((N, 17)), Layout(root=True, fingers=True))
    assert np.array_equal(m.verts, bare["hand_verts"]) and np.array_equal(m.joints, bare["joints3d"])


def _watch_the_screen(monkeypatch) -> list:
    """Record every Screen.score_moves call (rows, moves, guesses) and every Rows.move call after it."""
    from trainer.refine.search import Rows, Screen

    calls, score, move = [], Screen.score_moves, Rows.move

    def scored(self, rows, i, d, layout, by="sd"):
        out = score(self, rows, i, d, layout, by)
        calls.append(("screen", np.array(i), np.array(d), out[1].copy(), out[2].copy()))
        return out

    def moved(self, i, d, layout):
        calls.append(("move", np.array(i), np.array(d)))
        return move(self, i, d, layout)

    monkeypatch.setattr(Screen, "score_moves", scored)
    monkeypatch.setattr(Rows, "move", moved)
    return calls


def _assert_the_simulated_are_the_best_ranked(calls: list, opts) -> None:
    """After each screened round, the candidates simulated for a row are its best ranked ones: no candidate
    left out ranks better (the surrogate's SD plus the proximity cost) than one simulated, except the
    round's first (the input or the start), which is always simulated."""
    from trainer.refine.search import proximity_cm

    rounds = 0
    for k, c in enumerate(calls):
        if c[0] != "screen":
            continue
        _, i, d, guess, fingers_sq = c
        nxt = next(x for x in calls[k + 1:] if x[0] == "move")  # the simulated candidates of this round
        rank = guess + proximity_cm(d, opts, fingers_sq)
        for r in np.unique(i):
            cand, g, picked = d[i == r], rank[i == r], nxt[2][nxt[1] == r]
            chosen = np.array([np.flatnonzero((cand == p).all(1))[0] for p in picked])  # each one screened
            chosen = chosen[chosen != 0] if rounds == 0 else chosen  # the given first is not ranked
            left = np.setdiff1d(np.arange(1 if rounds == 0 else 0, len(cand)), chosen)
            assert len(chosen) and g[chosen].max() <= g[left].min(), (rounds, r)
        rounds += 1
    assert rounds >= 1


def test_the_default_surrogate_screens_and_never_makes_an_output_worse(predictions, tmp_path, monkeypatch):
    from trainer.labels.service import LabelService

    pred, _ = predictions
    table = object_table(pred, None)
    sur = load_surrogate("default")
    with LabelService(local_workers=2, label_cache=tmp_path / "labels.sqlite") as service:  # the Python API's way in
        res = refine_predictions(pred, service, table, SearchOptions(budget=16, screen=64, start="input"),
                                 surrogate=sur)  # the screen alone (with a surrogate the default starts from DeepSim)
        # the screen's picks, watched: every screened round's scores, then the candidates moved to be simulated
        watched = _watch_the_screen(monkeypatch)
        opts = SearchOptions(budget=16, screen=64, start="input")
        refine_predictions(pred, service, table, opts, surrogate=sur)
    _assert_the_simulated_are_the_best_ranked(watched, opts)
    rep, s = res.report, res.summary
    assert (rep["cost_after_cm"] <= rep["cost_before_cm"] + 1e-9).all() and s["lost"] == 0
    assert (rep["simulations"] == 16).all()  # screening costs no simulation
    st = s["surrogate"]
    assert st["screened_per_sample"] == 64 and st["simulated"] == N * 11 and np.isfinite(st["AE_mm"])
    # the card says what it was trained for and how well it does, beside a constant and the floor
    card = sur.card
    assert card["hand_model"] == "procedural" and card["profile"] == "deepsimho-v1-fast"
    assert card["heldout"]["AE_mm"] < card["constant"]["AE_mm"] and card["floor"]["object"]["floor_mm"] > 0


def test_a_surrogate_for_another_hand_or_profile_is_refused_with_one_line(predictions, tmp_path, capsys):
    pred, path = predictions
    sur = load_surrogate("default")
    parts = np.where(pred["hand_parts"] == 15, 14, pred["hand_parts"])  # a hand without the thumb's tip part
    with pytest.raises(SurrogateError, match="trained for the procedural hand's parts"):
        sur.check(pred["hand_faces"], parts, "deepsimho-v1-fast")
    with pytest.raises(SurrogateError, match="trained on deepsimho-v1-fast labels"):
        sur.check(pred["hand_faces"], pred["hand_parts"], "deepsimho-v1")
    other = {k: v for k, v in np.load(path).items()}
    other["hand_parts"] = parts
    np.savez(tmp_path / "other.npz", **other)
    for args, msg in (([str(tmp_path / "other.npz")], "trained for the procedural hand's parts"),
                      ([str(path), "--profile", "deepsimho-v1"], "trained on deepsimho-v1-fast labels"),
                      ([str(path), "--surrogate", str(tmp_path / "none.pt")], "no such file")):
        extra = [] if "--surrogate" in args else ["--surrogate", "default"]
        p = run_trainer(capsys, "refine", *args, "--out", tmp_path / "r.npz", "--local-workers", "1", *extra)
        err = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(err) == 1 and msg in err[0], err
    assert not (tmp_path / "r.npz").exists()


def test_the_articulation_keys_come_together(predictions):
    pred, _ = predictions
    with pytest.raises(PredictionsError, match="'hand_betas', 'hand_trans' missing"):
        check_predictions({k: v for k, v in pred.items() if k not in ("hand_betas", "hand_trans")})
    with pytest.raises(PredictionsError, match="'hand_pose' has shape"):
        check_predictions({**pred, "hand_pose": pred["hand_pose"][:, :15]})


def test_the_move_sets_and_the_finger_weight_from_the_command_line(predictions, tmp_path, capsys):
    """``--moves object+fingers`` curls fingers and leaves the root; ``object+root+fingers`` moves both; a
    larger ``--finger-weight`` makes the fingers' moves dearer, so they curl less; ``--search-hand`` with
    another ``--moves`` is one line and exit 2. DeepSim alone (budget 0): no workers needed."""
    _, path = predictions

    def refine(name, *extra):
        out = tmp_path / f"{name}.npz"
        p = run_trainer(capsys, "refine", str(path), "--out", out, "--budget", "0", "--surrogate", "default",
                        *extra)
        assert p.returncode == 0, p.stderr[-2000:]
        with np.load(out) as d:
            return {k: d[f"refine_{k}"] for k in ("hand_moved_mm", "hand_turned_deg", "fingers_curl_deg",
                                                   "obj_moved_mm")}

    fingers = refine("f", "--moves", "object+fingers")
    assert (fingers["hand_moved_mm"] == 0).all() and (fingers["hand_turned_deg"] == 0).all()
    assert (fingers["fingers_curl_deg"] > 0).sum() >= N // 2
    both = refine("rf", "--moves", "object+root+fingers")
    assert (both["hand_moved_mm"] > 0).sum() >= N // 2 and (both["fingers_curl_deg"] > 0).sum() >= N // 2
    cheap = refine("cheap", "--moves", "object+fingers", "--finger-weight", "0.05")
    dear = refine("dear", "--moves", "object+fingers", "--finger-weight", "500")
    assert dear["fingers_curl_deg"].mean() < 0.5 * cheap["fingers_curl_deg"].mean()
    p = run_trainer(capsys, "refine", str(path), "--out", tmp_path / "x.npz", "--budget", "0", "--surrogate",
                    "default", "--search-hand", "--moves", "object+fingers")
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and "--search-hand" in err[0] and not (tmp_path / "x.npz").exists()
