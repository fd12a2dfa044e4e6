"""The stability loss on plain tensors (trainer.deepsim): differentiable in the hand and the object pose,
the paper's mask, the same numbers as the search's screening path, a MANO-topology hand, one-line
refusals, and the README's example."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from protocol import HandTopology
from test_mano import write_fixture

from trainer.deepsim import Stability, StabilityLoss, object_from_mesh, stability_mask
from trainer.hand import load_hand
from trainer.objects import load_object
from trainer.deepsim.surrogates import SurrogateError, load_surrogate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def setup():
    hand = load_hand("procedural")
    m = load_object("061_foam_brick")
    loss = StabilityLoss("default", hand=hand, objects=[object_from_mesh(m.verts, m.faces)])
    pose = hand.random_pose(3, torch.Generator().manual_seed(0))
    h = hand(pose, None, torch.tensor([[0.0, 0.0, 0.5]]).repeat(3, 1))
    return hand, m, loss, h


def test_gradient_reaches_the_hand_and_the_object_pose_and_not_deepsim(setup):
    hand, _, loss, h = setup
    verts = h.verts.detach().clone().requires_grad_(True)
    rot = torch.eye(3).repeat(3, 1, 1).requires_grad_(True)
    trans = (h.joints[:, 0] + torch.tensor([0.0, 0.0, 0.05])).detach().requires_grad_(True)
    value = loss(verts, rot, trans)
    value.backward()
    assert value.ndim == 0 and 0 <= value.item() <= 1.0
    for x in (verts, rot, trans):
        assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in loss.model.parameters())


def test_the_same_prediction_as_the_searchs_batched_screen(setup):
    hand, _, loss, h = setup
    rot, trans = torch.eye(3).repeat(3, 1, 1), h.joints[:, 0] + torch.tensor([0.0, 0.02, 0.04])
    surrogate = loss.surrogate
    sd_batched, logit = surrogate.predict(loss.features, h.verts.numpy(), h.joints[:, 0].numpy(), rot.numpy(),
                                          trans.numpy(), np.zeros(3, int))
    with torch.no_grad():
        sd = loss.sd(h.verts, rot, trans, root=h.joints[:, 0])
        p = loss.stable_probability(h.verts, rot, trans, root=h.joints[:, 0])
        sd_regressed = loss.sd(h.verts, rot, trans)  # the root from the joint regressor
    np.testing.assert_allclose(sd.numpy(), sd_batched, atol=1e-6)
    np.testing.assert_allclose(p.numpy(), 1 / (1 + np.exp(-logit)), atol=1e-6)
    np.testing.assert_allclose(sd_regressed.numpy(), sd.numpy(), atol=2e-3)
    # With a gradient asked the loss takes the torch path, not the compiled pass the screen takes: the two
    # implementations agree on these configurations.
    trans_g = trans.clone().requires_grad_(True)
    assert not loss.features._kernel_applies(trans_g)
    sd_torch = loss.sd(h.verts, rot, trans_g, root=h.joints[:, 0])
    np.testing.assert_allclose(sd_torch.detach().numpy(), sd_batched, atol=1e-4)


def test_several_objects_each_row_read_against_its_own(setup):
    """obj_index picks each row's object: the same SD as a loss made with that object alone."""
    hand, m, _, h = setup
    other = load_object("003_cracker_box")
    two = StabilityLoss("default", hand=hand, objects=[object_from_mesh(m.verts, m.faces),
                                                       object_from_mesh(other.verts, other.faces)])
    alone = StabilityLoss("default", hand=hand, objects=[object_from_mesh(other.verts, other.faces)])
    rot, trans = torch.eye(3).repeat(3, 1, 1), h.joints[:, 0] + torch.tensor([0.0, 0.0, 0.05])
    with torch.no_grad():
        mixed = two.sd(h.verts, rot, trans, torch.tensor([0, 1, 0]))
        first = two.sd(h.verts, rot, trans)
        second = alone.sd(h.verts, rot, trans)
    np.testing.assert_allclose(mixed.numpy()[[0, 2]], first.numpy()[[0, 2]], atol=1e-6)
    np.testing.assert_allclose(mixed.numpy()[1], second.numpy()[1], atol=1e-6)
    assert not np.allclose(first.numpy(), second.numpy(), atol=1e-4)  # the two objects do differ


def test_a_step_against_the_gradient_lowers_the_predicted_sd(setup):
    """Known without the code: a small enough step along minus the gradient lowers a smooth function."""
    hand, _, loss, h = setup
    rot = torch.eye(3).repeat(3, 1, 1)
    trans = (h.joints[:, 0] + torch.tensor([0.0, 0.02, 0.05])).requires_grad_(True)
    value = loss(h.verts, rot, trans)
    value.backward()
    step = 1e-3 * trans.grad / trans.grad.norm()  # 1 mm in all
    with torch.no_grad():
        lower = loss(h.verts, rot, trans - step)
        higher = loss(h.verts, rot, trans + step)
    assert lower < value < higher


def test_an_object_far_from_the_hand_is_predicted_to_fall(setup):
    """Known without the code: an object 30 cm from the hand is held by nothing and falls."""
    hand, _, loss, h = setup
    far = h.joints[:, 0] + torch.tensor([0.3, 0.0, 0.0])
    with torch.no_grad():
        sd = loss.sd(h.verts, torch.eye(3).repeat(3, 1, 1), far)
        p = loss.stable_probability(h.verts, torch.eye(3).repeat(3, 1, 1), far)
    assert (sd > loss.threshold_m).all() and (p < 0.5).all()


def test_the_papers_mask():
    pred = torch.tensor([0.01, 0.01, 0.05, 0.01, 0.01])
    sim = torch.tensor([0.005, 0.05, 0.06, float("nan"), 0.001])
    gt = torch.tensor([True, True, True, True, False])
    assert stability_mask(pred, sim, gt, 0.02).tolist() == [True, False, True, False, False]


def test_the_loss_keeps_what_the_mask_keeps_and_is_zero_when_none(setup):
    hand, _, loss, h = setup
    rot, trans = torch.eye(3).repeat(3, 1, 1), h.joints[:, 0] + torch.tensor([0.0, 0.0, 0.05])
    with torch.no_grad():
        sd = loss.sd(h.verts, rot, trans)
    gt = torch.tensor([True, False, True])
    assert torch.isclose(loss(h.verts, rot, trans, gt_stable=gt), sd[gt].mean())
    # a simulated SD on the other side of the threshold than DeepSim's drops the sample
    other = torch.where(sd < loss.threshold_m, torch.tensor(0.5), torch.tensor(0.0))
    trans = trans.clone().requires_grad_(True)
    zero = loss(h.verts, rot, trans, gt_stable=torch.ones(3, dtype=torch.bool), sim_sd_m=other)
    assert zero.item() == 0.0
    zero.backward()
    assert (trans.grad == 0).all()
    with pytest.raises(ValueError, match="gt_stable"):
        loss(h.verts, rot, trans, sim_sd_m=other)
    # the simulator agreeing with DeepSim's side on rows 0 and 2 only: the loss is their mean
    agree = torch.where(sd < loss.threshold_m, torch.tensor(0.001), torch.tensor(0.5))
    partly = agree.clone()
    partly[1] = other[1]
    kept = loss(h.verts, rot, trans, gt_stable=torch.ones(3, dtype=torch.bool), sim_sd_m=partly)
    assert torch.isclose(kept, sd[[0, 2]].mean())


def test_a_mano_topology_hand_with_the_default_and_with_its_own_surrogate(tmp_path):
    from trainer.hand.mano import load_mano
    from trainer.deepsim.nearfield import make_surrogate
    from trainer.deepsim.fit import save_surrogate
    from trainer.deepsim.surrogates import topology_key

    write_fixture(tmp_path / "MANO_RIGHT.pkl")
    mano = load_mano(tmp_path)
    m = load_object("061_foam_brick")
    objects = [object_from_mesh(m.verts, m.faces)]
    # the default reads it through the procedural template's points (tests/test_hand_points.py); a hand
    # with other parts it refuses
    with pytest.raises(SurrogateError, match="parts"):
        Stability("default", hand=HandTopology(mano.faces.numpy(), np.minimum(mano.parts.numpy(), 14)),
                  objects=objects)
    default = StabilityLoss("default", hand=mano, objects=objects)  # MANO's mesh through the template's points
    h = mano(torch.zeros(2, 48), None, torch.tensor([[0.0, 0.0, 0.5]]).repeat(2, 1))
    trans = (h.joints[:, 0] + torch.tensor([0.0, 0.0, 0.05])).requires_grad_(True)
    value = default(h.verts, torch.eye(3).repeat(2, 1, 1), trans)
    value.backward()
    assert torch.isfinite(value) and trans.grad.abs().sum() > 0
    card = {**load_surrogate("default").card, "hand_model": "mano", "hand_verts": 778,
            "hand_topology": topology_key(mano.faces.numpy(), mano.parts.numpy())}
    save_surrogate(tmp_path / "mano.pt", "point", make_surrogate("point"), {"card": card}, hand=mano)
    loss = StabilityLoss(str(tmp_path / "mano.pt"), hand=mano, objects=objects)
    h = mano(torch.zeros(2, 48), None, torch.tensor([[0.0, 0.0, 0.5]]).repeat(2, 1))
    trans = (h.joints[:, 0] + torch.tensor([0.0, 0.0, 0.05])).requires_grad_(True)
    value = loss(h.verts, torch.eye(3).repeat(2, 1, 1), trans)
    value.backward()
    assert torch.isfinite(value) and trans.grad.abs().sum() > 0


def test_wrong_inputs_are_refused_with_what_is_wrong(setup):
    hand, m, loss, h = setup
    rot, trans = torch.eye(3).repeat(3, 1, 1), torch.zeros(3, 3)
    with pytest.raises(ValueError, match=r"hand_verts must be \(B, 1102, 3\)"):
        loss(h.verts[:, :100], rot, trans)
    with pytest.raises(ValueError, match="obj_trans"):
        loss(h.verts, rot, trans[:2])
    with pytest.raises(ValueError, match="obj_index"):
        loss(h.verts, rot, trans, torch.tensor([0, 1, 0]))
    with pytest.raises(ValueError, match="mesh unusable"):
        object_from_mesh(m.verts, m.faces[:-1])
    with pytest.raises(SurrogateError, match="SDF grids of 48"):
        Stability("default", hand=hand, objects=[object_from_mesh(m.verts, m.faces, sdf_resolution=16)])
    with pytest.raises(SurrogateError, match="no such file"):
        Stability("nowhere.pt", hand=hand, objects=[])


def test_the_readme_example_runs_and_the_stability_term_goes_down():
    """The example's SD falls with the stability term, and falls less without it (weight 0): the term's
    gradient is live, not the accuracy term's side effect."""
    env = {**os.environ, "MUJOCO_GL": "egl"}

    def run(weight):
        out = subprocess.run([sys.executable, str(ROOT / "examples" / "stability_loss.py"), "--steps", "100",
                              "--grasps", "4", "--stability-weight", str(weight)],
                             capture_output=True, text=True, env=env, cwd=ROOT, timeout=240)
        assert out.returncode == 0, out.stderr
        lines = [ln for ln in out.stdout.splitlines() if ln.startswith("step")]
        assert len(lines) == 2
        sd = [float(ln.split("DeepSim's SD ")[1].split(" cm")[0]) for ln in lines]
        err = [float(ln.split("object error ")[1].split(" cm")[0]) for ln in lines]
        return sd, err

    sd, err = run(1.0)  # the example's weight
    sd_off, _ = run(0.0)
    assert err[-1] < err[0] and sd[-1] < sd[0]
    assert sd_off[0] == sd[0] and sd[-1] < sd_off[-1] - 0.1  # the same start; lower with the term than without
