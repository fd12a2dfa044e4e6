"""Checkpoints load with torch.load(weights_only=True): a real one from a tiny training run does, and one
holding an arbitrary pickled object is refused with one line naming the file and the way to allow it
(DEEPSIMHO_UNSAFE_CHECKPOINTS=1), with which it loads. `trainer train` and `trainer evaluate` exit 2."""

import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from trainer.training.checkpoint_io import UNSAFE_ENV, UnsafeCheckpointError, load_checkpoint_file, save_checkpoint_file
from trainer.training.factory import read_checkpoint

pytestmark = pytest.mark.timeout(600)


class Opaque:
    """An arbitrary class: unpickling it means importing and calling code named by the file."""

    def __init__(self, value=0):
        self.value = value


def _refused(path: Path):
    return pytest.raises(UnsafeCheckpointError, match=rf"^{path}: refused to load with weights_only=True \(it "
                                                      rf"refers to test_checkpoints\.Opaque; .*set {UNSAFE_ENV}=1 ")


def test_plain_data_loads_and_an_object_is_refused_unless_allowed(tmp_path, monkeypatch):
    monkeypatch.delenv(UNSAFE_ENV, raising=False)
    plain = {"step": 3, "net": {"w": torch.ones(2)}, "pending": [{"results": [b"\x81\xa1a\x01"]}],
             "history": [{"loss": 0.5}], "clock": {"wall_s": 1.0}, "replay": None, "device": "cpu",
             "shape": (1, 2)}
    torch.save(plain, tmp_path / "plain.pt")
    got = read_checkpoint(tmp_path / "plain.pt")
    assert got["pending"][0]["results"] == [b"\x81\xa1a\x01"] and torch.equal(got["net"]["w"], torch.ones(2))

    bad = tmp_path / "old.pt"
    torch.save({**plain, "history": [Opaque(7)]}, bad)
    with _refused(bad) as err:
        read_checkpoint(bad)
    assert "\n" not in str(err.value) and isinstance(err.value, ValueError)
    monkeypatch.setenv(UNSAFE_ENV, "0")  # only 1 allows it
    with _refused(bad):
        load_checkpoint_file(bad)
    monkeypatch.setenv(UNSAFE_ENV, "1")
    assert read_checkpoint(bad)["history"][0].value == 7


def test_a_save_that_fails_midway_leaves_the_kept_file_whole_and_no_temporary(tmp_path):
    """The one save of ``trainer train``'s checkpoint, the IK cache and the scale benchmark's mark states: a
    run stopped while it writes must not leave half a file for its resume to load. The kept file stays as it
    was and no temporary file is left."""
    path = tmp_path / "alg1-tuned-0-8.pt"
    assert save_checkpoint_file({"step": 4}, path) == path

    class Unpicklable:
        def __reduce__(self):
            raise RuntimeError("stopped mid-write")

    with pytest.raises(RuntimeError, match="mid-write"):
        save_checkpoint_file({"step": 8, "net": torch.zeros(1000), "x": Unpicklable()}, path)
    assert load_checkpoint_file(path) == {"step": 4} and sorted(tmp_path.iterdir()) == [path]


def test_evaluate_exits_2_with_the_line(tmp_path, monkeypatch, capsys):
    from trainer.cli import main

    monkeypatch.delenv(UNSAFE_ENV, raising=False)
    bad = tmp_path / "checkpoint.pt"
    torch.save({"config": {}, "net": {}, "history": [Opaque()]}, bad)
    assert main(["evaluate", "--checkpoint", str(bad), "--procedural-objects", "--local-workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"trainer: error: {bad}: refused to load") and UNSAFE_ENV in err[0]


def test_the_refinement_cache_loads_with_weights_only(tmp_path, monkeypatch):
    from benchmarks.refinement import RefineConfig, warm_up_states

    monkeypatch.delenv(UNSAFE_ENV, raising=False)
    rc = RefineConfig()
    setup = SimpleNamespace(noise_scale=1.0)  # everything cached: nothing else of the setup is used
    name = f"warmup-{rc.variant}-x1-{rc.warmup_steps}x{rc.batch_size}.pt"
    state = {"deepsim": {"w": torch.zeros(1)}, "opt_sim": {"state": {}, "param_groups": []}, "replay": None}
    torch.save({"state": state, "ae_curve": [{"labels": 96, "AE_mm": 12.5}]}, tmp_path / name)
    got = warm_up_states(setup, [rc], tmp_path)
    assert got[rc.variant][1] == [{"labels": 96, "AE_mm": 12.5}]
    torch.save({"state": state, "ae_curve": [Opaque()]}, tmp_path / name)
    with _refused(tmp_path / name):
        warm_up_states(setup, [rc], tmp_path)


def test_a_real_checkpoint_loads_with_weights_only_and_train_refuses_an_unsafe_one(tiny_synth, shared_pool, tmp_path,
                                                                                   monkeypatch, capsys):
    """A tiny run stopped with a batch in flight (its labels packed as bytes): weights_only=True reads
    everything. The same checkpoint with an object in it: `trainer train` (resuming) exits 2."""
    from test_train import tiny_overrides
    from trainer.cli import main
    from trainer.training.config import load_config
    from trainer.training.train import train

    monkeypatch.delenv(UNSAFE_ENV, raising=False)
    root, _ = tiny_synth
    over = tiny_overrides(root, tmp_path / "run")
    tr = train(load_config("synthetic-cpu", over), resume=False, until=1, pool=shared_pool)
    d = torch.load(tr.checkpoint, weights_only=True, map_location="cpu")
    assert d["step"] == 1 and d["pending"], "the run should stop with a batch in flight"
    assert all(isinstance(r, bytes) for r in d["pending"][0]["results"]) and d["pending"][0]["results"]
    assert d["net"] and d["deepsim"] and d["opt_base"]["param_groups"] and d["history"]

    unsafe = tmp_path / "unsafe"
    unsafe.mkdir()
    shutil.copy(tmp_path / "run" / "config.yaml", unsafe / "config.yaml")
    d["history"].append({"note": Opaque()})
    torch.save(d, unsafe / "checkpoint.pt")
    capsys.readouterr()
    assert main(["train", "--config", "synthetic-cpu", *tiny_overrides(root, unsafe)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("trainer: error:")]
    assert len(err) == 1 and f"{unsafe / 'checkpoint.pt'}: refused to load with weights_only=True" in err[0]
    assert UNSAFE_ENV in err[0]
    monkeypatch.setenv(UNSAFE_ENV, "1")
    assert isinstance(read_checkpoint(unsafe / "checkpoint.pt")["history"][-1]["note"], Opaque)
