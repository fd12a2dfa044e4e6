"""Physics against answers known without the code."""

import dataclasses

import numpy as np
import pytest
import trimesh

from helpers import CUBE_HALF_M, box, cube_object, free_fall_m, hand_from_parts, job, pads
from protocol import DEEPSIMHO_V1, DEEPSIMHO_V1_FAST, HandTopology, ObjectMesh
from simworker.engine import Simulator


def simulate(verts, faces, labels, obj, rot=None, trans=None, profile=DEEPSIMHO_V1, rest=None):
    sim = Simulator()
    topo = HandTopology(faces, labels, verts if rest is None else rest)
    sim.add_hand_topology(topo)
    sim.add_object(obj)
    return sim.simulate(job(verts, topo, obj, rot, trans, profile))


@pytest.mark.parametrize("profile", [DEEPSIMHO_V1, DEEPSIMHO_V1_FAST], ids=lambda p: p.name)
def test_free_fall_matches_semi_implicit_euler(profile):
    v, f, lab = pads(0.0)
    r = simulate(v + [0.0, 0.0, 1.0], f, lab, cube_object(), profile=profile)  # hand 1 m away
    assert r.status == "ok", r.error
    expected = free_fall_m(profile.n_steps, profile.timestep_s)
    assert expected == pytest.approx(0.19796, abs=1e-9)
    assert r.displacement_m == pytest.approx(expected, rel=1e-3)
    assert not r.stable and not r.contact and r.penetration_m == 0.0
    # The trajectory samples the fall every 10 steps; gravity is +y of the camera frame.
    steps = profile.trajectory_every_steps * np.arange(1, profile.n_trajectory_samples + 1)
    want = [[0.0, free_fall_m(n, profile.timestep_s), 0.0] for n in steps]
    np.testing.assert_allclose(r.trajectory, want, rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(r.final_trans, want[-1], rtol=1e-3)
    np.testing.assert_allclose(r.final_rot, np.eye(3), atol=1e-12)


def test_free_fall_follows_a_rotated_object_origin():
    """SD is the displacement of the canonical origin, wherever it is placed and however rotated."""
    v, f, lab = pads(0.0)
    rot = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]
    trans = np.array([0.1, -0.2, 0.5])
    r = simulate(v + [0.0, 0.0, 3.0], f, lab, cube_object(centre=(0.01, 0.0, 0.0)), rot, trans)
    assert r.displacement_m == pytest.approx(free_fall_m(100, 0.002), rel=1e-3)
    np.testing.assert_allclose(r.final_rot, rot, atol=1e-9)  # no torque in free fall


@pytest.mark.parametrize("profile", [DEEPSIMHO_V1, DEEPSIMHO_V1_FAST], ids=lambda p: p.name)
def test_object_squeezed_between_two_pads_stays(profile):
    v, f, lab = pads(0.001)
    r = simulate(v, f, lab, cube_object(), profile=profile)
    assert r.status == "ok", r.error
    assert r.contact
    assert r.displacement_m < 0.01 and r.stable


def test_one_pad_with_adhesion_is_not_enough():
    """DeepSimHO sets the adhesion so that a one-sided touch does not hold the object."""
    v, f, lab = pads(0.001, sides=(-1,))
    r = simulate(v, f, lab, cube_object())
    assert r.status == "ok" and r.contact
    assert r.displacement_m > 0.01 and not r.stable


def test_no_adhesion_means_the_squeeze_alone_decides():
    v, f, lab = pads(0.001, sides=(-1,))
    prof = dataclasses.replace(DEEPSIMHO_V1, name="test-no-adhesion", adhesion_ctrl=0.0)
    from protocol.profile import register_profile

    register_profile(prof)
    r = simulate(v, f, lab, cube_object(), profile=prof)
    # Without adhesion the single pad only exerts friction from the tiny overlap: it slides down, slower
    # than a free fall by the friction (nothing falls faster), and far more than the 1 cm of "stable".
    fall = free_fall_m(DEEPSIMHO_V1.n_steps, DEEPSIMHO_V1.timestep_s)
    assert 0.5 * fall < r.displacement_m <= fall * (1 + 1e-6) and not r.stable


def _palm_under_cube(overlap_m=0.0005, half_m=0.005):
    """A flat plate under the cube (gravity is +y, the camera frame's down), overlapping its face."""
    v, f = box([0.0, CUBE_HALF_M + half_m - overlap_m, 0.0], [0.05, half_m, 0.05])
    return hand_from_parts([(v, f)])


def test_a_cube_resting_on_a_palm_stays_without_adhesion():
    """The plate carries the cube: it settles by about the overlap, far under the 1 cm of "stable". (PD is 0:
    no plate vertex is inside the cube, only its face is.)"""
    verts, faces, lab = _palm_under_cube()
    prof = dataclasses.replace(DEEPSIMHO_V1, name="test-no-adhesion", adhesion_ctrl=0.0)
    from protocol.profile import register_profile

    register_profile(prof)
    r = simulate(verts, faces, lab, cube_object(), profile=prof)
    assert r.status == "ok" and r.contact and r.stable
    assert r.displacement_m < 0.001 and r.penetration_m == 0.0


def test_adhesion_pulls_a_cube_resting_on_a_palm_into_it():
    """deepsimho-v1's adhesion (1000 N toward the hand for the whole run, as the reference code sets it)
    is balanced between the pads of a grasp, but a one-sided support has nothing to balance it: the soft
    contact gives way and the cube sinks into the palm, so a cube resting on an open palm is labelled
    unstable (docs/facts.md). Known without the code: it moves along +y (into the plate), not away, and
    ends held inside the plate's slab, not fallen through it."""
    half = 0.005
    verts, faces, lab = _palm_under_cube(half_m=half)
    r = simulate(verts, faces, lab, cube_object())
    assert r.status == "ok" and r.contact and not r.stable
    move = r.final_trans - np.zeros(3)
    assert move[1] > 0.01 and abs(move[0]) < 1e-6 and abs(move[2]) < 1e-6
    top, bottom = CUBE_HALF_M - 0.0005, CUBE_HALF_M - 0.0005 + 2 * half
    assert top <= r.final_trans[1] <= bottom  # the cube's centre is in the palm
    assert np.abs(np.diff(r.trajectory[-3:, 1])).max() < 0.002  # and held there, not still falling


def test_two_centimetre_gap_gives_no_contact():
    v, f, lab = pads(-0.02)
    r = simulate(v, f, lab, cube_object())
    assert r.status == "ok"
    assert not r.contact
    assert r.penetration_m == 0.0
    assert r.displacement_m == pytest.approx(free_fall_m(100, 0.002), rel=1e-3)


def _probe(tip, depth_dir):
    """A small tetrahedron part whose first vertex is ``tip`` and whose body lies outside along -depth_dir."""
    tip = np.asarray(tip, float)
    d = np.asarray(depth_dir, float) / np.linalg.norm(depth_dir)
    a = np.cross(d, [0.3, 0.7, 0.1])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    back = tip - 0.03 * d
    verts = np.array([tip, back + 0.01 * a, back - 0.005 * a + 0.009 * b, back - 0.005 * a - 0.009 * b])
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    return verts, faces


@pytest.mark.parametrize("depth_m", [0.0003, 0.002, 0.005, 0.012])
def test_vertex_at_known_depth_gives_that_penetration(depth_m):
    # Tip pushed into the +x face of the cube by depth_m, away from the other faces.
    tip = [CUBE_HALF_M - depth_m, 0.004, -0.003]
    v, f, lab = hand_from_parts([_probe(tip, [-1, 0, 0]), box([0, 0, 1.0], [0.01] * 3)])
    r = simulate(v, f, lab, cube_object())
    assert r.penetration_m == pytest.approx(depth_m, abs=2e-4)  # a true distance, not squared
    assert r.contact


def test_penetration_in_a_rotated_and_translated_object():
    rot = trimesh.transformations.rotation_matrix(1.1, [0.2, -1, 0.4])[:3, :3]
    trans = np.array([0.05, 0.02, 0.4])
    depth = 0.004
    tip_obj = np.array([0.001, -0.002, -(CUBE_HALF_M - depth)])  # inside the -z face
    probe_v, probe_f = _probe(tip_obj, [0, 0, 1])
    v, f, lab = hand_from_parts([(probe_v @ rot.T + trans, probe_f), box([0, 0, 2.0], [0.01] * 3)])
    r = simulate(v, f, lab, cube_object(), rot, trans)
    assert r.penetration_m == pytest.approx(depth, abs=2e-4)


def test_vertices_outside_give_zero_penetration():
    tip = [CUBE_HALF_M + 0.001, 0.0, 0.0]
    v, f, lab = hand_from_parts([_probe(tip, [-1, 0, 0]), box([0, 0, 1.0], [0.01] * 3)])
    r = simulate(v, f, lab, cube_object())
    assert r.penetration_m == 0.0
    assert not r.contact


def test_object_mass_and_inertia_come_from_the_watertight_mesh():
    from simworker.objects import prepare_object

    obj = cube_object(centre=(0.03, 0.0, -0.01))
    prep = prepare_object(obj, DEEPSIMHO_V1)
    side = 2 * CUBE_HALF_M
    mass = 1000.0 * side**3
    assert prep.mass_kg == pytest.approx(mass, rel=1e-9)
    np.testing.assert_allclose(prep.com_m, [0.03, 0.0, -0.01], atol=1e-12)
    np.testing.assert_allclose(prep.inertia_kgm2, np.eye(3) * mass * side**2 / 6, rtol=1e-9, atol=1e-15)
    assert prep.pieces_source == "convex" and prep.n_pieces == 1


def test_inward_wound_object_is_reoriented():
    v, f = box([0, 0, 0], [CUBE_HALF_M] * 3)
    obj = ObjectMesh(v, f[:, ::-1])
    tip = [CUBE_HALF_M - 0.003, 0.0, 0.0]
    pv, pf, lab = hand_from_parts([_probe(tip, [-1, 0, 0]), box([0, 0, 1.0], [0.01] * 3)])
    r = simulate(pv, pf, lab, obj)
    assert r.penetration_m == pytest.approx(0.003, abs=2e-4)


def test_rigid_mode_agrees_with_exact_mode_for_rigid_parts():
    """Parts rotated and moved rigidly away from the reference pose: both modes see the same hulls.
    They are not bit-identical: MuJoCo's mesh frame (the hull's principal axes) is computed from the
    posed float32 vertices in exact mode, and contact points on flat faces depend on that frame."""
    rest_v, f, lab = pads(0.0015)
    rng = np.random.default_rng(3)
    for _ in range(3):
        rot = trimesh.transformations.rotation_matrix(rng.uniform(0, 6.28), rng.normal(size=3))[:3, :3]
        trans = rng.normal(size=3) * 0.1
        posed = rest_v @ rot.T + trans
        exact = simulate(posed, f, lab, cube_object(), rot, trans, DEEPSIMHO_V1, rest=rest_v)
        fast = simulate(posed, f, lab, cube_object(), rot, trans, DEEPSIMHO_V1_FAST, rest=rest_v)
        assert exact.status == fast.status == "ok"
        assert exact.stable and fast.stable
        assert fast.displacement_m == pytest.approx(exact.displacement_m, abs=1e-3)
        assert fast.timing_s["rigid_fit_residual_m"] < 1e-9


def test_rigid_mode_finds_contacts_after_parts_moved_far():
    """Regression for stale per-body bounding volumes: parts compiled far from the object must still
    collide once moved onto it."""
    v, f, lab = pads(0.0015)
    rest = v + [0.0, 0.0, 0.5]  # reference pose 50 cm away from where the parts are simulated
    r = simulate(v, f, lab, cube_object(), profile=DEEPSIMHO_V1_FAST, rest=rest)
    assert r.status == "ok" and r.contact and r.stable


def test_kabsch_recovers_a_known_rigid_motion():
    from simworker.rigid import kabsch_many

    rng = np.random.default_rng(1)
    ref = rng.normal(size=(20, 3))
    rot = trimesh.transformations.rotation_matrix(2.0, [1, -2, 0.5])[:3, :3]
    t = np.array([0.3, -0.1, 2.0])
    rots, ts = kabsch_many([ref, ref], [ref @ rot.T + t, ref])
    np.testing.assert_allclose(rots[0], rot, atol=1e-12)
    np.testing.assert_allclose(ts[0], t, atol=1e-12)
    np.testing.assert_allclose(rots[1], np.eye(3), atol=1e-12)


def test_refitted_hand_bvh_bounds_the_moved_geoms():
    """After a rigid move the hand body's BVH nodes must contain every geom box again."""
    import mujoco

    from simworker.rigid import RigidHandScene
    from simworker.hand import hand_parts
    from simworker.objects import prepare_object

    v, f, lab = pads(0.001)
    topo = HandTopology(f, lab, v)
    scene = RigidHandScene(DEEPSIMHO_V1_FAST, prepare_object(cube_object(), DEEPSIMHO_V1_FAST), hand_parts(topo), v)
    rot = trimesh.transformations.rotation_matrix(0.9, [0, 1, 1])[:3, :3]
    scene.pose(v @ rot.T + [0.3, 0.0, 0.0])
    m, d = scene.model, scene.data
    mujoco.mj_forward(m, d)
    hand = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "hand")
    root = m.bvh_aabb[m.body_bvhadr[hand]]
    for g in scene.geom_ids:
        # Corners of the geom's box, in the world, then in the body's inertial frame.
        c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h + c
        world = corners @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
        local = (world - d.xipos[hand]) @ d.ximat[hand].reshape(3, 3)
        assert np.all(np.abs(local - root[:3]) <= root[3:] + 1e-9)


def test_rebuilt_hand_meshes_are_never_served_stale_from_mujocos_asset_cache():
    """Exact mode reuses mesh asset names with new contents in every job; MuJoCo's process-wide
    asset cache must key on content, or a job would simulate the previous job's hand."""
    v, f, lab = pads(0.001)
    sim = Simulator()
    topo = HandTopology(f, lab)
    obj = cube_object()
    sim.add_hand_topology(topo)
    sim.add_object(obj)
    first = sim.simulate(job(v, topo, obj))
    far = sim.simulate(job(v + [0.0, 0.0, 0.5], topo, obj))
    again = sim.simulate(job(v, topo, obj))
    assert first.stable and first.contact
    assert far.displacement_m == pytest.approx(free_fall_m(100, 0.002), rel=1e-3) and not far.contact
    assert again.displacement_m == first.displacement_m


def test_finite_difference_gradient_of_sd():
    """Free fall: SD does not depend on where the object starts, so its gradient is zero. Held between
    two pads, moving the object changes how it settles: a finite, non-zero gradient."""
    v, f, lab = pads(0.001)
    sim = Simulator()
    topo = HandTopology(f, lab)
    sim.add_hand_topology(topo)
    obj = cube_object()
    sim.add_object(obj)
    far = job(v + [0, 0, 1.0], topo, obj)
    far.gradient = True
    r = sim.simulate(far)
    assert r.status == "ok" and r.grad_obj.shape == (6,)
    np.testing.assert_allclose(r.grad_obj, 0.0, atol=1e-6)
    one = job(pads(0.002, sides=(-1,))[0], HandTopology(*pads(0.002, sides=(-1,))[1:]), obj)
    sim.add_hand_topology(HandTopology(*pads(0.002, sides=(-1,))[1:]))
    one.gradient = True
    r = sim.simulate(one)
    assert r.status == "ok" and np.isfinite(r.grad_obj).all() and np.abs(r.grad_obj).max() > 1e-3
    plain = sim.simulate(job(pads(0.002, sides=(-1,))[0], HandTopology(*pads(0.002, sides=(-1,))[1:]), obj))
    assert plain.grad_obj is None and plain.displacement_m == r.displacement_m


def test_the_metrics_count_failed_simulations_as_unstable_and_exclude_only_errors():
    """Four scored rows and one left out, with answers known by hand: an ok stable row (SD 2 mm, in
    contact 3 mm deep), an ok unstable one (SD 5 cm, no contact), a diverged one (in contact 1 mm deep at
    the start), an invalid one (NaN input: nothing measured) and a job that could not run (error)."""
    from simworker.report import format_metrics, physics_metrics

    nan = float("nan")
    results = {
        "status": np.array(["ok", "ok", "diverged", "invalid", "error"]),
        "displacement": np.array([0.002, 0.05, nan, nan, nan]),
        "stable": np.array([True, False, False, False, False]),
        "contact": np.array([True, False, True, False, False]),
        "penetration": np.array([0.003, 0.0, 0.001, nan, nan]),
        "profile_json": np.array(DEEPSIMHO_V1.to_json()),
    }
    m = physics_metrics(results)
    cap = free_fall_m(100, 0.002)  # 0.19796 m: the object falls freely for the whole run
    assert DEEPSIMHO_V1.sd_cap_m == pytest.approx(cap, rel=1e-12)
    assert (m["n"], m["failed"], m["excluded"]) == (4, 2, 1)
    assert m["SR_pct"] == pytest.approx(25.0)
    assert m["SD_cm"] == pytest.approx(100 * (0.002 + 0.05 + 2 * cap) / 4)
    assert m["CP_pct"] == pytest.approx(50.0) and m["PD_cm"] == pytest.approx(100 * (0.003 + 0.001) / 2)
    text = format_metrics(m)
    assert "2 rows diverged or invalid, counted unstable" in text and "1 rows with status error, excluded" in text
