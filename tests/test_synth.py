"""The synthetic data set: labels, projections, determinism, resumption, the split."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import run_trainer

from protocol import DEEPSIMHO_V1
from trainer.data.crop import project
from trainer.data.synth import (
    UPRIGHT_ELEVATION_DEG,
    UPRIGHT_ROLL_DEG,
    SyntheticDataset,
    SynthGenerator,
    generate,
    render_scene,
    sample_path,
    upright_rotation,
)
from trainer.hand import load_hand
from trainer.pictures.render import MeshRenderer


def test_manifest_counts_split_and_labels(tiny_synth):
    root, m = tiny_synth
    assert m["num"] == 24 and sum(m["kinds"].values()) == 24 and m["status"].get("ok", 0) >= 22
    assert m["profile"] == DEEPSIMHO_V1.name and m["profile_hash"] == DEEPSIMHO_V1.hash
    assert 0.0 < m["stable_fraction"] < 1.0
    train, test = m["splits"]["train"], m["splits"]["test"]
    assert not set(train) & set(test) and len(train) + len(test) + len(m["test_excluded_unstable"]) == 24
    ds = SyntheticDataset(root, "test")
    assert all(ds[k].gt_stable for k in range(len(ds)))  # the test set keeps only stable ground truth
    assert sum(m["sd_histogram"]["counts"]) == m["status"]["ok"]


def test_a_held_out_test_set_puts_every_stable_sample_in_the_test_split(tiny_synth, tmp_path):
    import shutil

    from trainer.data.synth import in_test_split, write_manifest

    root, m = tiny_synth
    shutil.copytree(root / "samples", tmp_path / "samples")
    labels = [np.load(sample_path(root, i)) for i in range(24)]
    stable = {i for i, d in enumerate(labels) if d["gt_stable"] and str(d["status"]) == "ok"}
    kw = dict(num=24, seed=0, image_size=64, hand=load_hand(), topology_hash=m["hand_topology"],
              objects=m["objects"], profile=DEEPSIMHO_V1, generated=0, seconds=0.0)
    held_out = write_manifest(tmp_path, test_fraction=1.0, **kw)
    assert held_out["test_fraction"] == 1.0 and held_out["splits"]["train"] == []
    assert set(held_out["splits"]["test"]) == stable
    assert set(held_out["test_excluded_unstable"]) == set(range(24)) - stable
    assert len(SyntheticDataset(tmp_path, "test")) == len(stable)
    train_only = write_manifest(tmp_path, test_fraction=0.0, **kw)
    assert train_only["splits"]["train"] == list(range(24)) and train_only["splits"]["test"] == []
    # a sample's split is its own draw: the default fraction's split is what the fixture's manifest says
    assert [i for i in range(24) if in_test_split(0, i)] == sorted(m["splits"]["test"] + m["test_excluded_unstable"])


def test_synth_refuses_a_test_fraction_outside_0_1(tmp_path):
    out = tmp_path / "bad"
    r = subprocess.run([sys.executable, "-m", "trainer", "synth", "--out", str(out), "--num", "5",
                        "--test-fraction", "2", "--local-workers", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--test-fraction must be in [0, 1]" in r.stderr and not out.exists()
    r = subprocess.run([sys.executable, "-m", "trainer", "synth", "--out", str(out), "--num", "4",
                        "--views", "sideways", "--local-workers", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "argument --views: invalid choice: 'sideways'" in r.stderr and not out.exists()


def test_samples_are_consistent_and_2d_joints_are_projections(tiny_synth):
    root, m = tiny_synth
    hand = load_hand().double()
    ds = SyntheticDataset(root, "train")
    for k in range(len(ds)):
        s = ds[k].check()
        np.testing.assert_allclose(s.joints2d, project(s.joints3d, s.K), atol=1e-9)
        out = hand(torch.tensor(s.hand_pose)[None], torch.tensor(s.hand_betas)[None], torch.tensor(s.hand_trans)[None])
        np.testing.assert_allclose(out.verts[0].numpy(), s.hand_verts, atol=1e-9)
        np.testing.assert_allclose(out.joints[0].numpy(), s.joints3d, atol=1e-9)
        assert s.image.shape == (64, 64, 3) and np.all(s.bbox[:2] < s.bbox[2:])


def test_projected_joints_land_on_the_rendered_hand():
    hand = load_hand()
    gen = SynthGenerator(hand, ["005_tomato_soup_can", "061_foam_brick"], seed=3, image_size=160)
    on_hand = total = 0
    with MeshRenderer(160, 160) as r:
        for i in range(6):
            sc = gen.scene(i)
            _, seg = render_scene(r, sc, hand.faces.numpy())
            uv = np.round(project(sc.joints3d, sc.K) - 0.5).astype(int)
            for u, v in uv:
                assert 0 <= u < 160 and 0 <= v < 160
                window = seg[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3]
                total += 1
                on_hand += bool((window == 0).any())
                assert (window >= 0).any(), "a joint projects onto background"  # hand, or the object in front
    assert on_hand / total > 0.8


def test_rendering_works_when_mujoco_was_imported_first_without_a_backend():
    # MuJoCo reads MUJOCO_GL once, at its first import; without it, it picks GLFW, which needs a display.
    code = """
import os
import mujoco, simworker
from mujoco.rendering.classic import gl_context
assert not gl_context._MUJOCO_GL
import trimesh
from trainer.pictures.render import MeshRenderer, MeshSpec, intrinsics
box = trimesh.creation.box((0.1, 0.1, 0.1))
with MeshRenderer(32, 32) as r:
    rgb, seg = r.render([MeshSpec(box.vertices + [0, 0, 0.5], box.faces)], intrinsics(32, 32), segmentation=True)
print(r.backend, (seg == 0).mean() > 0.02, (seg == -1).mean() > 0.5)
"""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "PYOPENGL_PLATFORM")}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["egl", "True", "True"]


def test_same_seed_same_scene_and_different_seed_different():
    hand = load_hand()
    a = SynthGenerator(hand, ["005_tomato_soup_can"], seed=1, image_size=64).scene(5)
    b = SynthGenerator(hand, ["005_tomato_soup_can"], seed=1, image_size=64).scene(5)
    c = SynthGenerator(hand, ["005_tomato_soup_can"], seed=2, image_size=64).scene(5)
    np.testing.assert_array_equal(a.verts, b.verts)
    assert not np.allclose(a.verts, c.verts)


def test_upright_views_keep_the_object_up_and_turn_it_about_the_vertical():
    # The object's +z, seen by a camera looking down by e and rolled by r: Rz(r) (0, -cos e, -sin e), so its
    # component along the camera's -y is cos(e) cos(r) and along -z (towards the camera) sin(e), whatever the yaw.
    rng = np.random.default_rng(0)
    rots = np.stack([upright_rotation(rng) for _ in range(400)])
    np.testing.assert_allclose(rots @ rots.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rots.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-12)
    up = rots[:, :, 2]
    e_lo, e_hi = np.radians(UPRIGHT_ELEVATION_DEG)
    assert np.all(-up[:, 2] >= np.sin(e_lo) - 1e-12) and np.all(-up[:, 2] <= np.sin(e_hi) + 1e-12)
    assert np.all(-up[:, 1] >= np.cos(e_hi) * np.cos(np.radians(UPRIGHT_ROLL_DEG)) - 1e-12)
    # The yaw is uniform: the object's x axis points every way round its up axis (measured from the camera's
    # x axis projected on the plane normal to up): all four quadrants, each about a quarter of the draws.
    h1 = np.array([1.0, 0, 0]) - up[:, :1] * up
    h1 /= np.linalg.norm(h1, axis=1, keepdims=True)
    h2 = np.cross(up, h1)
    x = rots[:, :, 0]
    heading = np.degrees(np.arctan2((x * h2).sum(1), (x * h1).sum(1)))
    quadrants = np.bincount(((heading % 360) // 90).astype(int), minlength=4)
    assert quadrants.min() > 60, quadrants


def test_upright_scenes_differ_from_any_views_and_the_default_is_any():
    hand = load_hand()
    default = SynthGenerator(hand, ["005_tomato_soup_can"], seed=1, image_size=64).scene(5)
    any_views = SynthGenerator(hand, ["005_tomato_soup_can"], seed=1, image_size=64, views="any").scene(5)
    upright = SynthGenerator(hand, ["005_tomato_soup_can"], seed=1, image_size=64, views="upright").scene(5)
    np.testing.assert_array_equal(default.obj_rot, any_views.obj_rot)
    assert upright.obj_rot[1, 2] < -0.6 and not np.allclose(upright.obj_rot, default.obj_rot)


def test_resuming_a_data_set_with_other_views_is_refused(tiny_synth):
    root, m = tiny_synth
    with pytest.raises(ValueError, match="views='any', not 'upright'"):
        generate(root, m["num"], m["seed"], m["image_size"], None, load_hand(), DEEPSIMHO_V1, views="upright")
    with pytest.raises(ValueError, match="unknown views 'sideways'"):
        generate(root, m["num"], m["seed"], m["image_size"], None, load_hand(), DEEPSIMHO_V1, views="sideways")


def _synth(out, num, *extra):
    return [sys.executable, "-m", "trainer", "synth", "--out", str(out), "--num", str(num), "--image-size", "48",
            "--local-workers", "1", "--objects", "061_foam_brick", "004_sugar_box", "--chunk", "2", "--quiet", *extra]


def _arrays(path):
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def test_an_interrupted_run_resumed_gives_the_same_data_set(tmp_path, capsys):
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert run_trainer(capsys, *_synth(full, 10)[3:]).returncode == 0  # uninterrupted, in this process
    p = subprocess.Popen(_synth(cut, 10))
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not list((cut / "samples").glob("0*.npz")) and p.poll() is None:
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)  # no chance to clean up
    p.wait()
    assert not (cut / "manifest.json").exists()
    done = len(list((cut / "samples").glob("0*.npz")))
    assert 0 < done < 10
    subprocess.run(_synth(cut, 10), check=True, timeout=300)
    assert not list((cut / "samples").glob(".*"))
    for i in range(10):
        a, b = _arrays(sample_path(full, i)), _arrays(sample_path(cut, i))
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"sample {i} {k}")
    ma, mb = (json.loads((d / "manifest.json").read_text()) for d in (full, cut))
    for k in ("splits", "kinds", "stable_fraction", "sd_histogram"):
        assert ma[k] == mb[k]


def test_show_data_draws_a_contact_sheet(tiny_synth, tmp_path, capsys):
    root, _ = tiny_synth
    out = tmp_path / "sheet.png"
    p = run_trainer(capsys, "show-data", root, "--out", out, "--num", "4")
    assert p.returncode == 0, p.stderr
    from PIL import Image

    img = np.asarray(Image.open(out))
    assert img.shape == (224, 4 * 224, 3) and img.std() > 10  # one row of four tiles


def test_a_process_that_rendered_can_still_import_torchvision():
    """Mesa's llvmpipe and Triton both carry LLVM: importing Triton (torchvision does) after llvmpipe drew
    a frame crashed the process, until the renderer imported Triton first (trainer.pictures.render)."""
    import subprocess
    import sys

    code = ("import trainer\n"
            "from trainer.pictures.render import MeshRenderer, MeshSpec, intrinsics\n"
            "from trainer.objects import load_object\n"
            "o = load_object('061_foam_brick')\n"
            "with MeshRenderer(32, 32) as r:\n"
            "    r.render([MeshSpec(o.verts + [0, 0, 0.5], o.faces)], intrinsics(32, 32, 40.0))\n"
            "import torchvision\n"
            "print('ok')\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr[-2000:]
