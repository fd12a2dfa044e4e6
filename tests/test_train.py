"""The trainer end to end with real local workers: Algorithm 1, the mask, exact resume, evaluation."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from protocol import SimResult
from trainer.training import algorithm
from trainer.training.algorithm import group_labels
from trainer.deepsim.stability import stability_mask
from trainer.training.config import ConfigError, apply_overrides, load_config
from trainer.training.factory import build_run
from trainer.training.train import train

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def pool(shared_pool):
    return shared_pool


def tiny_overrides(root, out, *over) -> list[str]:
    return [
        f"data.root={root}", f"out_dir={out}", "data.test_split=test", "train.batch_size=4", "model.image_size=64",
        "model.deconv_channels=32", "model.ik_steps=60", "deepsim.sdf_resolution=24", f"pool.label_cache={out}/labels.sqlite",
        "train.log_every=1", "train.checkpoint_every=0", "train.base_steps=0", "train.warmup_steps=0",
        "train.joint_steps=2", "train.stability_gate_ae_mm=0", *over]


def tiny_config(root, out, *over):
    return load_config("synthetic-cpu", tiny_overrides(root, out, *over))


def test_two_iterations_of_algorithm_1_end_to_end(tiny_synth, tmp_path, pool, monkeypatch):
    from trainer.labels.cache import CachedLabeller

    settled = []  # every batch's labels pass through the labeller's settle (the audit's repairs) before use
    real_settle = CachedLabeller.settle

    def spy(self, jobs, results, *a, **k):
        out = real_settle(self, jobs, results, *a, **k)
        settled.append(([j.job_id for j in jobs], [r.job_id for r in results], out.results))
        return out

    monkeypatch.setattr(CachedLabeller, "settle", spy)
    root, _ = tiny_synth
    cfg = tiny_config(root, tmp_path / "run")
    before = {k: v.clone() for k, v in build_run(cfg).deepsim.state_dict().items()}  # same seed, same init
    tr = train(cfg, resume=False, pool=pool)
    assert tr.state.step == 2
    # train() itself settled both batches: 3 groups of the batch's 4 samples each, in job order
    assert [ids for ids, _, _ in settled] == [[f"{step}-{k}" for k in range(12)] for step in (0, 1)]
    assert all(ids == got for ids, got, _ in settled)
    rows = [r for r in tr.state.history if "deepsim_loss" in r]
    assert len(rows) == 2  # both batches went through DeepSim's and the base network's updates
    for r in rows:
        for k in ("loss", "hand", "o2", "ordinal", "uvd", "deepsim_loss", "stability_pred_sd"):
            assert np.isfinite(r[k]), (k, r)
        assert r["mask_fraction"] * 4 in (0, 1, 2, 3, 4)  # a share of the batch's 4 samples
        assert 0.0 <= r["waited_fraction"] <= 1.0
        assert r["audit_quarantined"] == 0 and r["audit_disagreed"] == 0 and r["audit_cost_pct"] >= 0  # the audit
    # the stability loss reached the base network (the gate is off): some sample passed the mask
    assert any(r["mask_fraction"] > 0 and np.isfinite(r.get("stab_grad_norm", np.nan)) for r in rows)
    after = tr.run.deepsim.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert len(tr.run.labels.cache) > 0  # ground truth and predictions were labelled and cached
    # the pretrained IK network is kept in the machine's cache for the next run with the same hand
    assert list((Path(os.environ["DEEPSIMHO_CACHE_DIR"]) / "ik").glob(f"ik-{tr.run.hand.name}-*-60.pt"))


def _result(sd, stable=None, status="ok"):
    return SimResult("x", status, displacement_m=sd, stable=sd < 0.01 if stable is None else stable)


def test_the_mask_picks_the_intended_samples():
    """Hand-made batch of 4: predictions, perturbed, ground truth, each in sample order."""
    preds = [_result(0.002), _result(0.05), _result(0.003), _result(0.2)]
    perturbed = [_result(0.5)] * 4  # must never be read for the mask
    gts = [_result(0.001), _result(0.004), _result(0.3), _result(0.006)]
    sim_sd, gt_ok = group_labels(preds + perturbed + gts, 4)
    torch.testing.assert_close(sim_sd, torch.tensor([0.002, 0.05, 0.003, 0.2]))
    assert gt_ok.tolist() == [True, True, False, True]
    deepsim_sd = torch.tensor([0.004, 0.02, 0.001, 0.005])  # agrees, agrees, agrees, disagrees
    mask = stability_mask(deepsim_sd, sim_sd, gt_ok, 0.01)
    # Sample 2 agrees but its ground truth is unstable; sample 3's ground truth is stable but DeepSim
    # says stable where the simulator says it falls.
    assert mask.tolist() == [True, True, False, False]
    diverged = group_labels([_result(float("nan"), status="diverged")] + preds[1:] + perturbed + gts, 4)[0]
    assert not stability_mask(deepsim_sd, diverged, gt_ok, 0.01)[0]
    with pytest.raises(ValueError, match="expected 12 results"):
        group_labels(preds, 4)


def test_resume_gives_the_same_weights_as_an_uninterrupted_run(tiny_synth, tmp_path, pool):
    root, _ = tiny_synth
    over = ["train.base_steps=2", "train.warmup_steps=1", "train.joint_steps=3",
            "deepsim.hidden=[128,128,128,64,32,16]",
            "train.stability_gate_ae_mm=10"]  # the gate's running error is part of the state too
    straight = train(tiny_config(root, tmp_path / "a", *over), resume=False, pool=pool)
    cfg_b = tiny_config(root, tmp_path / "b", *over)
    first = train(cfg_b, resume=False, until=3, pool=pool)
    assert first.state.step == 3 and (tmp_path / "b" / "checkpoint.pt").exists()
    resumed = train(cfg_b, resume=True, pool=pool)
    assert resumed.state.step == straight.state.step == 6
    for a, b in ((straight.run.net, resumed.run.net), (straight.run.deepsim, resumed.run.deepsim)):
        for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
            torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=k)


def test_the_gate_pauses_the_stability_loss_while_deepsim_is_wrong(tiny_synth, tmp_path, pool):
    """A gate below any error DeepSim can have pauses the stability loss at every step (the base network
    then learns from the accuracy losses alone); one above it never does."""
    root, _ = tiny_synth
    for gate, paused in ((1e-6, True), (1e6, False)):
        tr = train(tiny_config(root, tmp_path / f"gate{gate:g}", f"train.stability_gate_ae_mm={gate}"), resume=False,
                   pool=pool)
        rows = [r for r in tr.state.history if "stability_gated" in r]
        assert len(rows) == 2 and all(r["stability_gated"] == float(paused) for r in rows)
        assert all(np.isfinite(r["deepsim_ae_pred_ema_mm"]) and r["deepsim_ae_pred_ema_mm"] > 0 for r in rows)
        if paused:
            assert all("stab_grad_norm" not in r for r in rows)
        else:
            # the stability loss ran wherever a sample passed the mask, and some did (it checked something)
            assert all(("stab_grad_norm" in r) == (r["mask_fraction"] > 0) for r in rows)
            assert any(r["mask_fraction"] > 0 for r in rows)
    with pytest.raises(ConfigError, match="train.stability_grad_to: 'hand' is not one of hand_and_object, object"):
        tiny_config(root, tmp_path / "bad", "train.stability_grad_to=hand")
    with pytest.raises(ConfigError, match="train.stability_grad: 'finite-difference' is not one of deepsim, "
                                          "finite_difference"):
        tiny_config(root, tmp_path / "bad2", "train.stability_grad=finite-difference")
    both = train(tiny_config(root, tmp_path / "both", "train.stability_grad_to=hand_and_object"), resume=False,
                 pool=pool)  # the paper's path (the synthetic CPU default is object)
    rows = [r for r in both.state.history if "loss" in r]
    assert len(rows) == 2 and all(np.isfinite(r["loss"]) for r in rows)
    grads = [r["stab_grad_norm"] for r in rows if "stab_grad_norm" in r]
    assert grads and all(np.isfinite(g) for g in grads)  # the stability gradient ran, through hand and object


def test_the_object_only_stability_gradient_holds_the_hand(tiny_synth, tmp_path):
    """stability_grad_to=object: DeepSim's SD reaches the object's pose and not the hand mesh or root;
    hand_and_object (the paper): it reaches both. DeepSim's own weights get no gradient either way."""
    root, _ = tiny_synth
    for mode in ("object", "hand_and_object"):
        tr = build_run(tiny_config(root, tmp_path / mode, f"train.stability_grad_to={mode}"))
        b = tr.batcher.batch(0)
        out = tr.net(b.images, b.K)
        sd = algorithm.predicted_sd(tr, out, b.obj_index)
        assert sd.shape == (len(b),) and torch.isfinite(sd).all()
        g_verts, g_root, g_trans = torch.autograd.grad(sd.sum(), [out.verts, out.root, out.obj_trans],
                                                       allow_unused=True)
        assert g_trans is not None and g_trans.abs().sum() > 0
        if mode == "object":
            assert g_verts is None and g_root is None
        else:
            assert g_verts is not None and g_verts.abs().sum() > 0
        assert all(p.grad is None for p in tr.deepsim.parameters())
        assert all(p.requires_grad for p in tr.deepsim.parameters())  # DeepSim still learns afterwards


def test_the_contact_loss_pulls_a_lost_object_back_where_the_ground_truth_is_stable(tiny_synth, tmp_path):
    """Ground truth poses touch (stable ground truth is held by the hand): no loss past the margin. The
    object moved 30 cm away: the loss is its distance from the hand, on stable rows only, and its
    gradient moves the object back toward the hand, not the hand (stability_grad_to=object)."""
    from types import SimpleNamespace

    root, _ = tiny_synth
    tr = build_run(tiny_config(root, tmp_path / "c", "train.lambda_contact=100"))
    b = tr.batcher.batch(0)
    stable = torch.tensor([bool(s) for s in b.gt_stable])
    assert stable.any() and not stable.all()
    root_joint = b.joints[:, 0]
    gt = SimpleNamespace(verts=b.verts, root=root_joint, obj_rot=b.obj_rot, obj_trans=b.obj_trans)
    terms = {}
    assert algorithm.contact_loss(tr, gt, b, terms).item() <= tr.cfg.train.contact_margin_m
    away = torch.tensor([0.3, 0.0, 0.0])
    verts = b.verts.clone().requires_grad_()
    trans = (b.obj_trans + away).requires_grad_()
    terms = {}
    loss = algorithm.contact_loss(tr, SimpleNamespace(verts=verts, root=root_joint, obj_rot=b.obj_rot,
                                                      obj_trans=trans), b, terms)
    assert terms["contact_lost"] == pytest.approx(stable.float().mean().item())
    assert 0.15 < loss.item() < 0.3 + tr.cfg.train.contact_margin_m
    g_trans, g_verts = torch.autograd.grad(loss, [trans, verts], allow_unused=True)
    assert g_verts is None
    assert (g_trans[~stable] == 0).all()
    assert ((g_trans[stable] @ away) > 0).all()  # descent moves the object back toward the hand


def test_the_baseline_has_no_deepsim_and_the_ablation_logs_gradient_norms(tiny_synth, tmp_path, pool):
    root, _ = tiny_synth
    base = train(tiny_config(root, tmp_path / "base", "train.use_deepsim=false"), resume=False)
    assert base.run.labels is None and all("deepsim_loss" not in r for r in base.state.history)
    fd = train(tiny_config(root, tmp_path / "fd", "train.stability_grad=finite_difference", "train.joint_steps=1"),
               resume=False, pool=pool)
    rows = [r for r in fd.state.history if "stab_grad_norm" in r]
    assert rows and all(np.isfinite(r["stab_grad_norm"]) or r["mask_fraction"] == 0 for r in rows)
    assert any(r["mask_fraction"] > 0 and np.isfinite(r["stab_grad_norm"]) for r in rows)  # a gradient was taken


def test_evaluate_prints_the_papers_table(tiny_synth, tmp_path, pool):
    from trainer.evaluation.evaluate import evaluate_checkpoint, evaluate_predictions, format_table

    root, _ = tiny_synth
    tr = train(tiny_config(root, tmp_path / "run", "train.joint_steps=1"), resume=False, pool=pool)
    m, pred = evaluate_checkpoint(tr.checkpoint, pool, save_predictions=str(tmp_path / "pred.npz"))
    again = evaluate_predictions(str(tmp_path / "pred.npz"), pool)
    from trainer.evaluation.predictions import load_predictions

    saved = load_predictions(tmp_path / "pred.npz")  # the shared check accepts what the trainer writes
    assert np.array_equal(saved["hand_rest_verts"], tr.run.hand.topology().rest_verts)  # the fast profile can drive
    for k in ("MJE_cm", "MCE_cm", "SMCE_cm", "CP_pct", "PD_cm", "SD_cm", "SR_pct", "AE_mm"):
        assert k in m and m[k] is not None
    assert again["SD_cm"] == pytest.approx(m["SD_cm"]) and again["MJE_cm"] == pytest.approx(m["MJE_cm"])
    table = format_table({"tiny": m})
    assert "SR (%)" in table and "tiny" in table


def test_configs_and_overrides():
    cfg = load_config("dexycb")
    assert cfg.model.backbone == "resnet34" and cfg.model.image_size == 224 and cfg.train.batch_size == 128
    assert (cfg.train.lambda_h, cfg.train.lambda_d, cfg.train.lambda_s, cfg.train.lambda_o2) == (0.5, 0.1, 0.1, 0.2)
    assert load_config("ho3d").train.lambda_o1 == 0.2
    assert {load_config(n).train.stability_grad_to for n in ("dexycb", "ho3d")} == {"hand_and_object"}
    c = apply_overrides(load_config("synthetic-cpu"), ["train.lr=0.01", "deepsim.variant=lstm_t"])
    assert c.train.lr == 0.01 and c.deepsim.variant == "lstm_t"
    with pytest.raises(ConfigError, match="unknown config key"):
        apply_overrides(c, ["train.nope=1"])


def test_the_lateral_connections_carry_the_stride_4_stage_to_the_heatmaps():
    from trainer.training.config import checkpoint_config
    from trainer.hand import load_hand
    from trainer.models.base import BaseNet

    torch.manual_seed(0)
    images = torch.rand(2, 3, 64, 64)
    K = torch.tensor([[200.0, 0, 32], [0, 200.0, 32], [0, 0, 1]]).expand(2, 3, 3)
    hand = load_hand("procedural")
    for skips in (True, False):
        net = BaseNet(hand, "resnet18", 64, 0.15, 16, skips=skips).eval()
        with torch.no_grad():
            stages = net.encode(images)
            assert [s.shape[-1] for s in stages] == [16, 8, 4, 2]
            full = net(images, K)
            # the frozen-encoder path of the joint stage (precomputed stages) gives the same output
            assert torch.allclose(net(images, K, features=stages).uvd, full.uvd)
            moved = net(images, K, features=[stages[0] + 1.0, *stages[1:]]).uvd  # only layer1 changed
        assert (not torch.allclose(moved, full.uvd)) == skips
    # a checkpoint written before the option existed had the plain head; today's default is the laterals
    assert checkpoint_config({"config": {"model": {}}}).model.skips is False
    # a key that no longer exists in a checkpoint written before its removal is dropped, not refused
    assert checkpoint_config({"config": {"train": {"eval_every": 0, "lr": 0.5}}}).train.lr == 0.5
    assert load_config("synthetic-cpu").model.skips and not load_config("dexycb").model.skips


class _Labels:
    """Stands in for the pool in the unit tests of one step: answers every job with the SD ``sd_of(job)``
    (no transport or simulator is under test here; the end-to-end tests above use real workers)."""

    def __init__(self, sd_of):
        self.sd_of = sd_of

    def submit_many(self, jobs):
        from concurrent.futures import Future

        out = []
        for j in jobs:
            f = Future()
            sd = float(self.sd_of(j))
            f.set_result(SimResult(j.job_id, "ok", displacement_m=sd, stable=sd < 0.01, contact=True,
                                   penetration_m=0.0, final_trans=j.obj_trans, final_rot=j.obj_rot,
                                   trajectory=np.tile(j.obj_trans, (10, 1))))
            out.append(f)
        return out


def _perturb_batchnorm(net):
    """Running statistics far from any batch's: train- and eval-mode outputs then differ a lot."""
    g = torch.Generator().manual_seed(1)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=g) * 0.5)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) + 0.5)


def test_labels_and_gradients_come_from_the_same_configuration(tiny_synth, tmp_path):
    """With BatchNorm's train-mode statistics the configuration that got the gradient was not the one
    simulated. In the joint stage the network now runs in eval mode: with lookahead 0 the simulated
    configuration and the one receiving the gradient are the same (lag 0) although train- and eval-mode
    outputs differ by centimetres here, and the mask is DeepSim's verdict on the simulated configuration."""
    root, _ = tiny_synth
    run = build_run(tiny_config(root, tmp_path / "lag", "train.lookahead=0", "train.lambda_s=1"))
    _perturb_batchnorm(run.net)
    b = run.batcher.batch(0)
    with torch.no_grad():
        train_mode = run.net.train()(b.images, b.K).obj_trans
        eval_mode = run.net.eval()(b.images, b.K).obj_trans
    run.net.train()
    assert (train_mode - eval_mode).norm(dim=-1).mean() > 0.01  # the two modes disagree by > 1 cm
    run.labels = _Labels(lambda j: 0.005)  # every group stable: the mask is DeepSim's agreement alone
    p = algorithm.request_labels(run, 0, algorithm.JOINT, b)
    p.wait({"waited_s": 0.0})
    row = algorithm.base_update(run, algorithm.TrainState(), b, algorithm.JOINT, labelled=p)
    assert row["label_lag_obj_mm"] == 0.0 and row["label_lag_hand_mm"] == 0.0
    n = len(b)
    with torch.no_grad():
        on_simulated = run.deepsim.predict_sd(run.features(p.verts[:n], p.root[:n], p.obj_rot[:n], p.obj_trans[:n],
                                                           p.obj_index[:n]))
    expected = stability_mask(on_simulated, torch.full((n,), 0.005), torch.ones(n, dtype=torch.bool), 0.01)
    assert row["mask_fraction"] == pytest.approx(expected.float().mean().item())
    # the running statistics did not move in the joint stage
    bn = next(m for m in run.net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    before = bn.running_mean.clone()
    algorithm.base_update(run, algorithm.TrainState(), b, algorithm.JOINT, labelled=p)
    assert torch.equal(bn.running_mean, before)


def _stability_only(root, out, mode):
    """A run whose base update is the stability loss alone (every accuracy weight 0, gate off)."""
    zero = [f"train.{k}=0" for k in ("lambda_h", "lambda_o1", "lambda_o2", "lambda_d", "lambda_uvd",
                                      "lambda_heatmap")]
    return build_run(tiny_config(root, out, f"train.stability_grad_to={mode}", "train.lambda_s=100",
                                 "train.joint_lr=1e-2", *zero))


@pytest.mark.parametrize("mode", ["object", "hand_and_object"])
def test_object_only_means_no_hand_output_changes(tiny_synth, tmp_path, mode):
    """stability_grad_to=object: one stability-only step moves the object's predicted pose and leaves every
    hand output (joints, mesh, root depth) exactly as it was; the root depth, through which the object's
    translation is lifted, used to move the hand. hand_and_object (the paper) moves both."""
    root, _ = tiny_synth
    run = _stability_only(root, tmp_path / mode, mode)
    b = run.batcher.batch(0)
    run.labels = _Labels(lambda j: 0.0)  # all stable: the mask passes what the untrained DeepSim calls stable
    p = algorithm.request_labels(run, 0, algorithm.JOINT, b)
    p.wait({"waited_s": 0.0})
    with torch.no_grad():
        before = run.net.eval()(b.images, b.K)
    row = algorithm.base_update(run, algorithm.TrainState(), b, algorithm.JOINT, labelled=p)
    assert row["mask_fraction"] > 0 and np.isfinite(row["stab_grad_norm"])
    with torch.no_grad():
        after = run.net.eval()(b.images, b.K)
    moved_object = (after.obj_trans - before.obj_trans).abs().max() + (after.obj_rot - before.obj_rot).abs().max()
    assert moved_object > 0
    hand = [(before.joints, after.joints), (before.verts, after.verts), (before.root_depth_m, after.root_depth_m)]
    if mode == "object":
        assert all(torch.equal(x, y) for x, y in hand)
    else:
        assert not all(torch.equal(x, y) for x, y in hand)
