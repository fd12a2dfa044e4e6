"""The surrogate's life cycle as commands: ``trainer bank`` (made, resumed, refused when its settings
change) and ``trainer fit-surrogate`` (the figures beside a constant, a checkpoint with its card that the
stability API and the search load), through real local workers."""

import json

import numpy as np
import pytest
import torch

from trainer.cli import main as trainer_main

BANK = ["--grasps", "4", "--grasps-per-chunk", "2", "--noisy", "3", "--noisy-wide", "1", "--perturbed", "1",
        "--objects", "061_foam_brick"]


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    out = tmp_path_factory.mktemp("bank") / "b"
    assert trainer_main(["bank", str(out), *BANK, "--local-workers", "2"]) == 0
    return out


def test_a_bank_is_made_in_chunks_and_resumed_without_new_work(bank, capsys):
    from trainer.deepsim.bank import BankManifest, load_bank

    m = BankManifest.load(bank)
    paths = m.chunk_files(bank)
    assert len(paths) == 2 and m.hand == "procedural" and m.objects == ["061_foam_brick"]
    rows = load_bank(paths)
    assert len(rows) == 4 * (1 + 3 + 1 + 1) and rows.ok.all()
    assert sorted(np.unique(rows.grasp).tolist()) == [0, 1, 2, 3]
    assert np.bincount(rows.group).tolist() == [4, 12, 4, 4]
    mtimes = [p.stat().st_mtime_ns for p in paths]
    # a second run finds every chunk: no worker is asked for anything (--connect to nowhere would fail)
    assert trainer_main(["bank", str(bank), *BANK, "--local-workers", "1"]) == 0
    assert [p.stat().st_mtime_ns for p in paths] == mtimes
    assert "4 grasps, 24 labels in 2 chunks" in capsys.readouterr().out


def test_a_bank_of_other_settings_and_wrong_values_are_one_line_exit_2(bank, tmp_path, capsys):
    other = [a if a != "3" else "5" for a in BANK]
    for args, msg in (([str(bank), *other, "--local-workers", "1"], "other settings"),
                      ([str(tmp_path / "x"), "--grasps", "0", "--local-workers", "1"], "--grasps"),
                      ([str(tmp_path / "x"), "--grasps", "2", "--objects", "999_nothing", "--local-workers", "1"],
                       "unknown object"),
                      ([str(tmp_path / "x"), "--grasps", "2", "--hand", "mano", "--local-workers", "1"], "--mano-dir"),
                      ([str(tmp_path / "x"), "--grasps", "2", "--noise-file", str(tmp_path / "none.json"),
                        "--local-workers", "1"], "--noise-file")):
        capsys.readouterr()
        assert trainer_main(["bank", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err


def test_fit_surrogate_prints_the_figures_and_writes_a_surrogate_the_api_loads(bank, tmp_path, capsys):
    from trainer.deepsim import StabilityLoss, object_from_mesh
    from trainer.deepsim.surrogates import load_surrogate
    from trainer.hand import load_hand
    from trainer.objects import load_object

    out = tmp_path / "mine.pt"
    assert trainer_main(["fit-surrogate", str(bank), "--out", str(out), "--steps", "20",
                         "--heldout-fraction", "0.25"]) == 0
    text = capsys.readouterr().out
    assert "per-sample AE" in text and "constant" in text and "floor not measured (no pool given)" in text
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["heldout"]["n"] == 3 and card["heldout_grasps"] == 1 and card["bank"]["labels"] == 24
    assert out.with_suffix(".md").read_text().startswith("# Surrogate `mine`")
    s = load_surrogate(out)
    hand = load_hand("procedural")
    s.check(hand.faces.numpy(), hand.parts.numpy(), "deepsimho-v1-fast")
    m = load_object("061_foam_brick")
    loss = StabilityLoss(str(out), hand=hand, objects=[object_from_mesh(m.verts, m.faces)])
    h = hand(hand.random_pose(2, torch.Generator().manual_seed(0)), None, torch.zeros(2, 3))
    assert torch.isfinite(loss(h.verts, torch.eye(3).repeat(2, 1, 1), h.joints[:, 0])).item()


def test_fit_surrogate_refuses_what_it_cannot_use(bank, tmp_path, capsys):
    for args, msg in (([str(tmp_path), "--out", str(tmp_path / "s.pt")], "bank.json"),
                      ([str(bank), "--out", str(tmp_path / "s.txt")], ".pt"),
                      ([str(bank), "--out", str(tmp_path / "s.pt"), "--heldout-fraction", "0.7"], "--heldout-fraction")):
        capsys.readouterr()
        assert trainer_main(["fit-surrogate", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
