"""The near-field DeepSim surrogates and the label bank: the symmetry they are trained with holds for the
simulator, their features turn with the configuration, they stay finite on extreme inputs, a
bank-trained checkpoint starts the trainers, and the bank is deterministic and resumable."""

import copy

import numpy as np
import pytest
import torch

from trainer.deepsim import bank as bk
from trainer.data.grasp_sets import grasp_arrays
from benchmarks import refinement as rf
from trainer.training.batches import ObjectTable
from trainer.hand import load_hand
from trainer.hand.lbs import axis_angle_to_matrix
from trainer.deepsim.models import SimTargets
from trainer.deepsim.nearfield import (K_HAND, K_OBJ, NEAR_FIELD_VARIANTS, NearFieldFeatures, build_deepsim,
                                      load_deepsim_weights, make_surrogate, turn_about_gravity)

pytestmark = pytest.mark.timeout(600)
OBJECTS = ["061_foam_brick", "005_tomato_soup_can", "025_mug"]


@pytest.fixture(scope="module")
def pool(shared_pool):
    return shared_pool


@pytest.fixture(scope="module")
def world():
    """The procedural hand, three objects, and 50 synthetic grasps with the refinement benchmark's noise
    (every kind of contact: stable, slipping, falling, penetrating)."""
    from trainer.data.synth import SynthGenerator

    hand = load_hand("procedural")
    table = ObjectTable(OBJECTS, None, 24)
    gen = SynthGenerator(copy.deepcopy(hand), table.names, 7, image_size=64)
    g = grasp_arrays(gen, range(50), table.names)
    cfg, *_ = bk.chunk_configs(hand, g, bk.BankSpec(noisy=1, noisy_wide=0, perturbed=0), rf.Noise(), 7, 0)
    noisy = cfg.select(slice(50, None))
    return hand, table, noisy


def turned(verts, obj_rot, obj_trans, angle, shift):
    """The configuration turned by ``angle`` about the gravity axis (+y) through the origin, then moved."""
    r = axis_angle_to_matrix(torch.stack([torch.zeros_like(angle), angle, torch.zeros_like(angle)], 1))
    return verts @ r.transpose(1, 2) + shift[:, None], r @ obj_rot, (r @ obj_trans[..., None])[..., 0] + shift


def test_the_simulator_does_not_care_where_the_grasp_is_or_which_way_it_faces_about_gravity(world, pool):
    """50 configurations and their copies turned about +y by a random angle and moved by N(0, 20 cm).
    deepsimho-v1-fast (the bank's profile, whose labels the surrogates learn): the same stable side and SD
    within 1 mm for at least 95%. deepsimho-v1 builds each hand part's hull and mesh frame from the
    turned vertices themselves, so contact starts from float-level different geometry and a few sliding
    grasps end elsewhere: the same stable side for at least 95%, the median |dSD| under 0.1 mm (the
    distributions are printed; docs/deepsim_learning.md has them)."""
    from protocol import DEEPSIMHO_V1, SimJob, get_profile
    from trainer.labels.cache import CachedLabeller

    hand, table, noisy = world
    labels = CachedLabeller(pool, None)
    with torch.no_grad():
        verts = hand(noisy.rot, noisy.betas, noisy.trans).verts.double()
    g = torch.Generator().manual_seed(3)
    angle = (torch.rand(len(noisy), generator=g, dtype=torch.float64) * 2 - 1) * np.pi
    shift = torch.randn(len(noisy), 3, generator=g, dtype=torch.float64) * 0.2
    tv, tr, tt = turned(verts, noisy.obj_rot.double(), noisy.obj_trans.double(), angle, shift)
    topo, assets = hand.topology(), table.assets()
    labels.add_assets(topo, *assets)

    def run(v, r, t, profile):
        jobs = [SimJob.of(str(i), hand_verts=v[i].numpy(), hand=topo, obj=assets[int(noisy.obj_index[i])].hash,
                          obj_rot=r[i].numpy(), obj_trans=t[i].numpy(), profile=profile) for i in range(len(v))]
        res = [f.result() for f in labels.submit_many(jobs)]
        assert all(x.status == "ok" for x in res)
        return np.array([x.displacement_m for x in res]), np.array([x.stable for x in res])

    figures = {}
    for profile in (get_profile("deepsimho-v1-fast"), DEEPSIMHO_V1):
        sd0, st0 = run(verts, noisy.obj_rot.double(), noisy.obj_trans.double(), profile)
        sd1, st1 = run(tv, tr, tt, profile)
        d_mm = 1e3 * np.abs(np.minimum(sd1, 0.2) - np.minimum(sd0, 0.2))
        figures[profile.name] = side, within = (st0 == st1).mean(), ((st0 == st1) & (d_mm <= 1.0)).mean()
        print(f"\n{profile.name}: |dSD| over {len(d_mm)} configurations ({100 * st0.mean():.0f}% stable, median SD "
              f"{1e3 * np.median(sd0):.1f} mm): median {np.median(d_mm):.4f} mm, p90 {np.percentile(d_mm, 90):.3f} mm, "
              f"max {d_mm.max():.2f} mm; same side {100 * side:.0f}%, same side and within 1 mm {100 * within:.0f}%")
        assert 0.05 < st0.mean() < 0.95  # a mix of stable and unstable configurations, not a trivial set
        assert side >= 0.95
        assert np.median(d_mm) < 0.1
    assert figures["deepsimho-v1-fast"][1] >= 0.95


def test_the_near_field_features_turn_with_the_configuration(world):
    """Features of a configuration turned about gravity equal the features turned (turn_about_gravity, the
    augmentation), and the surrogates' predictions agree on both: the augmentation is the symmetry."""
    hand, table, noisy = world
    nf = NearFieldFeatures(table.geometry, hand.faces, hand.n_verts, K_HAND, K_OBJ)
    with torch.no_grad():
        out = hand(noisy.rot, noisy.betas, noisy.trans)
        angle = torch.linspace(-3.0, 3.0, len(noisy))
        shift = torch.randn(len(noisy), 3, generator=torch.Generator().manual_seed(0)) * 0.1
        tv, tr, tt = turned(out.verts, noisy.obj_rot, noisy.obj_trans, angle, shift)
        troot, _, _ = turned(out.joints[:, :1], noisy.obj_rot, noisy.obj_trans, angle, shift)
        f = nf(out.verts, out.joints[:, 0], noisy.obj_rot, noisy.obj_trans, noisy.obj_index)
        f_t = nf(tv, troot[:, 0], tr, tt, noisy.obj_index)
        expected = turn_about_gravity(f, nf.n_points, angle)
        # the per-sample values exactly; the points up to the order of near-ties (the models pool them)
        assert torch.allclose(f_t[:, -10:], expected[:, -10:], atol=2e-4)
        for v in NEAR_FIELD_VARIANTS:
            torch.manual_seed(0)
            m = make_surrogate(v).eval()
            a, b = m.predict_sd(f_t), m.predict_sd(expected)
            assert torch.allclose(a, b, atol=1e-4), (v, (a - b).abs().max())
            assert (m.predict_sd(f) - a).abs().max() > 1e-5  # an untrained model is not invariant by itself


@pytest.mark.parametrize("variant", NEAR_FIELD_VARIANTS)
@pytest.mark.parametrize("heads", ["two", "sd"])
def test_forward_and_gradient_are_finite_on_extreme_inputs(world, variant, heads):
    """No contact (the object a metre away), deep penetration (the object's origin on the palm), and a
    hand collapsed to one point: SD predictions, the loss and the gradients to the hand vertices and the
    object pose are finite."""
    hand, table, noisy = world
    nf = NearFieldFeatures(table.geometry, hand.faces, hand.n_verts, K_HAND, K_OBJ)
    with torch.no_grad():
        out = hand(noisy.rot[:6], noisy.betas[:6], noisy.trans[:6])
    verts = out.verts.clone()
    trans = noisy.obj_trans[:6].clone()
    trans[:2] += torch.tensor([1.0, 0.0, 0.0])  # far away
    trans[2:4] = out.joints[2:4, 0]  # the object's origin at the hand's root: deep inside
    verts[4:] = out.joints[4:, :1]  # every vertex on one point
    verts.requires_grad_(True)
    trans.requires_grad_(True)
    rot = noisy.obj_rot[:6].clone().requires_grad_(True)
    model = make_surrogate(variant, heads=heads)
    f = nf(verts, out.joints[:6, 0], rot, trans, noisy.obj_index[:6])
    assert torch.isfinite(f).all()
    model.train()
    loss = model.loss(f, SimTargets(torch.tensor([0.0, 0.005, 0.2, 3.0, 0.0, 0.1]), None, None, None))
    model.eval()
    sd = model.predict_sd(f)
    assert torch.isfinite(loss) and torch.isfinite(sd).all() and (sd >= 0).all()
    grads = torch.autograd.grad(sd.sum() + loss, [verts, trans, rot])
    assert all(torch.isfinite(g).all() for g in grads)


def test_a_bank_trained_surrogate_starts_the_refinement_and_the_image_trainer(world, tmp_path, tiny_synth):
    from trainer.training.config import ConfigError, load_config
    from trainer.training.factory import build_run
    from trainer.deepsim.fit import fit, save_surrogate

    hand, table, noisy = world
    nf = NearFieldFeatures(table.geometry, hand.faces, hand.n_verts, K_HAND, K_OBJ)
    with torch.no_grad():
        out = hand(noisy.rot, noisy.betas, noisy.trans)
        f = nf(out.verts, out.joints[:, 0], noisy.obj_rot, noisy.obj_trans, noisy.obj_index)
    model = make_surrogate("point")
    fit(model, f, torch.rand(len(f)) * 0.05, steps=3, batch=16)
    path = tmp_path / "deepsim-point.pt"
    save_surrogate(path, "point", model, {"labels": len(f)})
    weights = {k: v.clone() for k, v in model.state_dict().items()}

    rc = rf.RefineConfig(variant="point", init_checkpoint=str(path), sdf_resolution=24)
    grasps = rf.GraspSet(table.names, np.zeros((2, 48)), np.zeros((2, hand.n_shape)), np.zeros((2, 3)), np.zeros(2, int),
                         np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)), np.zeros(2), np.ones(2, bool))
    r = rf.build_refine_run(rc, hand, table, grasps, rf.Noise(), None, None)
    assert all(torch.equal(r.deepsim.state_dict()[k], v) for k, v in weights.items())
    assert isinstance(r.features, NearFieldFeatures)  # DeepSim reads the near field, the refiner its distances
    assert r.refiner_features is not None

    root, _ = tiny_synth
    over = [f"data.root={root}", f"out_dir={tmp_path / 'run'}", "data.test_split=test", "model.image_size=64",
            "model.deconv_channels=32", "deepsim.sdf_resolution=24", "deepsim.variant=point"]
    run = build_run(load_config("synthetic-cpu", over + [f"deepsim.init_checkpoint={path}"]))
    assert all(torch.equal(run.deepsim.state_dict()[k], v) for k, v in weights.items())
    assert isinstance(run.features, NearFieldFeatures)
    with pytest.raises(ConfigError, match="a point DeepSim, but deepsim.variant is summary"):
        load_deepsim_weights(build_deepsim("summary", hand.n_verts, []), path, "summary")


def test_the_bank_is_deterministic_and_resumes_where_it_stopped(world, pool, tmp_path):
    from protocol import get_profile
    from trainer.labels.cache import CachedLabeller

    hand, table, _ = world
    spec = bk.BankSpec(noisy=2, noisy_wide=1, perturbed=1, grasps_per_chunk=2)
    labels = CachedLabeller(pool, None)
    profile = get_profile("deepsimho-v1-fast")
    paths = bk.build_bank(tmp_path, labels, hand, table, rf.Noise(), profile, 4, seed=5, spec=spec, say=lambda m: None)
    first = bk.load_bank(paths)
    assert len(paths) == 2 and len(first) == 4 * spec.per_grasp and first.ok.all()
    assert np.bincount(first.group, minlength=4).tolist() == [4, 8, 4, 4]
    assert sorted(set(first.grasp.tolist())) == [0, 1, 2, 3]
    assert (first.noise_scale[first.group == 2] >= 0.5).all() and (first.noise_scale[first.group == 2] <= 2).all()
    # perturbed rows: the object moved by centimetres; noisy rows: by millimetres
    gt = np.flatnonzero(first.group == 0)
    moved = np.linalg.norm(first.obj_trans - first.obj_trans[gt[np.searchsorted(first.grasp[gt], first.grasp)]], axis=1)
    assert np.median(moved[first.group == 3]) > 0.02 and np.median(moved[first.group == 1]) < 0.02
    paths[1].unlink()
    again = bk.load_bank(bk.build_bank(tmp_path, labels, hand, table, rf.Noise(), profile, 4, seed=5, spec=spec,
                                       say=lambda m: None))
    for k in ("rot", "obj_rot", "obj_trans", "sd_m", "group", "grasp"):
        assert np.array_equal(getattr(first, k), getattr(again, k)), k
