"""DeepSim's features, variants and the label cache."""

from concurrent.futures import Future

import numpy as np
import pytest
import torch
import trimesh

from helpers import cube_object, job, pads
from protocol import HandTopology, SimResult
from simworker.engine import Simulator
from trainer.geometry import SDFGrid, vertex_faces
from trainer.labels.cache import CachedLabeller, LabelCache, job_key
from trainer.deepsim.models import (
    SD_CLAMP_M,
    VARIANTS,
    ObjectGeometry,
    ReplayBuffer,
    SimTargets,
    approximation_error_m,
    deepsim_features,
    feature_dim,
    make_deepsim,
    object_sdf_at,
)


@pytest.fixture(scope="module")
def scene():
    hand = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    box = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    pts, _ = trimesh.sample.sample_surface(box, 100, seed=0)
    obj = ObjectGeometry("box", torch.tensor(pts, dtype=torch.float32), SDFGrid.from_mesh(box.vertices, box.faces, 32))
    faces = torch.tensor(hand.faces)
    return torch.tensor(hand.vertices, dtype=torch.float32), faces, vertex_faces(faces, len(hand.vertices)), obj


def batch_features(scene, b=8, seed=0, grad=False):
    verts0, faces, vf, obj = scene
    g = torch.Generator().manual_seed(seed)
    offset = (torch.rand(b, 1, 3, generator=g) - 0.5) * 0.1
    verts = (verts0[None] + offset).requires_grad_(grad)
    trans = torch.zeros(b, 3, requires_grad=grad)
    rot = torch.eye(3).expand(b, 3, 3)
    f = deepsim_features(verts, verts.mean(1), rot, trans, torch.zeros(b, dtype=torch.long), [obj], faces, vf)
    return f, verts, trans, offset


def test_features_have_the_documented_size_and_gradients(scene):
    f, verts, trans, _ = batch_features(scene, grad=True)
    assert f.shape == (8, feature_dim(len(scene[0]), 100))
    assert feature_dim(778) == 7112  # the paper's input size for MANO
    f.sum().backward()
    for t in (verts, trans):
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_the_posed_objects_sdf_at_points_of_known_depth():
    """A 8 x 5 x 12 cm box turned 90 degrees about z and moved: a point 1 cm off its +x face and one 2 cm
    under its +z face, given in the camera frame, read +1 cm and -2 cm; moving the box toward the outside
    point shortens that distance one for one."""
    box = trimesh.creation.box(extents=[0.08, 0.05, 0.12])
    geo = ObjectGeometry("box", torch.zeros(1, 3), SDFGrid.from_mesh(box.vertices, box.faces, resolution=48))
    rot = torch.tensor([[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]])  # object -> camera
    trans = torch.tensor([[0.1, -0.2, 0.5]], requires_grad=True)
    local = torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.0, 0.04]])  # object frame
    points = (local @ rot[0].T + trans.detach())[None]
    sd = object_sdf_at(points, rot, trans, torch.tensor([0]), [geo])
    assert sd.shape == (1, 2)
    assert sd[0, 0].item() == pytest.approx(0.01, abs=geo.sdf.spacing_m / 4)
    assert sd[0, 1].item() == pytest.approx(-0.02, abs=geo.sdf.spacing_m / 4)
    (g,) = torch.autograd.grad(sd[0, 0], trans)
    outward = rot[0] @ torch.tensor([1.0, 0.0, 0.0])  # the +x face's normal in the camera frame
    assert torch.allclose(g[0], -outward, atol=0.05)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_variant_learns_a_small_set(scene, variant):
    torch.manual_seed(0)
    f, _, _, offset = batch_features(scene, b=16)
    # A made-up simulator: the object falls by an amount that depends on where the hand is.
    sd = (offset[:, 0].norm(dim=-1) * 2).clamp(max=0.3)
    direction = torch.tensor([0.0, 1.0, 0.0])
    targets = SimTargets(sd, sd[:, None] * direction, torch.eye(3).expand(16, 3, 3),
                         (sd[:, None] * direction / 10)[:, None].expand(16, 10, 3))
    net = make_deepsim(variant, f.shape[1], hidden=[256, 256, 256, 128, 64, 32])
    # The recurrent variant learns slowest, as in the paper: a larger step (300 steps at 3e-4 reached 3.5 mm
    # in 7 s, these 150 at 1e-3 5.8 mm in 3 s)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3 if variant == "lstm_t" else 3e-4)
    first = net.loss(f, targets).item()
    for _ in range(150):
        opt.zero_grad()
        loss = net.loss(f, targets)
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first
    err = approximation_error_m(net.predict_sd(f).detach(), sd)
    assert err < 0.01, err
    assert net.predict_sd(f).shape == (16,)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_no_variant_predicts_a_negative_sd(scene, variant):
    """A stability loss must not be able to push DeepSim's SD below zero, whatever its weights: every
    variant's output is pushed as far negative as its last layer allows and still reads >= 0."""
    torch.manual_seed(0)
    f, _, _, _ = batch_features(scene, b=16)
    net = make_deepsim(variant, f.shape[1], hidden=[64, 64, 64, 32, 16, 8])
    last = [m for m in net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.bias.fill_(-10.0)
        sd = net.predict_sd(f * 100)
    assert sd.shape == (16,) and torch.isfinite(sd).all() and (sd >= 0).all()
    if variant == "mlp_s":  # the softplus: a tiny positive SD, and identity-like above 5 cm
        assert (sd < 1e-6).all()
        from trainer.deepsim.models import SD_SOFTPLUS_BETA

        x = torch.tensor([0.05, 0.2])
        assert torch.allclose(torch.nn.functional.softplus(x, beta=SD_SOFTPLUS_BETA), x, atol=7e-5)


def test_paper_sizes():
    net = make_deepsim("mlp_s", 7112)
    widths = [m.out_features for m in net.modules() if isinstance(m, torch.nn.Linear)]
    assert widths == [1024, 1024, 1024, 512, 256, 128, 1]
    lstm = make_deepsim("lstm_t", 7112)
    assert lstm.cell.hidden_size == 1024 and lstm.steps == 10


def test_unknown_variant_is_named():
    with pytest.raises(ValueError, match="mlp_s"):
        make_deepsim("mlp_x", 10)


def test_targets_come_from_the_simulator_results():
    t0 = np.array([[0.0, 0.0, 0.5]])
    traj = np.cumsum(np.full((10, 3), [0.0, 0.002, 0.0]), axis=0) + t0
    r = SimResult("1", "ok", displacement_m=0.02, final_trans=traj[-1], final_rot=np.eye(3), trajectory=traj)
    t = SimTargets.from_results([r], np.eye(3)[None], t0)
    torch.testing.assert_close(t.traj_residual_m.sum(1), t.delta_trans_m)
    torch.testing.assert_close(t.delta_trans_m, torch.tensor([[0.0, 0.02, 0.0]]))
    assert approximation_error_m(torch.tensor([0.25]), torch.tensor([0.4])) == pytest.approx(0.05)
    assert SD_CLAMP_M == 0.2


class SimulatorPool:
    """The label cache's pool side, served by the real simulator in this process."""

    def __init__(self, sim):
        self.sim = sim
        self.calls = 0

    def submit_many(self, jobs):
        out = []
        for j in jobs:
            self.calls += 1
            f = Future()
            f.set_result(self.sim.simulate(j))
            out.append(f)
        return out


def _targets(sd: torch.Tensor) -> SimTargets:
    n = len(sd)
    return SimTargets(sd, sd[:, None].expand(n, 3).clone(), torch.eye(3).expand(n, 3, 3).clone(),
                      sd[:, None, None].expand(n, 2, 3).clone())


def test_replay_keeps_the_newest_rows_and_survives_a_checkpoint():
    buf = ReplayBuffer(5)
    for start in (0, 3, 6):  # rows 0..8 arrive in three batches; 4..8 remain
        rows = torch.arange(start, start + 3, dtype=torch.float32)
        buf.add(rows[:, None].expand(3, 4).clone(), _targets(rows))
    assert len(buf) == 5
    kept = sorted(buf.features[:, 0].tolist())
    assert kept == [4.0, 5.0, 6.0, 7.0, 8.0]
    # each row's targets stay with its features
    assert torch.equal(buf.features[:, 0], buf.targets.displacement_m)
    assert torch.equal(buf.targets.traj_residual_m[:, 1, 2], buf.features[:, 0])
    again = ReplayBuffer(1)
    again.load_state_dict(buf.state_dict())
    f1, t1 = buf.sample(50, torch.Generator().manual_seed(3))
    f2, t2 = again.sample(50, torch.Generator().manual_seed(3))
    assert torch.equal(f1, f2) and torch.equal(t1.delta_rot, t2.delta_rot)
    assert set(f1[:, 0].tolist()) <= set(kept)
    # the next row replaces the oldest (4) in both
    for b in (buf, again):
        b.add(torch.full((1, 4), 9.0), _targets(torch.tensor([9.0])))
    assert sorted(again.features[:, 0].tolist()) == [5.0, 6.0, 7.0, 8.0, 9.0] == sorted(buf.features[:, 0].tolist())
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0)


def test_label_cache_answers_repeated_configurations_without_simulating(tmp_path):
    v, f, lab = pads(0.001)
    topo, obj = HandTopology(f, lab), cube_object()
    sim = Simulator()
    sim.add_hand_topology(topo)
    sim.add_object(obj)
    pool = SimulatorPool(sim)
    cache = LabelCache(tmp_path / "labels.sqlite")
    labeller = CachedLabeller(pool, cache)
    jobs = [job(v + [0, 0, 0.1 * i], topo, obj, job_id=f"a{i}") for i in range(3)]
    first = [x.result() for x in labeller.submit_many(jobs)]
    again = [x.result() for x in labeller.submit_many([job(v + [0, 0, 0.1 * i], topo, obj, job_id=f"b{i}")
                                                       for i in range(3)])]
    assert pool.calls == 3 and cache.hits == 3 and len(cache) == 3
    for a, b in zip(first, again):
        assert b.job_id.startswith("b") and a.displacement_m == b.displacement_m
        np.testing.assert_array_equal(a.trajectory, b.trajectory)
    # The cache persists, and the profile is part of the key.
    cache.close()
    reopened = LabelCache(tmp_path / "labels.sqlite")
    assert reopened.get(jobs[0]) is not None
    other = job(v, topo, obj)
    other.profile_hash = "0" * 16
    assert job_key(other) != job_key(jobs[0]) and reopened.get(other) is None
