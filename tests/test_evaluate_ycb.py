"""`trainer evaluate --predictions` against real YCB models (a fixture root) or, by choice, the procedural
look-alikes; real-data predictions need one or the other. The command runs in this process (helpers.run_trainer)."""

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from helpers import run_trainer, write_ycb_obj

from trainer.hand import load_hand
from trainer.objects import load_object

OBJECT = "061_foam_brick"  # procedural: a 5 x 5 x 7.5 cm box
FIXTURE_M = (0.03, 0.04, 0.06)  # the fixture's "real" model: a 3 x 4 x 6 cm box about its origin
N = 2

pytestmark = pytest.mark.timeout(300)


def _mce_cm(corners: np.ndarray) -> float:
    """MCE of a prediction turned by 180 degrees about z from its ground truth: each corner (x, y, z)
    lands on (-x, -y, z), 2 |(x, y)| away, i.e. the diagonal of the box's x-y extents for a centred box."""
    return 100 * float(np.linalg.norm(2 * corners[:, :2], axis=1).mean())


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval_ycb")
    box = trimesh.creation.box(extents=FIXTURE_M)
    write_ycb_obj(tmp / "ycb" / "models" / OBJECT / "textured_simple.obj", box.vertices, box.faces)
    hand = load_hand()
    rest = hand.rest()
    verts, joints = rest.verts[0].double().numpy(), rest.joints[0].double().numpy()
    # The object well away from the hand (it falls: unstable); predicted at the identity, the ground truth
    # turned by 180 degrees about z, at the same place: MCE depends only on the object's extents.
    trans = np.tile(joints[0] + [0.0, 0.0, 0.5], (N, 1))
    pred = dict(hand_verts=np.tile(verts, (N, 1, 1)), hand_faces=hand.faces.numpy(), hand_parts=hand.parts.numpy(),
                joints3d=np.tile(joints, (N, 1, 1)), gt_joints3d=np.tile(joints, (N, 1, 1)),
                obj_name=np.array([OBJECT] * N), obj_rot=np.tile(np.eye(3), (N, 1, 1)), obj_trans=trans,
                gt_obj_rot=np.tile(np.diag([-1.0, -1.0, 1.0]), (N, 1, 1)), gt_obj_trans=trans)
    real = tmp / "real.npz"
    np.savez(real, **pred, data_kind=np.array("dexycb"))
    unnamed = tmp / "unnamed.npz"  # another method's file: no data_kind, YCB objects
    np.savez(unnamed, **pred)
    synthetic = tmp / "synthetic.npz"
    np.savez(synthetic, **pred, data_kind=np.array("synthetic"))
    return tmp, real, unnamed, synthetic


def evaluate(capsys, *args):
    return run_trainer(capsys, "evaluate", *args)


def _table(p, path):
    assert p.returncode == 0, p.stderr
    return next(iter(json.loads(Path(path).read_text()).values()))


def test_real_data_is_scored_against_the_models_under_ycb_root(files, capsys):
    tmp, real, _, _ = files
    p = evaluate(capsys, "--predictions", real, "--ycb-root", tmp / "ycb", "--local-workers", 1, "--json", tmp / "ycb.json")
    m = _table(p, tmp / "ycb.json")
    assert "procedural" not in p.stderr
    fixture = load_object(OBJECT, tmp / "ycb")
    assert fixture.source == str((tmp / "ycb" / "models" / OBJECT / "textured_simple.obj").resolve())
    assert m["MCE_cm"] == pytest.approx(100 * np.hypot(*FIXTURE_M[:2])) == pytest.approx(_mce_cm(fixture.corners))
    assert m["MJE_cm"] == pytest.approx(0.0) and m["n"] == N and m["SR_pct"] == 0.0  # nothing holds it

    # The same file against the procedural look-alike, by choice: its larger box gives a larger MCE.
    p = evaluate(capsys, "--predictions", real, "--procedural-objects", "--local-workers", 1, "--json", tmp / "proc.json")
    m_proc = _table(p, tmp / "proc.json")
    warning = [line for line in p.stderr.splitlines() if "procedural look-alike" in line]
    assert len(warning) == 1 and "not the real YCB meshes" in warning[0]
    assert m_proc["MCE_cm"] == pytest.approx(_mce_cm(load_object(OBJECT).corners)) == pytest.approx(100 * np.hypot(0.05, 0.05))


@pytest.mark.parametrize("which", ["real", "unnamed"])
def test_real_data_without_ycb_root_or_procedural_objects_exits_2_with_one_line(files, which, capsys):
    tmp, real, unnamed, _ = files
    p = evaluate(capsys, "--predictions", {"real": real, "unnamed": unnamed}[which], "--local-workers", 1)
    assert p.returncode == 2 and p.stdout == ""
    assert len(p.stderr.strip().splitlines()) == 1
    assert "--ycb-root" in p.stderr and "--procedural-objects" in p.stderr
    assert ("dexycb" if which == "real" else "no data_kind") in p.stderr


def test_synthetic_predictions_need_no_flag_and_a_missing_root_is_one_line(files, capsys):
    tmp, _, _, synthetic = files
    p = evaluate(capsys, "--predictions", synthetic, "--local-workers", 1, "--json", tmp / "synth.json")
    m = _table(p, tmp / "synth.json")
    assert "procedural" not in p.stderr
    assert m["MCE_cm"] == pytest.approx(100 * np.hypot(0.05, 0.05))
    p = evaluate(capsys, "--predictions", synthetic, "--ycb-root", tmp / "nope", "--local-workers", 1)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "no such folder" in p.stderr


@pytest.fixture(scope="module")
def dexycb_checkpoint(tmp_path_factory):
    """A checkpoint of a DexYCB configuration (untrained weights; its data set is not there)."""
    import torch

    from trainer.training.config import load_config
    from trainer.training.factory import build_base_net

    tmp = tmp_path_factory.mktemp("eval_ckpt")
    cfg = load_config("dexycb", ["model.hand=procedural", "model.backbone=resnet18", "model.image_size=64",
                                 "model.deconv_channels=16", "train.use_deepsim=false", f"data.root={tmp / 'none'}"])
    net = build_base_net(cfg, load_hand(), 0.15, imagenet=False)
    path = tmp / "run" / "checkpoint.pt"
    path.parent.mkdir()
    torch.save({"config": cfg.to_dict(), "net": net.state_dict(), "depth_radius_m": 0.15}, path)
    return path


def test_a_real_data_checkpoint_needs_a_ycb_root_or_procedural_objects(dexycb_checkpoint, files, capsys):
    tmp = files[0]
    p = evaluate(capsys, "--checkpoint", dexycb_checkpoint, "--local-workers", 1)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "dexycb data needs --ycb-root DIR" in p.stderr and "--procedural-objects" in p.stderr
    # Past the choice, both stop at the data set, which this test does not have.
    for choice in (["--procedural-objects"], ["--ycb-root", tmp / "ycb"]):
        p = evaluate(capsys, "--checkpoint", dexycb_checkpoint, *choice, "--local-workers", 1)
        assert p.returncode == 2 and "needs --ycb-root" not in p.stderr
        assert ("not the real YCB meshes" in p.stderr) == (choice == ["--procedural-objects"])
