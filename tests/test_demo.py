"""``trainer demo --train``: the whole training pipeline at a smoke scale, end to end with two local workers
(the refinement demo, ``trainer demo``, runs in tests/test_compose.py as the compose services start it)."""

import json

import pytest
from helpers import run_trainer

pytestmark = pytest.mark.timeout(600)


def test_the_training_demo_runs_its_steps_and_writes_the_table(tmp_path, capsys):
    out = tmp_path / "demo"
    p = run_trainer(capsys, "demo", "--train", "--scale", "0.02", "--refine-budget", "0", "--local-workers", "2",
                    "--out", str(out), "--data", str(tmp_path / "synth"))
    assert p.returncode == 0, p.stderr[-3000:]
    assert "[1/5]" in p.stderr and "[4/5]" in p.stderr and "[5/5]" not in p.stderr  # step 5 skipped at budget 0
    assert "SR (%)" in p.stdout
    table = json.loads((out / "metrics.json").read_text())
    (row,) = table.values()
    assert 0.0 <= row["SR_pct"] <= 100.0 and row["n"] > 0
    assert (out / "run" / "checkpoint.pt").is_file() and list(out.glob("*.png"))
