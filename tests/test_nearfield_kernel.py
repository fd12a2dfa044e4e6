"""The near-field features' fast paths give today's features: the compiled pass (trainer/deepsim/nearfield_kernel.py)
and the torch path against the reference implementation (trainer/deepsim/nearfield_reference.py, the values the
default surrogate was fitted on), on the candidates a search screens; a rigid move handed over as a turn and a
shift gives what the moved vertices give; gradients still flow (the torch path)."""

import numpy as np
import pytest
import torch

from protocol import HandTopology
from trainer.training.batches import ObjectTable
from trainer.data.synth import SynthGenerator
from trainer.deepsim import nearfield_kernel
from trainer.deepsim.nearfield import N_GLOBAL, split_features
from trainer.deepsim.nearfield_reference import ReferenceNearFieldFeatures
from trainer.deepsim.surrogates import load_surrogate
from trainer.hand import load_hand
from trainer.hand.lbs import axis_angle_to_matrix

OBJECTS = ["061_foam_brick", "025_mug", "011_banana"]
K = 64  # candidates per row


@pytest.fixture(scope="module")
def setting():
    hand = load_hand("procedural")
    table = ObjectTable(OBJECTS, None, 24)
    surrogate = load_surrogate("default")
    features = surrogate.features(table, HandTopology(hand.faces.numpy(), hand.parts.numpy()))
    reference = ReferenceNearFieldFeatures(features.objects, features.hand_faces, features.n_hand_verts)
    gen = SynthGenerator(hand, OBJECTS, seed=3, image_size=64)
    rng = np.random.default_rng(0)
    rows = []
    for r in range(4):  # the search's candidates: the object moved about 3 mm and 3 degrees, the hand's root too
        sc = gen.scene(r)
        turn = axis_angle_to_matrix(torch.tensor(0.05 * rng.standard_normal((K, 3)), dtype=torch.float32)).numpy()
        h_turn = axis_angle_to_matrix(torch.tensor(0.03 * rng.standard_normal((K, 3)), dtype=torch.float32)).numpy()
        shift = sc.joints3d[0] + 0.003 * rng.standard_normal((K, 3))
        rows.append(dict(base=sc.verts, pivot=sc.joints3d[0], h_turn=h_turn, shift=shift,
                         obj_rot=turn @ sc.obj_rot, obj_trans=sc.obj_trans + 0.003 * rng.standard_normal((K, 3)),
                         obj=table.index[sc.obj.name]))
    base = np.stack([r["base"] for r in rows])  # (R, V, 3)
    row = np.repeat(np.arange(len(rows)), K)
    h_turn, shift = np.concatenate([r["h_turn"] for r in rows]), np.concatenate([r["shift"] for r in rows])
    pivot = np.repeat(np.stack([r["pivot"] for r in rows]), K, 0)
    verts = np.einsum("kij,kvj->kvi", h_turn, base[row] - pivot[:, None]) + shift[:, None]  # moved, materialised
    off = shift - np.einsum("kij,kj->ki", h_turn, pivot)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return dict(surrogate=surrogate, features=features, reference=reference, verts=t(verts), root=t(shift),
                obj_rot=t(np.concatenate([r["obj_rot"] for r in rows])),
                obj_trans=t(np.concatenate([r["obj_trans"] for r in rows])),
                obj_index=torch.as_tensor(np.repeat([r["obj"] for r in rows], K)), base=t(base), row=torch.as_tensor(row),
                h_turn=t(h_turn), off=t(off))


def _args(s):
    return s["verts"], s["root"], s["obj_rot"], s["obj_trans"], s["obj_index"]


def _compare(x, ref, n_points):
    """The same features: the per-sample values to float rounding, the chosen points' distances (sorted, as
    the PointNet pools them in any order) to float rounding in all but a few configurations, where the last
    point chosen is a near tie at the selection's edge."""
    p, g = split_features(x, n_points)
    pr, gr = split_features(ref, n_points)
    assert g.shape[1] == N_GLOBAL and torch.allclose(g, gr, atol=2e-5, rtol=1e-5)
    for part in (slice(0, n_points // 2), slice(n_points // 2, n_points)):
        d, dr = p[:, part, 3].sort(1).values, pr[:, part, 3].sort(1).values
        same = (d - dr).abs().amax(1) < 1e-4
        assert same.float().mean() >= 0.97, f"{int((~same).sum())} of {len(same)} configurations chose other points"
        # positions and normals of the chosen points, as sets, where the distances agree
        a, b = p[same][:, part], pr[same][:, part]
        key = lambda q: q[..., 3] * 1e4 + q[..., 0]  # noqa: E731 - distance first, then x: a stable order
        ia, ib = key(a).sort(1).indices, key(b).sort(1).indices
        sa, sb = (q.gather(1, i[..., None].expand(-1, -1, q.shape[-1])) for q, i in ((a, ia), (b, ib)))
        close = (sa - sb).abs().amax(-1).amax(-1) < 1e-3
        assert close.float().mean() >= 0.97


@pytest.mark.skipif(not nearfield_kernel.available(), reason="numba is not installed")
def test_the_compiled_pass_gives_the_reference_features_and_predictions(setting):
    s = setting
    with torch.no_grad():
        ref = s["reference"](*_args(s))
        x = s["features"](*_args(s))  # the compiled pass: no gradient, CPU
        s["features"].use_kernel = False
        try:
            xt = s["features"](*_args(s))
        finally:
            s["features"].use_kernel = True
        n = s["features"].n_points
        _compare(x, ref, n)
        _compare(xt, ref, n)
        m = s["surrogate"].model
        y, yr = m.outputs(x), m.outputs(ref)
        close = (y - yr).abs().amax(1) < 1e-3
        assert close.float().mean() >= 0.97 and float((y - yr)[:, 0].abs().max()) < 0.05


@pytest.mark.skipif(not nearfield_kernel.available(), reason="numba is not installed")
def test_a_rigid_move_given_as_turn_and_shift_is_the_moved_hand(setting):
    s = setting
    with torch.no_grad():
        moved = s["features"](*_args(s))
        rigid = s["features"].rigid(s["base"], s["row"], s["h_turn"], s["off"], s["root"], s["obj_rot"], s["obj_trans"],
                                    s["obj_index"])
        _compare(rigid, moved, s["features"].n_points)
        # the same through the surrogate's batched call, and the torch path's materialised fallback
        sd, logit = s["surrogate"].predict_rigid(s["features"], s["base"].numpy(), s["row"].numpy(), s["h_turn"].numpy(),
                                                 s["off"].numpy(), s["root"].numpy(), s["obj_rot"].numpy(),
                                                 s["obj_trans"].numpy(), s["obj_index"].numpy())
        sd2, _ = s["surrogate"].predict(s["features"], *(a.numpy() for a in _args(s)))
        assert np.mean(np.abs(sd - sd2) < 1e-4 + 1e-3 * sd2) >= 0.97
        s["features"].use_kernel = False
        try:
            xt = s["features"].rigid(s["base"], s["row"], s["h_turn"], s["off"], s["root"], s["obj_rot"],
                                     s["obj_trans"], s["obj_index"])
        finally:
            s["features"].use_kernel = True
        _compare(xt, moved, s["features"].n_points)


def test_gradients_take_the_torch_path_and_flow_to_the_pose(setting):
    s = setting
    trans = s["obj_trans"][:8].clone().requires_grad_(True)
    verts = s["verts"][:8].clone().requires_grad_(True)
    x = s["features"](verts, s["root"][:8], s["obj_rot"][:8], trans, s["obj_index"][:8])
    sd = s["surrogate"].model.predict_sd(x).sum()
    sd.backward()
    assert trans.grad is not None and float(trans.grad.abs().sum()) > 0 and float(verts.grad.abs().sum()) > 0
    with torch.no_grad():  # and the values are the compiled pass's
        _compare(x.detach(), s["features"](verts.detach(), s["root"][:8], s["obj_rot"][:8], trans.detach(),
                                           s["obj_index"][:8]), s["features"].n_points)
