"""One surrogate for every hand with MANO's parts (trainer/deepsim/hand_points.py): the template's points
found on another mesh of the same hand, a remeshed hand as MANO's stand-in (trainer/hand/remesh.py), and
the MANO loader's code path on its fixture."""

import numpy as np
import pytest
import torch
from test_mano import write_fixture

from protocol import HandTopology
from trainer.training.batches import ObjectTable
from trainer.deepsim import StabilityLoss, object_from_mesh
from trainer.deepsim.hand_points import HandPointsError, check_parts, fit_hand_points
from trainer.deepsim.surrogates import SurrogateError, load_surrogate
from trainer.hand import load_hand
from trainer.hand.remesh import remeshed_hand
from trainer.objects import load_object

OBJECTS = ["061_foam_brick", "025_mug"]


@pytest.fixture(scope="module")
def hand():
    return load_hand("procedural")


@pytest.fixture(scope="module")
def remeshed(hand):
    return remeshed_hand(hand)


@pytest.fixture(scope="module")
def surrogate():
    return load_surrogate("default")


def grips(hand, n=24, seed=0):
    """Hands of the model's range with an object in their grip: the object's centre 3 cm in front of the
    palm, turned at random (no simulation needed: only the surrogate's inputs matter here)."""
    g = torch.Generator().manual_seed(seed)
    pose = hand.random_pose(n, g, global_rot=False)
    with torch.no_grad():
        out = hand(pose)
    palm = out.verts[:, hand.parts == 0].mean(1)
    obj_trans = palm + torch.tensor([0.0, 0.03, 0.0]) + 0.01 * torch.randn(n, 3, generator=g)
    from trainer.hand.lbs import axis_angle_to_matrix

    return pose, out, axis_angle_to_matrix(torch.randn(n, 3, generator=g)), obj_trans, torch.randint(0, 2, (n,), generator=g)


def test_the_remeshed_hand_is_another_mesh_of_the_same_hand(hand, remeshed):
    assert remeshed.n_verts >= 2 * hand.n_verts and remeshed.faces.shape[0] >= 2 * hand.faces.shape[0]
    assert set(remeshed.parts.tolist()) == set(hand.parts.tolist())
    assert torch.allclose(remeshed.weights.sum(1), torch.ones(remeshed.n_verts), atol=1e-5)
    pose = hand.random_pose(6, torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = hand(pose), remeshed(pose)
    # the skeleton is the same (the regressor carried through the pseudo-inverse), the surface nearly
    assert torch.allclose(a.joints16, b.joints16, atol=1e-5)
    import igl

    sq, _, _ = igl.point_mesh_squared_distance(b.verts[0].double().numpy(), a.verts[0].double().numpy(),
                                               hand.faces.numpy())
    d = np.sqrt(sq)
    assert np.median(d) < 0.001 and d.max() < 0.005  # near the original surface, not on it
    assert np.median(d) > 1e-5


def test_the_template_found_on_its_own_mesh_is_its_vertices(hand):
    rest = hand.topology().rest_verts
    hp = fit_hand_points(rest, hand.parts.numpy(), rest, hand.faces.numpy(), hand.parts.numpy())
    pose = hand.random_pose(3, torch.Generator().manual_seed(2))
    with torch.no_grad():
        v = hand(pose).verts
    assert hp.distance_m.max() < 1e-9
    assert torch.allclose(hp(v), v, atol=1e-6)


def test_a_shuffled_vertex_order_gives_the_same_prediction(hand, surrogate):
    """The same surface with its vertices in another order: the answer is known without the map (the
    native prediction), and the map must find it."""
    perm = np.random.default_rng(0).permutation(hand.n_verts)
    where = np.argsort(perm)
    topo = hand.topology()
    shuffled = HandTopology(where[topo.faces], topo.parts[perm], topo.rest_verts[perm])
    table = ObjectTable(OBJECTS)
    _, out, obj_rot, obj_trans, idx = grips(hand)
    v = out.verts.double().numpy()
    root = out.joints[:, 0].double().numpy()
    native, _ = surrogate.predict(surrogate.features(table, topo), v, root, obj_rot.numpy(), obj_trans.numpy(), idx.numpy())
    other, _ = surrogate.predict(surrogate.features(table, shuffled), v[:, perm], root, obj_rot.numpy(), obj_trans.numpy(),
                                 idx.numpy())
    assert surrogate.hand_points(shuffled) is not None  # read through the map, not as the template
    np.testing.assert_allclose(other, native, atol=2e-5)


def test_the_default_surrogate_reads_a_remeshed_hand_as_the_native_one(hand, remeshed, surrogate):
    table = ObjectTable(OBJECTS)
    pose, out, obj_rot, obj_trans, idx = grips(hand, 48)
    with torch.no_grad():
        rout = remeshed(pose)
    args = (obj_rot.numpy(), obj_trans.numpy(), idx.numpy())
    native, _ = surrogate.predict(surrogate.features(table, hand.topology()), out.verts.double().numpy(),
                                  out.joints[:, 0].double().numpy(), *args)
    other, _ = surrogate.predict(surrogate.features(table, remeshed.topology()), rout.verts.double().numpy(),
                                 rout.joints[:, 0].double().numpy(), *args)
    spread = np.abs(native - np.median(native)).mean()  # what the prediction varies by across the grips
    assert spread > 0.003
    assert np.abs(other - native).mean() < 0.15 * spread  # far closer to the native answer than to a constant
    # and the wrist the surrogate reads, regressed through the template's points, is the hand's own
    w = surrogate.wrist(rout.verts.double().numpy(), surrogate.hand_points(remeshed.topology()))
    assert np.abs(w - rout.joints[:, 0].double().numpy()).max() < 0.002


def test_the_stability_loss_takes_a_remeshed_hand_and_its_gradient_reaches_the_vertices(remeshed):
    m = load_object("061_foam_brick")
    loss = StabilityLoss("default", hand=remeshed, objects=[object_from_mesh(m.verts, m.faces)])
    pose, out, obj_rot, obj_trans, _ = grips(remeshed, 4)
    v = out.verts.clone().requires_grad_(True)
    value = loss(v, obj_rot, obj_trans)
    value.backward()
    assert torch.isfinite(value) and torch.isfinite(v.grad).all() and v.grad.abs().sum() > 0
    with pytest.raises(ValueError, match=rf"\(B, {remeshed.n_verts}, 3\)"):
        loss(out.verts[:, :100], obj_rot, obj_trans)


def test_a_hand_whose_parts_differ_is_refused_in_one_line(hand, surrogate):
    parts = hand.parts.numpy().copy()
    check_parts(parts, parts)
    for bad in (np.where(parts == 15, 14, parts), np.where(parts == 3, 16, parts)):
        with pytest.raises(HandPointsError):
            check_parts(bad, parts)
        with pytest.raises(SurrogateError, match="parts") as e:
            surrogate.check(hand.faces.numpy(), bad, "deepsimho-v1-fast")
        assert "\n" not in str(e.value)
    # another mesh with no reference pose to find the template on
    with pytest.raises(SurrogateError, match="reference pose"):
        surrogate.hand_points(HandTopology(hand.faces.numpy()[::-1].copy(), parts))


def test_mano_s_code_path_on_the_fixture(tmp_path):
    """Nobody here has MANO's file: its fixture (real shapes, random values) goes through the same path,
    so what is checked is that it runs and answers, not how well."""
    path = tmp_path / "MANO_RIGHT.pkl"
    write_fixture(path)
    mano = load_hand("mano", path)
    assert mano.n_verts == 778 and len(set(mano.parts.tolist())) == 16
    m = load_object("061_foam_brick")
    loss = StabilityLoss("default", hand=mano, objects=[object_from_mesh(m.verts, m.faces)])
    with torch.no_grad():
        out = mano(torch.zeros(2, 48))
    value = loss(out.verts, torch.eye(3).repeat(2, 1, 1), out.verts.mean(1))
    assert torch.isfinite(value) and value.item() >= 0


def test_the_topology_benchmark_runs_end_to_end_quickly(tmp_path, capsys):
    """benchmarks/surrogate_topology.py --quick: one entry per hand with the named keys, and a second run
    redoes nothing (the kept runs are the same)."""
    import json

    from helpers import run_benchmark

    args = ["--quick", "--out", tmp_path, "--budget-out", tmp_path, "--bank", tmp_path, "--seeds", "0"]
    p = run_benchmark(capsys, "surrogate_topology", *args)
    assert p.returncode == 0, p.stderr[-2000:]
    entries = json.loads((tmp_path / "surrogate_topology.json").read_text())
    assert [e["hand"] for e in entries] == ["procedural", "procedural, remeshed"]
    assert [e["n_verts"] for e in entries] == [1102, 4402]
    for e in entries:
        assert {"hand", "n_verts", "AE_mm", "AUC", "SR_gain_16"} <= set(e) and e["AE_mm"] > 0 and e["lost"] == 0
    kept = (tmp_path / "runs.jsonl").read_text()
    p = run_benchmark(capsys, "surrogate_topology", *args)
    assert p.returncode == 0 and (tmp_path / "runs.jsonl").read_text() == kept
