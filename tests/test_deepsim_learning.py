"""The DeepSim learning benchmark's --quick path: every stage runs through real local workers and writes
its figures (the full run is a benchmark: docs/deepsim_learning.md)."""

import json
from pathlib import Path

import pytest
from helpers import run_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(600)
def test_the_quick_path_makes_a_bank_fits_every_surrogate_and_checks_the_gradient(tmp_path, capsys):
    out = tmp_path / "bank"
    r = run_benchmark(capsys, "deepsim_learning", "--quick", "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    report = json.loads((out / "deepsim_learning.json").read_text())
    data, fit = report["data"], report["fit"]
    assert data["bank"]["labels"] == 16 * 25 and data["floor"]["object"]["n"] > 0
    assert {"point-200", "point-400", "summary-400", "point-400-sd-head", "mlp_s-100", "point-200-no-augment",
            "summary-200-sd-head", "point-100-g8", "point-100-g16"} <= set(fit["fits"])
    for v in fit["fits"].values():
        assert v["heldout"]["n"] == fit["n_heldout"] and v["heldout"]["AE_mm"] >= 0
    assert fit["constant"]["auc"] == 0.5 and fit["floor"]["object"]["floor_mm"] >= 0
    grads = fit["gradient"]
    assert {"point-400", "summary-400", "mlp_s-100"} <= set(grads)  # each variant at its largest size
    for g in grads.values():
        assert {"descent", "ascent", "random"} <= set(g) and g["descent"]["n"] > 0
    assert set(fit["ablation"]) == {f"{v}-200-{o}" for v in ("point", "summary") for o in ("no-augment", "sd-head", "seed1")}
    assert fit["best"]["fit"] in ("point-400", "summary-400") and Path(fit["best"]["checkpoint"]).is_file()
    assert (out / "deepsim_learning.png").stat().st_size > 10_000
    assert "| one constant" in (out / "deepsim_learning_table.md").read_text()
