"""The object library: procedural YCB stand-ins and the real-model loader.

Expected sizes and volumes are written here from the published YCB dimensions, not taken from the
library, so a wrong builder cannot agree with itself.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from protocol import ObjectMesh
from simworker import meshio
from simworker.objects import check_object_mesh
from trainer.objects import (
    DEXYCB_OBJECTS,
    DEXYCB_SYMMETRIC_IDS,
    N_SURFACE_POINTS,
    ObjectRepairWarning,
    list_objects,
    load_object,
)
from trainer.objects import library
from trainer.objects.model import surface_sample

from helpers import write_ycb_obj as _write_obj

ROOT = Path(__file__).resolve().parents[1]
NAMES = list(DEXYCB_OBJECTS.values())

# Bounding-box extents (x, y, z) in mm; None where the stand-in is not built to a known size.
EXTENTS_MM = {
    "002_master_chef_can": (102, 102, 139),
    "003_cracker_box": (60, 158, 210),
    "004_sugar_box": (38, 89, 175),
    "005_tomato_soup_can": (66, 66, 101),
    "006_mustard_bottle": (50, 85, 175),
    "007_tuna_fish_can": (85, 85, 33),
    "008_pudding_box": (35, 89, 110),
    "009_gelatin_box": (28, 73, 85),
    "010_potted_meat_can": (50, 82, 97),
    "011_banana": (None, 36, 178.4),  # 190 mm along the curve; 178.4 is the DexYCB model's long extent
    "019_pitcher_base": (144.8, None, 242.6),  # DexYCB model extents
    "021_bleach_cleanser": (67.7, 102.4, 250.6),  # DexYCB model extents
    "024_bowl": (159, 159, 53),
    "025_mug": (116.9, 80, 82),  # x includes the handle (DexYCB model extent)
    "035_power_drill": (57.3, 184.2, 187.3),  # DexYCB model extents
    "036_wood_block": (85, 85, 200),
    "037_scissors": (14, 87, 200),
    "040_large_marker": (18, 18, 121),
    "051_large_clamp": (36.4, 121.6, 165.9),  # DexYCB model extents
    "052_extra_large_clamp": (37, 165, 213),
    "061_foam_brick": (50, 50, 75),
}
EXTENT_TOL_MM = 3.0


def _cylinder_m3(d_mm, h_mm):
    return np.pi * (d_mm / 2000) ** 2 * h_mm / 1000


def _box_m3(a_mm, b_mm, c_mm):
    return a_mm * b_mm * c_mm / 1e9


# Volumes that follow from the published dimensions (the real objects are cylinders and boxes).
VOLUME_M3 = {
    "002_master_chef_can": _cylinder_m3(102, 139),
    "005_tomato_soup_can": _cylinder_m3(66, 101),
    "007_tuna_fish_can": _cylinder_m3(85, 33),
    "040_large_marker": _cylinder_m3(18, 121),
    "003_cracker_box": _box_m3(60, 158, 210),
    "004_sugar_box": _box_m3(38, 89, 175),
    "008_pudding_box": _box_m3(35, 110, 89),
    "009_gelatin_box": _box_m3(28, 85, 73),
    "010_potted_meat_can": _box_m3(50, 97, 82),
    "036_wood_block": _box_m3(85, 85, 200),
    "061_foam_brick": _box_m3(50, 75, 50),
}
CONVEX = {
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "007_tuna_fish_can",
    "008_pudding_box", "009_gelatin_box", "010_potted_meat_can", "036_wood_block", "040_large_marker",
    "061_foam_brick",
}


def _distance_to_surface_m(points, model):
    sq, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points), model.verts, model.faces)
    return np.sqrt(sq)


def _symmetric_error_m(model, rotation):
    """Largest distance from the rotated sample to the surface, both ways (R and R^-1)."""
    pts = model.surface_points
    forward, back = _distance_to_surface_m(pts @ rotation.T, model), _distance_to_surface_m(pts @ rotation, model)
    return max(forward.max(), back.max())


# --------------------------------------------------------------------------- catalogue


def test_every_dexycb_object_is_available_by_name_and_id():
    assert list_objects() == NAMES
    for ycb_id, name in DEXYCB_OBJECTS.items():
        model = load_object(name)
        assert load_object(ycb_id) is model and load_object(np.int64(ycb_id)) is model  # cached
        assert (model.name, model.ycb_id, model.source) == (name, ycb_id, "procedural")
    assert DEXYCB_SYMMETRIC_IDS == (1, 13, 14, 16, 18, 19, 20, 21)
    assert [load_object(i).dexycb_symmetric for i in (1, 4, 14)] == [True, False, True]


@pytest.mark.parametrize("bad", ["mug", "099_unknown", 0, 22, 2.5])
def test_unknown_objects_are_refused(bad):
    with pytest.raises(KeyError):
        load_object(bad)


# --------------------------------------------------------------------------- meshes


@pytest.mark.parametrize("name", NAMES)
def test_mesh_is_watertight_outward_and_one_piece(name):
    model = load_object(name)
    v, f = model.verts, model.faces
    assert v.dtype == np.float64 and f.dtype == np.int64 and v.shape[1] == 3 and f.shape[1] == 3
    assert meshio.open_edge_count(f) == 0  # every edge in exactly two faces
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0 and np.isclose(mesh.volume, model.volume_m3)
    assert len(mesh.split(only_watertight=False)) == 1
    assert 100 <= len(f) <= 3000, len(f)
    assert np.array_equal(check_object_mesh(v, f, name), f)  # already outward: the simulator keeps it


@pytest.mark.parametrize("name", NAMES)
def test_convex_exactly_where_expected(name):
    model = load_object(name)
    assert meshio.is_convex(model.verts, model.faces) == (name in CONVEX)


@pytest.mark.parametrize("name", NAMES)
def test_extents_match_published_dimensions(name):
    extents_mm = load_object(name).extents_m * 1000
    for axis, want in enumerate(EXTENTS_MM[name]):
        if want is not None:
            assert abs(extents_mm[axis] - want) <= EXTENT_TOL_MM, (axis, extents_mm)


@pytest.mark.parametrize("name", sorted(VOLUME_M3))
def test_volume_close_to_real_object(name):
    assert load_object(name).volume_m3 == pytest.approx(VOLUME_M3[name], rel=0.10)


def test_thin_walled_and_handled_objects_are_hollow():
    # A wall of a few mm: far less material than the solid the outline encloses.
    bowl, mug = load_object("024_bowl"), load_object("025_mug")
    assert bowl.volume_m3 < 0.25 * _cylinder_m3(159, 53)
    assert mug.volume_m3 < 0.5 * _cylinder_m3(80, 82)


# --------------------------------------------------------------------------- frame, symmetries


@pytest.mark.parametrize("name", NAMES)
def test_corners_are_the_centred_bounding_box(name):
    model = load_object(name)
    lo, hi = model.verts.min(axis=0), model.verts.max(axis=0)
    np.testing.assert_allclose(lo + hi, 0, atol=1e-8)  # canonical origin at the bbox centre
    assert model.corners.shape == (8, 3)
    for i, corner in enumerate(model.corners):
        expect = [hi[k] if i & bit else lo[k] for k, bit in enumerate((4, 2, 1))]
        np.testing.assert_array_equal(corner, expect)


@pytest.mark.parametrize("name", NAMES)
def test_symmetries_map_the_object_onto_itself(name):
    model = load_object(name)
    rots = model.symmetries
    np.testing.assert_array_equal(rots[0], np.eye(3))
    np.testing.assert_allclose(rots @ rots.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rots.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-12)
    assert len(np.unique(np.round(rots, 9).reshape(len(rots), -1), axis=0)) == len(rots)
    for r in rots:
        assert _symmetric_error_m(model, r) < 1e-3


GROUP_SIZES = {  # rotations per object: 10-degree sampling of continuous symmetries
    "002_master_chef_can": 72, "005_tomato_soup_can": 72, "007_tuna_fish_can": 72, "024_bowl": 36,
    "040_large_marker": 36, "036_wood_block": 8, "061_foam_brick": 8, "003_cracker_box": 4, "004_sugar_box": 4,
    "008_pudding_box": 4, "009_gelatin_box": 4, "010_potted_meat_can": 4, "006_mustard_bottle": 2,
    "051_large_clamp": 2, "052_extra_large_clamp": 2,
}


@pytest.mark.parametrize("name", NAMES)
def test_symmetry_group_sizes(name):
    assert len(load_object(name).symmetries) == GROUP_SIZES.get(name, 1)


@pytest.mark.parametrize("name, rotvec_deg", [
    ("002_master_chef_can", (90, 0, 0)),
    ("007_tuna_fish_can", (0, 90, 0)),
    ("003_cracker_box", (0, 0, 90)),
    ("036_wood_block", (90, 0, 0)),
    ("061_foam_brick", (0, 90, 0)),
    ("024_bowl", (180, 0, 0)),
    ("040_large_marker", (180, 0, 0)),
    ("025_mug", (0, 0, 90)),
    ("025_mug", (0, 0, 180)),
    ("006_mustard_bottle", (0, 0, 90)),
    ("051_large_clamp", (0, 180, 0)),
    ("011_banana", (180, 0, 0)),
])
def test_a_rotation_that_is_no_symmetry_moves_the_surface(name, rotvec_deg):
    r = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    assert _symmetric_error_m(load_object(name), r) > 2e-3  # symmetries: < 1e-3


# --------------------------------------------------------------------------- sample, hash


@pytest.mark.parametrize("name", NAMES)
def test_surface_points_lie_on_the_surface(name):
    model = load_object(name)
    assert model.surface_points.shape == (N_SURFACE_POINTS, 3)
    assert _distance_to_surface_m(model.surface_points, model).max() < 1e-9


def test_surface_sample_is_area_weighted():
    # The cracker box's two 158 x 210 faces hold 60% of its area.
    pts = load_object("003_cracker_box").surface_points
    on_big_faces = np.mean(np.abs(pts[:, 0]) > 0.030 - 1e-6)
    assert on_big_faces == pytest.approx(2 * 158 * 210 / (2 * (60 * 158 + 60 * 210 + 158 * 210)), abs=0.05)


def test_rebuilding_gives_identical_meshes_samples_and_hashes():
    before = {n: load_object(n) for n in NAMES}
    library.build.cache_clear()
    for name in NAMES:
        again = load_object(name)
        assert again is not before[name]
        for field in ("verts", "faces", "symmetries", "corners", "surface_points"):
            np.testing.assert_array_equal(getattr(again, field), getattr(before[name], field))
        assert again.hash == before[name].hash


def test_samples_and_hashes_differ_between_objects():
    models = [load_object(n) for n in NAMES]
    assert len({m.hash for m in models}) == len(models)
    a, b = load_object("003_cracker_box"), load_object("004_sugar_box")
    assert not np.allclose(a.surface_points / a.extents_m, b.surface_points / b.extents_m)
    # The seed comes from the name: the same mesh under another name gets another sample.
    other = surface_sample(a.verts, a.faces, N_SURFACE_POINTS, seed=1)
    assert not np.array_equal(other, a.surface_points)


@pytest.mark.parametrize("name", NAMES)
def test_hash_and_asset_are_the_protocol_mesh(name):
    model = load_object(name)
    assert model.hash == ObjectMesh(model.verts, model.faces).hash
    asset = model.as_asset()
    assert isinstance(asset, ObjectMesh) and asset.name == name and asset.hash == model.hash


def test_cached_arrays_are_read_only():
    model = load_object("025_mug")
    for field in ("verts", "faces", "symmetries", "corners", "surface_points"):
        with pytest.raises(ValueError):
            getattr(model, field)[0] = 0


def test_imports_without_torch_and_is_the_same_in_a_fresh_process():
    # torch made unimportable; the hashes and samples of a new process equal this one's.
    code = (
        "import sys, json, hashlib; sys.modules['torch'] = None\n"
        "from trainer.objects import list_objects, load_object\n"
        "out = {n: [load_object(n).hash, hashlib.sha256(load_object(n).surface_points.tobytes()).hexdigest()]"
        " for n in list_objects()}\n"
        "assert 'torch' not in {m.split('.')[0] for m in sys.modules if sys.modules[m] is not None}\n"
        "print(json.dumps(out))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    for name, (h, sample_digest) in json.loads(done.stdout).items():
        model = load_object(name)
        assert h == model.hash
        assert sample_digest == hashlib.sha256(model.surface_points.tobytes()).hexdigest()


# --------------------------------------------------------------------------- real models (DexYCB layout)


def _box_mesh(extents_m, centre_m=(0.0, 0.0, 0.0)):
    box = trimesh.creation.box(extents=extents_m)
    return box.vertices + np.asarray(centre_m), box.faces


WOOD_BLOCK_M = (0.085, 0.085, 0.200)


def _model_file(root: Path, name: str) -> Path:
    return root / "models" / name / "textured_simple.obj"


def test_real_model_with_a_missing_face_is_repaired(tmp_path):
    box = trimesh.creation.box(extents=WOOD_BLOCK_M)
    side = np.all(np.isclose(box.face_normals, [1, 0, 0]), axis=1)  # the two triangles of the +x side
    path = _model_file(tmp_path, "036_wood_block")
    _write_obj(path, box.vertices, box.faces[~side], seams=True)
    with pytest.warns(ObjectRepairWarning, match="filled holes"):
        model = load_object(16, ycb_root=tmp_path)
    assert model.name == "036_wood_block" and model.source == str(path.resolve())
    assert meshio.open_edge_count(model.faces) == 0 and trimesh.Trimesh(model.verts, model.faces).is_winding_consistent
    assert model.volume_m3 == pytest.approx(np.prod(WOOD_BLOCK_M))
    np.testing.assert_allclose(model.extents_m, WOOD_BLOCK_M)
    assert len(model.symmetries) == 8  # the square block's rotations hold for this mesh
    assert model.hash == ObjectMesh(model.verts, model.faces).hash
    assert _distance_to_surface_m(model.surface_points, model).max() < 1e-9
    check_object_mesh(model.verts, model.faces)


def test_real_model_with_texture_seams_only_needs_no_repair(tmp_path):
    verts, faces = _box_mesh((0.05, 0.05, 0.075))
    _write_obj(_model_file(tmp_path, "061_foam_brick"), verts, faces, seams=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ObjectRepairWarning)
        model = load_object("061_foam_brick", tmp_path)
    assert len(model.verts) == 8 and len(model.faces) == 12


def test_real_model_keeps_its_frame_and_only_the_symmetries_that_hold(tmp_path):
    # Off the origin along x: about the origin only the identity and the flip about x still map it onto itself.
    verts, faces = _box_mesh(WOOD_BLOCK_M, centre_m=(0.01, 0.0, 0.0))
    _write_obj(_model_file(tmp_path, "036_wood_block"), verts, faces)
    model = load_object("036_wood_block", tmp_path)
    np.testing.assert_allclose(model.corners[0], [-0.0325, -0.0425, -0.1])
    np.testing.assert_allclose(model.symmetries, [np.eye(3), np.diag([1.0, -1.0, -1.0])], atol=1e-12)


def test_debris_attached_to_a_real_model_is_dropped(tmp_path):
    verts, faces = _box_mesh(WOOD_BLOCK_M)
    # A fin: a third face on one of the box's edges, no part of the solid.
    a, b = faces[0][:2]
    verts = np.vstack([verts, [[0.0, 0.0, 0.15]]])
    _write_obj(_model_file(tmp_path, "036_wood_block"), verts, np.vstack([faces, [[a, b, len(verts) - 1]]]))
    with pytest.warns(ObjectRepairWarning, match="kept the largest of 2 components"):
        model = load_object("036_wood_block", tmp_path)
    assert model.volume_m3 == pytest.approx(np.prod(WOOD_BLOCK_M)) and len(model.faces) == 12


def test_unrepairable_real_model_falls_back_to_its_convex_hull(tmp_path):
    # A box with an inner membrane at mid-height: its rim edges belong to three faces each, which no
    # repair makes manifold (and splitting there would keep half the box).
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.array(WOOD_BLOCK_M[:2]) / 2
    half_h = WOOD_BLOCK_M[2] / 2
    verts = np.vstack([np.c_[square, np.full(4, z)] for z in (-half_h, 0.0, half_h)])
    faces = [[0, 2, 1], [0, 3, 2], [8, 9, 10], [8, 10, 11], [4, 5, 6], [4, 6, 7]]
    for level in (0, 4):
        for i in range(4):
            j = (i + 1) % 4
            faces += [[level + i, level + j, level + 4 + j], [level + i, level + 4 + j, level + 4 + i]]
    _write_obj(_model_file(tmp_path, "036_wood_block"), verts, faces)
    with pytest.warns(ObjectRepairWarning, match="convex hull"):
        model = load_object("036_wood_block", tmp_path)
    assert meshio.is_convex(model.verts, model.faces)
    assert model.volume_m3 == pytest.approx(np.prod(WOOD_BLOCK_M))
    check_object_mesh(model.verts, model.faces)


def test_real_model_is_cached_until_the_file_changes(tmp_path):
    path = _model_file(tmp_path, "061_foam_brick")
    _write_obj(path, *_box_mesh((0.05, 0.05, 0.075)))
    first = load_object(21, tmp_path)
    assert load_object("061_foam_brick", tmp_path) is first
    _write_obj(path, *_box_mesh((0.05, 0.05, 0.080)), seams=True)
    assert load_object(21, tmp_path).extents_m[2] == pytest.approx(0.080)


@pytest.mark.parametrize("which", ["025_mug", 14])
def test_missing_real_model_names_the_expected_path(tmp_path, which):
    (tmp_path / "models").mkdir()
    with pytest.raises(FileNotFoundError, match=re.escape(str(_model_file(tmp_path.resolve(), "025_mug")))):
        load_object(which, ycb_root=tmp_path)
