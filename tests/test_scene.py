"""Scene building, hand parts, decomposition cache, divergence: each piece on its own."""

import dataclasses
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh

from helpers import box, cube_object, job, pads
from protocol import DEEPSIMHO_V1, DecompositionParams, HandTopology, ObjectMesh
from protocol.profile import register_profile
from simworker import decompose
from simworker.engine import Simulator
from simworker.hand import degenerate_part_problem, hand_parts, parts_from_weights
from simworker.meshio import from_msh, to_msh
from simworker.objects import prepare_object
from simworker.run import run_profile
from simworker.scene import build_scene


def test_parts_take_every_face_touching_their_vertices():
    # A strip of 4 quads (8 triangles) along x; vertices labelled by x so parts meet at shared edges.
    xs = np.arange(5, dtype=float)
    verts = np.array([[x, y, 0.0] for x in xs for y in (0.0, 1.0)])
    faces = []
    for i in range(4):
        a, b, c, d = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
        faces += [[a, c, b], [b, c, d]]
    labels = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1])  # x = 0, 1 -> part 0; x = 2, 3, 4 -> part 1
    parts = hand_parts(HandTopology(np.array(faces), labels))
    assert parts.labels == (0, 1)
    # Part 0 gets quads 0 and 1 (touching x=0,1) -> vertices at x = 0, 1, 2 (border shared with part 1).
    np.testing.assert_array_equal(parts.vert_index[0], [0, 1, 2, 3, 4, 5])
    # Part 1 gets quads 1, 2, 3 (quad 1 touches its vertices at x=2) -> vertices at x = 1..4.
    np.testing.assert_array_equal(parts.vert_index[1], [2, 3, 4, 5, 6, 7, 8, 9])
    assert len(parts.faces[0]) == 4 and len(parts.faces[1]) == 6
    assert verts[parts.vert_index[0], 0].max() == 2 and verts[parts.vert_index[1], 0].min() == 1
    for idx, f in zip(parts.vert_index, parts.faces):
        assert f.min() == 0 and f.max() == len(idx) - 1


def test_parts_from_weights_is_the_argmax():
    w = np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8], [0.3, 0.4, 0.3]])
    np.testing.assert_array_equal(parts_from_weights(w), [0, 2, 1])


def test_degenerate_parts_are_named():
    v, f, lab = pads(0.001)
    parts = hand_parts(HandTopology(f, lab))
    assert degenerate_part_problem(parts, v) is None
    flat = v.copy()
    flat[lab == 0, 0] = -0.02
    assert "hand part 0 is degenerate" in degenerate_part_problem(parts, flat)


def test_msh_round_trip_is_float32_exact():
    v, f = box([0.1, 0.2, 0.3], [0.01, 0.02, 0.03])
    v2, f2 = from_msh(to_msh(v, f))
    np.testing.assert_array_equal(v2, v.astype(np.float32))
    np.testing.assert_array_equal(f2, f)


def test_scene_is_the_method():
    v, f, lab = pads(0.001)
    topo = HandTopology(f, lab)
    obj = prepare_object(cube_object(), DEEPSIMHO_V1)
    parts = hand_parts(topo)
    meshes = [(lb, v[idx], fc) for lb, idx, fc in zip(parts.labels, parts.vert_index, parts.faces)]
    scene = build_scene(DEEPSIMHO_V1, obj, meshes)
    root = ET.fromstring(scene.xml)
    opt = root.find("option")
    assert opt.get("timestep") == "0.002" and opt.get("gravity") == "0.0 9.8 0.0" and opt.get("integrator") == "Euler"
    hand = root.find("worldbody/body[@name='hand']")
    assert hand.find("joint") is None and hand.find("freejoint") is None  # welded to the world
    assert len(hand.findall("geom")) == 2
    objb = root.find("worldbody/body[@name='object']")
    assert objb.find("freejoint") is not None
    assert float(objb.find("inertial").get("mass")) == pytest.approx(0.064)
    ad = root.find("actuator/adhesion")
    assert ad.get("body") == "hand" and ad.get("gain") == "100.0" and ad.get("ctrlrange") == "0.0 10.0"
    assert all(name.endswith(".msh") for name in scene.assets)
    model = scene.compile()
    assert model.nbody == 3 and model.nu == 1 and model.nmesh == 3
    # Explicit inertial: overlapping pieces do not change the mass.
    assert model.body_mass[2] == pytest.approx(0.064)


def test_trajectory_and_final_pose_come_from_qpos_not_stale_xpos():
    v, f, lab = pads(0.0)
    topo = HandTopology(f, lab)
    obj = prepare_object(cube_object(), DEEPSIMHO_V1)
    parts = hand_parts(topo)
    far = v + [0, 0, 1]
    meshes = [(lb, far[idx], fc) for lb, idx, fc in zip(parts.labels, parts.vert_index, parts.faces)]
    model = build_scene(DEEPSIMHO_V1, obj, meshes).compile()
    ro = run_profile(model, DEEPSIMHO_V1, np.eye(3), np.zeros(3))
    assert ro.divergence is None and ro.initial_ncon == 0
    assert ro.final_trans_m[1] == pytest.approx(9.8 * 0.002**2 * 100 * 101 / 2, rel=1e-12)


def test_divergence_is_reported_not_labelled():
    """A feather-light object under 1000 N of adhesion: MuJoCo flags bad accelerations and resets the
    state, which would otherwise look like a perfectly stable object."""
    prof = register_profile(dataclasses.replace(DEEPSIMHO_V1, name="test-feather", object_density_kgpm3=1e-6))
    v, f, lab = pads(0.001, sides=(-1,))
    sim = Simulator()
    topo = HandTopology(f, lab)
    sim.add_hand_topology(topo)
    obj = cube_object()
    sim.add_object(obj)
    r = sim.simulate(job(v, topo, obj, profile=prof))
    assert r.status == "diverged"
    assert "bad acceleration" in r.error
    assert np.isnan(r.displacement_m) and not r.stable
    assert r.contact  # initial-pose facts are still reported


def test_unknown_assets_and_profile_mismatch_are_errors():
    v, f, lab = pads(0.001)
    topo = HandTopology(f, lab)
    obj = cube_object()
    sim = Simulator()
    r = sim.simulate(job(v, topo, obj))
    assert r.status == "error" and "unknown asset" in r.error and topo.hash in r.error
    sim.add_hand_topology(topo)
    sim.add_object(obj)
    j = job(v, topo, obj)
    j.profile_hash = "0" * 16
    r = sim.simulate(j)
    assert r.status == "error" and "hash mismatch" in r.error
    j = job(v, topo, obj)
    j.hand_verts = j.hand_verts[:-1]
    r = sim.simulate(j)
    assert r.status == "invalid" and "vertices, the hand topology has" in r.error


def _l_shape() -> ObjectMesh:
    a = trimesh.creation.box(extents=[0.06, 0.02, 0.02])
    b = trimesh.creation.box(extents=[0.02, 0.06, 0.02])
    b.apply_translation([0.02, 0.02, 0])
    m = a.union(b, engine="manifold")
    return ObjectMesh(m.vertices, m.faces, "L")


def test_non_convex_objects_are_decomposed_once_then_read_from_cache(tmp_path):
    obj = _l_shape()
    params = DecompositionParams(threshold=0.05)
    pieces, source = decompose.convex_pieces(obj.verts, obj.faces, obj.hash, params, tmp_path)
    assert source == "coacd" and len(pieces) >= 2
    again, source2 = decompose.convex_pieces(obj.verts, obj.faces, obj.hash, params, tmp_path)
    assert source2 == "cache"
    for (v1, f1), (v2, f2) in zip(pieces, again):
        np.testing.assert_array_equal(v1, v2)
        np.testing.assert_array_equal(f1, f2)
    # Other parameters, other entry.
    _, source3 = decompose.convex_pieces(obj.verts, obj.faces, obj.hash, DecompositionParams(threshold=0.1), tmp_path)
    assert source3 == "coacd"
    assert len(list((tmp_path / "coacd").glob("*.npz"))) == 2
    # The pieces cover the object: their hull volumes add up to at least its volume.
    vol = sum(trimesh.Trimesh(v, f).convex_hull.volume for v, f in pieces)
    assert vol >= 0.99 * trimesh.Trimesh(obj.verts, obj.faces).volume


def test_a_damaged_cache_entry_is_recomputed(tmp_path):
    obj = _l_shape()
    params = DecompositionParams()
    decompose.convex_pieces(obj.verts, obj.faces, obj.hash, params, tmp_path)
    (entry,) = (tmp_path / "coacd").glob("*.npz")
    entry.write_bytes(b"truncated")
    _, source = decompose.convex_pieces(obj.verts, obj.faces, obj.hash, params, tmp_path)
    assert source == "coacd"


def test_the_worker_never_imports_torch_or_trainer():
    code = (
        "import sys, simworker.cli, simworker.engine, simworker.batch, simworker.configs, protocol;"
        "simworker.cli.build_parser();"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'trainer', 'torchvision')];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
