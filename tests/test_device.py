"""The trainer's device, its starting points and its batches: train.device, a checkpoint resumed with
another device setting and through the DataLoader, model.init_checkpoint, ImageNet weights from
torchvision's cache, the paper configurations' schedule in epochs. (A GPU run and its resume on the CPU
are benchmarks/gpu_check.sh's: this machine has no GPU.)"""

from pathlib import Path

import pytest
import torch
from helpers import run_trainer
from test_train import tiny_config

from trainer.training.batches import Batcher
from trainer.training.config import ConfigError, load_config
from trainer.training.device import resolve_device
from trainer.training.factory import build_run, load_trained
from trainer.training.loader import BatchStream
from trainer.training.train import train

pytestmark = pytest.mark.timeout(600)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pool(shared_pool):
    return shared_pool




def test_cpu_and_auto_pick_the_cpu_without_cuda():
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto").type in ("cpu", "mps")
        with pytest.raises(ConfigError, match="train.device=cuda: torch sees no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ConfigError, match="train.device: 'gpu' is not one of"):
        load_config("synthetic-cpu", ["train.device=gpu"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA machine has CUDA")
def test_asking_for_cuda_without_it_exits_2_with_one_line(tmp_path, capsys):
    r = run_trainer(capsys, "train", "--config", "synthetic-cpu", f"out_dir={tmp_path}", "train.device=cuda")
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "torch sees no CUDA device" in r.stderr


def test_the_dataloader_gives_the_same_batches_as_the_training_process(tiny_synth):
    root, _ = tiny_synth
    cfg = tiny_config(root, "unused")
    run = build_run(cfg)
    direct = Batcher(run.samples, run.table, 4, 64, seed=3, jitter=0.1)
    stream = BatchStream(Batcher(run.samples, run.table, 4, 64, seed=3, jitter=0.1), torch.device("cpu"),
                         num_workers=2, end=40)
    try:
        for step in [0, 1, 2, 3, 17, 18, 5]:  # in order, then a jump (a resume), then back
            a, b = direct.batch(step), stream(step)
            assert a.indices == b.indices and a.gt_stable == b.gt_stable
            for k in a.TENSORS:
                x, y = getattr(a, k), getattr(b, k)
                assert (x is None) == (y is None), k
                if x is not None:
                    assert torch.equal(x, y), (step, k)
    finally:
        stream.close()


def test_a_checkpoint_resumes_exactly_with_another_device_setting_and_the_dataloader(tiny_synth, tmp_path, pool):
    root, _ = tiny_synth
    over = ["train.base_steps=2", "train.warmup_steps=1", "train.joint_steps=2", "deepsim.hidden=[64,64,32,16]"]
    straight = train(tiny_config(root, tmp_path / "a", *over, "train.device=auto"), resume=False, pool=pool)
    first = train(tiny_config(root, tmp_path / "b", *over, "train.device=auto"), resume=False, until=3, pool=pool)
    d = torch.load(first.checkpoint, weights_only=False, map_location="cpu")
    assert d["device"] == str(straight.run.device) and d["device_name"]
    resumed = train(tiny_config(root, tmp_path / "b", *over, "train.device=cpu", "data.num_workers=2"),
                    resume=True, pool=pool)
    assert resumed.state.step == straight.state.step == 5
    for a, b in ((straight.run.net, resumed.run.net), (straight.run.deepsim, resumed.run.deepsim)):
        for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
            torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=k)
    rows = straight.state.history
    assert all(r["device"] == str(straight.run.device) for r in rows)
    joint = [r for r in rows if "labels_per_s" in r]
    assert joint and all(r["workers_needed"] > 0 and r["worker_s_per_label"] > 0 for r in joint)
    nets = load_trained(resumed.checkpoint, "cpu")  # evaluation loads it on any device
    assert nets.device == torch.device("cpu")


def test_init_checkpoint_loads_a_base_network_and_refuses_one_that_does_not_fit(tiny_synth, tmp_path):
    root, _ = tiny_synth
    base = train(tiny_config(root, tmp_path / "base", "train.base_steps=1", "train.joint_steps=0",
                             "train.use_deepsim=false"), resume=False)
    run = build_run(tiny_config(root, tmp_path / "next", f"model.init_checkpoint={base.checkpoint}"))
    for (k, x), (_, y) in zip(base.run.net.state_dict().items(), run.net.state_dict().items()):
        assert torch.equal(x, y), k
    assert run.net.depth_radius_m == base.run.net.depth_radius_m
    with pytest.raises(ConfigError, match=r"does not fit this configuration's model: .*shape mismatches"):
        build_run(tiny_config(root, tmp_path / "wide", f"model.init_checkpoint={base.checkpoint}",
                              "model.deconv_channels=48"))
    with pytest.raises(ConfigError, match="model.init_checkpoint: no file"):
        build_run(tiny_config(root, tmp_path / "none", f"model.init_checkpoint={tmp_path / 'missing.pt'}"))


def test_the_paper_configuration_needs_a_base_network(tmp_path, capsys):
    r = run_trainer(capsys, "train", "--config", "dexycb", f"out_dir={tmp_path}", "train.device=cpu")
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1 and "model.init_checkpoint=FILE" in line and "train.base_epochs=N" in line


def test_the_paper_schedule_is_in_epochs():
    t = load_config("dexycb").train
    assert (t.warmup_epochs, t.joint_epochs, t.batch_size, t.joint_lr) == (40.0, 25.0, 128, 5e-5)
    steps = t.with_epochs(steps_per_epoch=1000)
    assert (steps.base_steps, steps.warmup_steps, steps.joint_steps) == (0, 40000, 25000)
    assert load_config("dexycb", ["train.base_epochs=2.5"]).train.with_epochs(10).base_steps == 25


def test_imagenet_weights_come_from_torchvisions_cache_and_must_fit(tmp_path, monkeypatch):
    import torchvision

    from trainer.models.base import resnet_encoder

    cache = tmp_path / "torch" / "hub" / "checkpoints"
    cache.mkdir(parents=True)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    name = Path(torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url).name  # resnet18-f37072fd.pth
    assert not (cache / name).exists()
    torch.manual_seed(5)
    weights = torchvision.models.resnet18(weights=None).state_dict()
    torch.save(weights, cache / name)
    encoder, _ = resnet_encoder("resnet18")
    assert torch.equal(encoder[0].weight, weights["conv1.weight"])  # conv1 is the encoder's first module
    torch.save({"conv1.weight": torch.zeros(3)}, cache / name)  # someone else's file under that name
    with pytest.raises(ConfigError, match=rf"ImageNet weights .*{name}: not torchvision's resnet18 weights"):
        resnet_encoder("resnet18")
    # model.weights_dir is looked in first
    other = tmp_path / "weights"
    other.mkdir()
    torch.save(weights, other / name)
    encoder, _ = resnet_encoder("resnet18", str(other))
    assert torch.equal(encoder[0].weight, weights["conv1.weight"])


def test_the_shipped_surrogate_starts_an_image_trainers_deepsim(tiny_synth, tmp_path):
    """benchmarks/stability_gain.py --deepsim-init default: the image trainer's DeepSim is the shipped
    bank-trained PointNet, weight for weight; another variant is refused with the file named."""
    from trainer.deepsim.surrogates import DEFAULT_NAME, surrogate_path

    root, _ = tiny_synth
    path = surrogate_path(DEFAULT_NAME)
    run = build_run(tiny_config(root, tmp_path / "bank", "deepsim.variant=point", f"deepsim.init_checkpoint={path}"))
    saved = torch.load(path, map_location="cpu", weights_only=False)["deepsim"]
    assert saved.keys() == run.deepsim.state_dict().keys()
    for k, x in run.deepsim.state_dict().items():
        assert torch.equal(x, saved[k]), k
    with pytest.raises(ConfigError, match=r"a point DeepSim, but deepsim.variant is mlp_s"):
        build_run(tiny_config(root, tmp_path / "mlp", f"deepsim.init_checkpoint={path}"))


def test_a_bank_surrogate_survives_resuming_a_base_stage_checkpoint(tiny_synth, tmp_path):
    """stability_gain.py --deepsim-init: the with-DeepSim arm resumes the base stage's checkpoint, which holds
    an untrained MLP+S; the run keeps its bank-trained PointNet (this crashed with a state_dict error before),
    whereas a checkpoint whose DeepSim trained is not resumed as another variant."""
    from trainer.training.algorithm import TrainState
    from trainer.deepsim.surrogates import DEFAULT_NAME, surrogate_path
    from trainer.training.train import load_checkpoint, save_checkpoint

    root, _ = tiny_synth
    path = surrogate_path(DEFAULT_NAME)
    base = build_run(tiny_config(root, tmp_path / "base", "train.use_deepsim=false"))
    ck = save_checkpoint(base, TrainState(step=3))
    run = build_run(tiny_config(root, tmp_path / "bank", "deepsim.variant=point", f"deepsim.init_checkpoint={path}"))
    said = []
    state = load_checkpoint(run, ck, said.append)
    assert state.step == 3 and any("untrained mlp_s" in s for s in said)
    saved = torch.load(path, map_location="cpu", weights_only=False)["deepsim"]
    for k, x in run.deepsim.state_dict().items():
        assert torch.equal(x, saved[k]), k
    for k, x in run.net.state_dict().items():  # the base network is the checkpoint's
        assert torch.equal(x, base.net.state_dict()[k]), k
    trained = build_run(tiny_config(root, tmp_path / "joint"))  # use_deepsim true: its DeepSim counts
    ck2 = save_checkpoint(trained, TrainState(step=3))
    other = build_run(tiny_config(root, tmp_path / "bank2", "deepsim.variant=point", f"deepsim.init_checkpoint={path}"))
    with pytest.raises(ConfigError, match=r"holds a trained mlp_s DeepSim, but deepsim.variant is point"):
        load_checkpoint(other, ck2)
    for r in (base, run, trained, other):
        r.close()
