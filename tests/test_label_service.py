"""The Python API of the label service (trainer.labels.service), as the README documents it: its example runs
against 2 real local workers and gives the labels `simworker simulate` gives for the same configurations."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from protocol import HandTopology
from trainer.labels.service import LabelService, as_array

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "label_service.py"
pytestmark = pytest.mark.timeout(300)


def example_code() -> str:
    """The example file without its docstring: the code the README shows."""
    text = EXAMPLE.read_text()
    return text.split('"""', 2)[2].strip() + "\n"


def test_the_readme_shows_the_example_file():
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert example_code() in blocks


def test_the_example_runs_and_gives_the_labels_of_simworker_simulate(tmp_path):
    p = subprocess.run([sys.executable, str(EXAMPLE)], cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "stable:" in p.stdout and "moved 1 cm" in p.stdout
    with np.load(tmp_path / "out" / "labels.npz") as d:
        api = {k: d[k] for k in d.files}

    # the same configurations, as the example makes them, through the offline command
    from simworker.configs import ConfigBatch, save_configs
    from trainer.data.synth import SynthGenerator
    from trainer.hand import load_hand

    hand = load_hand("procedural")
    scenes = [SynthGenerator(hand, ["061_foam_brick"], seed=0, image_size=64).scene(i) for i in range(8)]
    batch = ConfigBatch(HandTopology(hand.faces.numpy(), hand.parts.numpy()), scenes[0].obj.as_asset(),
                        np.stack([s.verts for s in scenes]), np.stack([s.obj_rot for s in scenes]),
                        np.stack([s.obj_trans for s in scenes]))
    save_configs(tmp_path / "configs.npz", batch)
    r = subprocess.run([sys.executable, "-m", "simworker", "simulate", str(tmp_path / "configs.npz"), "--out",
                        str(tmp_path / "offline.npz"), "--procs", "2", "--quiet"], capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "offline.npz") as d:
        offline = {k: d[k] for k in d.files}
    assert sorted(api) == sorted(offline)
    for k in offline:
        np.testing.assert_array_equal(api[k], offline[k], err_msg=k)
    assert (tmp_path / "out" / "labels.npz").read_bytes() == (tmp_path / "offline.npz").read_bytes()
    assert set(api["status"]) == {"ok"} and 0 < api["stable"].sum() < 8  # both kinds of grasp are there


def test_bad_arguments_are_named_and_the_service_keeps_serving():
    from helpers import cube_object, pads

    with pytest.raises(ValueError, match="needs local_workers=N or connect="):
        LabelService()
    v, f, parts = pads(0.001)
    cube = cube_object()
    with LabelService(local_workers=1) as service:
        with pytest.raises(ValueError, match=r"obj_rot: expected shape \(2, 3, 3\), got \(3, 3\)"):
            service.submit(np.stack([v, v]), f, parts, cube.verts, cube.faces, np.eye(3), np.zeros((2, 3)))
        with pytest.raises(ValueError, match=rf"hand_parts: expected shape \({len(v)},\), got \(4,\)"):
            service.submit(np.stack([v, v]), f, parts[:4], cube.verts, cube.faces, np.eye(3)[None].repeat(2, 0),
                           np.zeros((2, 3)))
        nan = np.stack([v, np.full_like(v, np.nan)])
        labels = service.label(nan, f, parts, cube.verts, cube.faces, np.eye(3)[None].repeat(2, 0), np.zeros((2, 3)))
        # the squeezed cube is held (test_physics measures the same pads); the NaN row is refused on its own
        assert labels.status.tolist() == ["ok", "invalid"] and labels.stable.tolist() == [True, False]
        assert labels.displacement_m[0] < 0.01 and np.isnan(labels.displacement_m[1]) and "NaN" in labels.error[1]
        assert labels.as_tensors()["stable"].tolist() == [True, False]
    t = torch.ones(2, 3, requires_grad=True) * 2  # a tensor in a graph converts without the caller's detach
    np.testing.assert_array_equal(as_array(t, "obj_trans", (None, 3)), np.full((2, 3), 2.0))
