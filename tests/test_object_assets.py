"""Library objects and the hand as the pool's assets: content-addressed, decomposed once, simulated."""


import numpy as np

from protocol import DEEPSIMHO_V1, ObjectMesh, packb, unpackb
from protocol.messages import asset_from_wire
from simworker import decompose
from trainer.hand import load_hand
from trainer.objects import load_object


def test_a_library_object_is_decomposed_once_then_reused(tmp_path):
    banana = load_object("011_banana")  # non-convex, and quick for CoACD
    params = DEEPSIMHO_V1.decomposition
    pieces, source = decompose.convex_pieces(banana.verts, banana.faces, banana.hash, params, tmp_path)
    assert source == "coacd" and len(pieces) >= 2
    again, source = decompose.convex_pieces(banana.verts, banana.faces, banana.hash, params, tmp_path)
    assert source == "cache"  # read back, not decomposed again
    assert all(np.array_equal(a[0], b[0]) for a, b in zip(pieces, again))
    can = load_object("005_tomato_soup_can")
    _, source = decompose.convex_pieces(can.verts, can.faces, can.hash, params, tmp_path)
    assert source == "convex"  # convex objects need no decomposition at all


def test_object_and_hand_assets_round_trip_by_content_hash():
    mug = load_object("025_mug").as_asset()
    back = asset_from_wire(unpackb(packb(mug.to_wire())))
    assert isinstance(back, ObjectMesh) and back.hash == mug.hash == load_object("025_mug").hash
    topo = load_hand().topology()
    back = asset_from_wire(unpackb(packb(topo.to_wire())))
    assert back.hash == topo.hash and len(np.unique(back.parts)) == 16
    np.testing.assert_array_equal(back.faces, topo.faces)
