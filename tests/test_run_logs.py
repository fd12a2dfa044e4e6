"""Training logs a user can open: metrics.jsonl grows step by step, survives a killed run and is cut back
to the checkpoint on resume; TensorBoard scalars; the resolved configuration beside the checkpoint."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(600)


def overrides(root, out, *more):
    return [f"data.root={root}", f"out_dir={out}", "train.batch_size=4", "model.image_size=64",
            "model.deconv_channels=32", "model.ik_steps=60", "deepsim.sdf_resolution=24", "train.use_deepsim=false",
            "train.warmup_steps=0", "train.joint_steps=0", "train.log_every=5", "pool.label_cache=null", *more]


def read_rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_metrics_jsonl_grows_during_a_run_survives_a_kill_and_resumes_without_duplicates(tiny_synth, tmp_path):
    root, _ = tiny_synth
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "trainer", "train", "--config", "synthetic-cpu",
           *overrides(root, out, "train.base_steps=400", "train.checkpoint_every=4")]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    metrics = out / "metrics.jsonl"
    seen = []
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            n = len(metrics.read_text().splitlines()) if metrics.is_file() else 0
            if not seen or n > seen[-1]:
                seen.append(n)
            if n >= 10 and (out / "checkpoint.pt").is_file():
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert len([n for n in seen if n > 0]) >= 3, seen  # it grew line by line while the run went on
    rows = read_rows(metrics)  # every line a whole JSON row, even after SIGKILL
    assert [r["step"] for r in rows] == list(range(len(rows))) and all(r["stage"] == "base" for r in rows)
    assert all(isinstance(r["loss"], float) for r in rows)
    assert yaml.safe_load((out / "config.yaml").read_text())["train"]["base_steps"] == 400

    from trainer.training.config import load_config
    from trainer.training.train import train

    import torch

    saved_step = torch.load(out / "checkpoint.pt", weights_only=False)["step"]
    assert 0 < saved_step <= len(rows)
    lines = []
    cfg = load_config("synthetic-cpu", overrides(root, out, f"train.base_steps={saved_step + 3}",
                                                 "train.checkpoint_every=4"))
    tr = train(cfg, resume=True, log_fn=lines.append)
    assert tr.state.step == saved_step + 3
    # the changed step count is named in a warning before the run resumes
    assert any(line.startswith("warning: resuming") and "train.base_steps: 400 -> " in line for line in lines)
    again = read_rows(metrics)
    assert [r["step"] for r in again] == list(range(saved_step + 3))  # each step once, in order
    assert again[:saved_step] == rows[:saved_step]  # what was before the checkpoint is kept as it was


def test_tensorboard_scalars_are_written(tiny_synth, tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from trainer.training.config import load_config
    from trainer.training.train import train

    root, _ = tiny_synth
    out = tmp_path / "tb"
    tr = train(load_config("synthetic-cpu", overrides(root, out, "train.base_steps=4", "train.checkpoint_every=0")),
               resume=False)
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    loss = acc.Scalars("base/loss")
    assert [e.step for e in loss] == [0, 1, 2, 3]
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in tr.state.history], rel=1e-6)
    assert os.path.getsize(out / "metrics.jsonl") > 0
