"""The embedded procedural hand: anatomy, mesh quality, skinning, joints, shapes, limits, physics.

Frame (see trainer/hand/procedural.py): metres, wrist joint at the origin, fingers along +x, palm
facing +y, thumb on +z.
"""

import time

import igl
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from helpers import CUBE_HALF_M, cube_object, job
from protocol import DEEPSIMHO_V1
from simworker.engine import Simulator
from simworker.hand import hand_parts, part_thickness_m
from trainer.hand import MANO_PARENTS, HandModel
from trainer.hand import procedural
from trainer.hand.procedural import DIGITS, SHAPE_NAMES, TIP_ORDER, procedural_hand, rest_joints_m

BY_NAME = {d.name: d for d in DIGITS}
FINGER_NAMES = ("index", "middle", "ring", "little")
WRIST_CREASE_X_M = 0.0  # the wrist joint sits under the distal wrist crease


# ----------------------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def built():
    """The hand, built from scratch once for this module, and how long that took."""
    procedural._build_arrays.cache_clear()
    t0 = time.perf_counter()
    hand = procedural_hand()
    return hand, time.perf_counter() - t0


@pytest.fixture(scope="module")
def hand(built):
    return built[0]


@pytest.fixture(scope="module")
def faces(hand):
    return hand.faces.numpy()


@pytest.fixture(scope="module")
def rest(hand):
    with torch.no_grad():
        return hand.rest().verts[0].double().numpy()


def volume_m3(v, f):
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def face_areas_m2(v, f):
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=-1)


def intersecting_face_pairs(v, f):
    """Pairs of faces sharing no vertex that intersect: KD-tree and bounding-box broad phase, then
    libigl's exact triangle-triangle test on every candidate."""
    tri = v[f]
    centre = tri.mean(axis=1)
    reach = np.linalg.norm(tri - centre[:, None], axis=2).max()
    pairs = cKDTree(centre).query_pairs(2 * reach, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    keep = np.all((lo[i] <= hi[j]) & (lo[j] <= hi[i]), axis=1)
    keep &= ~(f[i][:, :, None] == f[j][:, None, :]).any(axis=(1, 2))
    hits = []
    for a, b in zip(i[keep], j[keep]):
        p, q = tri[a], tri[b]
        if igl.tri_tri_intersection_test_3d(p[0:1], p[1:2], p[2:3], q[0:1], q[1:2], q[2:3])[0]:
            hits.append((a, b))
    return hits


def winding_numbers(v, f, points):
    return igl.fast_winding_number(np.asarray(v, float), f, np.asarray(points, float))


def digit_vertices(hand, name):
    return np.flatnonzero(np.isin(hand.parts.numpy(), BY_NAME[name].joints))


def pose_with(values: dict[tuple[int, int], float]) -> torch.Tensor:
    """(1, 48) axis-angle with the given (joint, component) entries."""
    pose = torch.zeros(1, 48)
    for (j, c), a in values.items():
        pose[0, 3 * j + c] = a
    return pose


def forward(hand, pose, betas=None):
    with torch.no_grad():
        return hand(pose, betas)


def test_intersection_helper_finds_overlaps_and_only_overlaps():
    a = trimesh.creation.icosphere(2)
    for offset, overlapping in ((1.5, True), (2.1, False)):
        b = a.copy()
        b.apply_translation([offset, 0.0, 0.0])
        both = trimesh.util.concatenate([a, b])
        assert bool(intersecting_face_pairs(np.asarray(both.vertices), np.asarray(both.faces))) == overlapping


# ----------------------------------------------------------------------------------------- the model and its arrays


def test_model_arrays_and_the_build_cache(built):
    hand, _ = built
    assert isinstance(hand, HandModel) and hand.name == "procedural" and hand.side == "right"
    n = hand.n_verts
    assert 700 <= n <= 1600
    assert hand.faces.shape[1] == 3 and hand.weights.shape == (n, 16)
    assert hand.shapedirs.shape == (n, 3, len(SHAPE_NAMES)) == (n, 3, 10) and hand.j_regressor.shape == (16, n)
    assert hand.parents == MANO_PARENTS and hand.posedirs is None
    assert hand.joint_limits.shape == (15, 3, 2) and hand.tip_vertices.shape == (5,)
    before = procedural._build_arrays.cache_info()
    again = procedural_hand()
    after = procedural._build_arrays.cache_info()
    assert (after.hits, after.misses) == (before.hits + 1, before.misses)  # cached: built once per process
    assert torch.equal(again.v_template, hand.v_template) and torch.equal(again.faces, hand.faces)
    again.v_template += 1.0  # models never share buffers with the cache
    assert not torch.equal(procedural_hand().v_template, again.v_template)


def test_only_the_right_hand_exists():
    with pytest.raises(ValueError, match="right"):
        procedural_hand("left")


# ----------------------------------------------------------------------------------------- the mesh


def test_mesh_is_one_closed_outward_genus_zero_surface(hand, faces, rest):
    assert igl.is_edge_manifold(faces)[0]
    # Every directed edge appears once and its reverse once: closed and consistently wound.
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    as_set = {tuple(e) for e in directed}
    assert len(as_set) == len(directed)
    assert all((b, a) in as_set for a, b in as_set)
    assert igl.euler_characteristic(faces) == 2  # a sphere: no handles
    n_components = np.unique(igl.vertex_components(faces)).size
    assert n_components == 1
    assert len(np.unique(faces)) == hand.n_verts  # no stray vertices
    assert volume_m3(rest, faces) > 3e-4  # outward and hand-sized: > 300 cm^3
    # No sliver triangles: the smallest angle of every face.
    assert np.degrees(igl.internal_angles(rest, faces)).min() > 10.0


def test_rest_mesh_does_not_intersect_itself(rest, faces):
    assert intersecting_face_pairs(rest, faces) == []


def test_adult_right_hand_dimensions(hand, rest):
    tips = rest[hand.tip_vertices.numpy()]
    middle_tip = tips[TIP_ORDER.index("middle")]
    assert 0.18 <= middle_tip[0] - WRIST_CREASE_X_M <= 0.19
    assert np.argmax(rest[:, 0]) == hand.tip_vertices[TIP_ORDER.index("middle")]  # the longest finger
    # Palm breadth across the distal palm (palm part only, the thumb left out).
    palm = rest[(hand.parts.numpy() == 0) & (np.abs(rest[:, 0] - 0.065) < 0.01)]
    assert 0.08 <= np.ptp(palm[:, 2]) <= 0.09
    assert 0.022 <= np.ptp(palm[:, 1]) <= 0.035  # palm thickness
    # A right hand in this frame: thumb on +z, little finger on -z, palm facing +y.
    assert tips[TIP_ORDER.index("thumb"), 2] > tips[TIP_ORDER.index("index"), 2] > tips[TIP_ORDER.index("middle"), 2]
    assert tips[TIP_ORDER.index("middle"), 2] > tips[TIP_ORDER.index("ring"), 2] > tips[TIP_ORDER.index("little"), 2]
    assert tips[TIP_ORDER.index("thumb"), 1] > 0.01  # the thumb stands in front of the palm


def test_digit_lengths_and_thicknesses_are_realistic(hand, rest):
    joints = hand.j_regressor.numpy() @ rest
    tips = dict(zip(TIP_ORDER, rest[hand.tip_vertices.numpy()]))
    # Free length of each digit: from the MCP joint (the thumb's too, joint 14) to the fingertip.
    length = {n: np.linalg.norm(tips[n] - joints[BY_NAME[n].joints[0]]) for n in FINGER_NAMES}
    length["thumb"] = np.linalg.norm(tips["thumb"] - joints[14])
    assert length["thumb"] < length["little"] < length["index"] < length["ring"] < length["middle"]
    assert 0.085 <= length["middle"] <= 0.10 and 0.05 <= length["thumb"] <= 0.07
    # Thickness: mean distance of a digit's middle-segment vertices from that segment's bone.
    radius = {}
    for name, d in BY_NAME.items():
        a, b = joints[d.joints[1]], joints[d.joints[2]]
        axis = (b - a) / np.linalg.norm(b - a)
        rel = rest[hand.parts.numpy() == d.joints[1]] - a
        radius[name] = np.linalg.norm(rel - (rel @ axis)[:, None] * axis, axis=1).mean()
    assert max(radius, key=radius.get) == "thumb"
    assert all(0.006 <= radius[n] <= 0.0095 for n in FINGER_NAMES), radius
    assert 2 * radius["thumb"] <= 0.025


def test_fingers_are_apart_at_rest(hand, rest):
    """Neighbouring fingers' middle and distal segments keep a gap."""
    parts = hand.parts.numpy()
    outer = {n: rest[np.isin(parts, BY_NAME[n].joints[1:])] for n in FINGER_NAMES}
    for a, b in (("index", "middle"), ("middle", "ring"), ("ring", "little")):
        gap = cKDTree(outer[a]).query(outer[b])[0].min()
        assert gap > 0.003, f"{a}-{b}: {gap * 1000:.1f} mm"


# ----------------------------------------------------------------------------------------- skinning weights


def _tree_distance(a, b):
    def chain(j):
        out = [j]
        while MANO_PARENTS[out[-1]] >= 0:
            out.append(MANO_PARENTS[out[-1]])
        return out

    ca, cb = chain(a), chain(b)
    common = next(j for j in ca if j in cb)
    return ca.index(common) + cb.index(common)


def test_skinning_weights_are_a_smooth_partition_of_unity(hand, faces):
    w = hand.weights.numpy()
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-6)
    parts = w.argmax(axis=1)
    # Mostly one's own segment, the rest on neighbouring segments of the kinematic tree: a bone
    # more than two joints away gets a few percent at most (near a web).
    assert np.median(w.max(axis=1)) > 0.9
    for j in range(16):
        far = [k for k in range(16) if _tree_distance(j, k) > 2]
        assert w[parts == j][:, far].max() < 0.03, j
    # Smooth: no seam jumps from one bone to another across an edge, and every joint has a blend
    # zone where its segment and its parent's share the vertices.
    edges = igl.edges(faces)
    assert np.abs(w[edges[:, 0]] - w[edges[:, 1]]).max() < 0.75
    for j in range(1, 16):
        assert ((w[:, j] > 0.15) & (w[:, MANO_PARENTS[j]] > 0.15)).sum() >= 5, j


def test_parts_are_sixteen_solid_blobs(hand, rest):
    topology = hand.topology()
    parts = hand_parts(topology)
    assert parts.labels == tuple(range(16))
    assert min(len(i) for i in parts.vert_index) >= 15
    thickness = part_thickness_m(parts, rest)
    assert thickness.min() > 0.003, thickness  # the simulator hulls each part: they need volume


def test_bending_one_joint_keeps_the_surface_whole(hand, faces, rest):
    """Each finger joint flexed to its limit: volume kept, no face collapsed."""
    v0, a0 = volume_m3(rest, faces), face_areas_m2(rest, faces)
    limits = hand.joint_limits.numpy()
    for d in DIGITS:
        for j in d.joints:
            comp = 1 if d.name == "thumb" else 2  # flexion component
            v = forward(hand, pose_with({(j, comp): float(limits[j - 1, comp, 1])})).verts[0].double().numpy()
            assert abs(volume_m3(v, faces) / v0 - 1) < 0.04, (d.name, j)
            assert (face_areas_m2(v, faces) / a0).min() > 0.02, (d.name, j)


# ----------------------------------------------------------------------------------------- joints


def test_joint_regressor_is_convex_and_gives_plausible_joints(hand, rest, faces):
    reg = hand.j_regressor.numpy()
    assert (reg >= 0).all()
    np.testing.assert_allclose(reg.sum(axis=1), 1.0, atol=1e-6)
    joints = reg @ rest
    np.testing.assert_allclose(joints, rest_joints_m(), atol=1e-4)
    assert np.linalg.norm(joints[0]) < 0.005  # wrist at the origin
    # MCP joints across the palm's distal edge: on an arc, middle most distal, little most proximal.
    mcp = {n: joints[BY_NAME[n].joints[0]] for n in FINGER_NAMES}
    palm = rest[hand.parts.numpy() == 0]
    for n, p in mcp.items():
        palm_end_x = palm[np.abs(palm[:, 2] - p[2]) < 0.005, 0].max()  # the palm's edge in line with the finger
        assert palm_end_x - 0.015 < p[0] < palm_end_x + 0.005, n
    assert mcp["middle"][0] == max(p[0] for p in mcp.values())
    assert mcp["little"][0] == min(p[0] for p in mcp.values())
    assert mcp["index"][2] > mcp["middle"][2] > mcp["ring"][2] > mcp["little"][2]
    for n in FINGER_NAMES:  # phalanges shorten towards the tip
        j1, j2, j3 = (joints[j] for j in BY_NAME[n].joints)
        assert np.linalg.norm(j2 - j1) > np.linalg.norm(j3 - j2) > 0.015
    cmc = joints[13]
    assert 0.005 < cmc[0] < 0.035 and cmc[2] > 0.005  # thumb base: near the wrist, radial side
    # Inside the flesh, not near the skin.
    assert winding_numbers(rest, faces, joints).min() > 0.99
    depth = -igl.signed_distance(joints, rest, faces)[0]
    assert depth.min() > 0.004, depth


def test_joints_follow_the_shape(hand):
    base = forward(hand, torch.zeros(1, 48)).joints16[0].numpy()
    betas = torch.zeros(1, 10)
    betas[0, 0] = 1.0  # overall size: every joint 3 % farther from the wrist
    bigger = forward(hand, torch.zeros(1, 48), betas).joints16[0].numpy()
    np.testing.assert_allclose(bigger, 1.03 * base, atol=1e-6)
    betas = torch.zeros(1, 10)
    betas[0, 4] = 1.0  # finger length: the middle finger's bones 3 % longer, its MCP joint stays
    longer = forward(hand, torch.zeros(1, 48), betas).joints16[0].numpy()
    j1, j2, j3 = BY_NAME["middle"].joints
    assert np.linalg.norm(longer[j1] - base[j1]) < 2e-4
    ratio = np.linalg.norm(longer[j3] - longer[j1]) / np.linalg.norm(base[j3] - base[j1])
    assert ratio == pytest.approx(1.03, abs=0.004)


def test_joints_stay_inside_and_bones_keep_their_length_when_posed(hand, faces):
    g = torch.Generator().manual_seed(1)
    pose = hand.random_pose(24, g)
    out = forward(hand, pose)
    rest_j = forward(hand, torch.zeros(1, 48)).joints16[0]
    bone = lambda j: torch.linalg.norm(j[..., 1:, :] - j[..., MANO_PARENTS[1:], :], dim=-1)  # noqa: E731
    torch.testing.assert_close(bone(out.joints16), bone(rest_j).expand(24, -1), atol=1e-6, rtol=0)
    for v, j in zip(out.verts.double().numpy(), out.joints16.double().numpy()):
        assert winding_numbers(v, faces, j).min() > 0.5


def test_fingertip_vertices_are_the_most_distal_of_their_digits(hand, rest):
    joints = hand.j_regressor.numpy() @ rest
    for k, name in enumerate(TIP_ORDER):
        own = digit_vertices(hand, name)
        base = joints[BY_NAME[name].joints[0]]
        farthest = own[np.argmax(np.linalg.norm(rest[own] - base, axis=1))]
        assert hand.tip_vertices[k] == farthest, name
    # The 21 keypoints end with these tips in OpenPose order (thumb 4, index 8, middle 12, ring 16, little 20).
    out = forward(hand, torch.zeros(1, 48))
    torch.testing.assert_close(out.joints[0, [4, 8, 12, 16, 20]], out.verts[0, hand.tip_vertices])


# ----------------------------------------------------------------------------------------- shape


def test_each_shape_parameter_changes_the_hand_by_a_few_percent(hand, rest):
    dirs = hand.shapedirs.numpy()
    size_m = np.ptp(rest, axis=0).max()
    for k in range(10):
        largest = np.linalg.norm(dirs[:, :, k], axis=1).max()
        assert 2e-4 < largest < 0.05 * size_m, k  # one unit moves some vertex by 0.2 mm .. 5 % of the hand
    betas = torch.zeros(1, 10)
    betas[0, 0] = 1.0
    tip = hand.tip_vertices[TIP_ORDER.index("middle")]
    grown = forward(hand, torch.zeros(1, 48), betas).verts[0, tip, 0].item()
    assert grown / rest[tip, 0] == pytest.approx(1.03, abs=1e-4)
    for k in (1, 2, 3):  # palm length, hand breadth, palm thickness act on the palm's own axis
        axis = (0, 2, 1)[k - 1]
        palm = rest[hand.parts.numpy() == 0]
        betas = torch.zeros(1, 10)
        betas[0, k] = 1.0
        shaped = forward(hand, torch.zeros(1, 48), betas).verts[0].numpy()[hand.parts.numpy() == 0]
        assert np.ptp(shaped[:, axis]) > np.ptp(palm[:, axis]) * 1.02, k


@pytest.mark.parametrize("k, beta", [(0, -2.0), (0, 2.0), (2, -2.0), (3, 2.0), (4, 2.0), (5, 2.0), (7, 2.0),
                                     (8, -2.0), (9, 2.0)])
def test_extreme_shapes_stay_closed_and_free_of_self_intersection(hand, faces, rest, k, beta):
    betas = torch.zeros(1, 10)
    betas[0, k] = beta
    v = forward(hand, torch.zeros(1, 48), betas).verts[0].double().numpy()
    assert volume_m3(v, faces) == pytest.approx(volume_m3(rest, faces), rel=0.25)
    assert face_areas_m2(v, faces).min() > 0.2 * face_areas_m2(rest, faces).min()
    assert intersecting_face_pairs(v, faces) == []


# ----------------------------------------------------------------------------------------- pose


def test_joint_limits_describe_a_hand(hand):
    lim = hand.joint_limits.numpy()
    assert (lim[..., 0] <= lim[..., 1]).all()
    deg = np.degrees(lim)
    for name in FINGER_NAMES:
        mcp, pip, dip = (deg[j - 1] for j in BY_NAME[name].joints)
        assert mcp[2, 1] == pytest.approx(90) and pip[2, 1] == pytest.approx(90) and dip[2, 1] == pytest.approx(70)
        for joint in (mcp, pip, dip):
            assert joint[2, 0] >= -10 and joint[2, 0] <= 0  # flexion towards the palm, little extension
            assert np.ptp(joint[0]) <= 6  # almost no twist
        assert np.ptp(mcp[1]) <= 30 and np.ptp(pip[1]) <= 4 and np.ptp(dip[1]) <= 4  # abduction at the MCP only
    thumb = deg[12:15]
    assert np.abs(thumb).max() <= 60
    assert (thumb[1:, 1:, 0] == 0).all() and (thumb[1:, 1:, 1] > 0).all()  # MCP and IP only flex


def test_random_poses_stay_whole(hand, faces, rest):
    g = torch.Generator().manual_seed(0)
    out = forward(hand, hand.random_pose(64, g))
    v0, a0 = volume_m3(rest, faces), face_areas_m2(rest, faces)
    for v in out.verts.double().numpy():
        assert abs(volume_m3(v, faces) / v0 - 1) < 0.15
        assert (face_areas_m2(v, faces) / a0).min() > 1e-3


def test_flexing_moves_the_tips_towards_the_palm(hand, rest):
    lim = hand.joint_limits
    tip_idx = hand.tip_vertices.numpy()
    palm_centre = rest[hand.parts.numpy() == 0].mean(axis=0) + [0.0, 0.02, 0.0]  # in front of the palm
    for fraction in (0.3, 1.0):
        pose = torch.zeros(1, 48)
        fingers = torch.zeros(15, 3)
        fingers[:12, 2] = lim[:12, 2, 1] * fraction  # the four fingers' flexion
        fingers[12:] = torch.clamp(lim[12:, :, 1], min=0) * fraction  # the thumb towards its upper limits
        pose[0, 3:] = fingers.reshape(45)
        tips = forward(hand, pose).verts[0, tip_idx].numpy()
        for k, name in enumerate(TIP_ORDER):
            assert tips[k, 1] > rest[tip_idx[k], 1] + 0.01, (name, fraction)  # towards the palm side
            before, after = (np.linalg.norm(p - palm_centre) for p in (rest[tip_idx[k]], tips[k]))
            assert after < before, (name, fraction)


def test_gradients_reach_pose_shape_and_translation(hand):
    g = torch.Generator().manual_seed(2)
    pose = hand.random_pose(3, g).requires_grad_(True)
    betas = (0.5 * torch.randn(3, 10, generator=g)).requires_grad_(True)
    trans = torch.randn(3, 3, generator=g).mul(0.1).requires_grad_(True)
    out = hand(pose, betas, trans)
    target = torch.randn(out.verts.shape, generator=g) * 0.1
    loss = (out.verts - target).pow(2).mean() + out.joints.pow(2).mean()
    loss.backward()
    for name, t in (("pose", pose), ("betas", betas), ("trans", trans)):
        assert torch.isfinite(t.grad).all(), name
        assert (t.grad.abs().sum(dim=0) > 0).all(), name  # every coordinate matters
    # The joints alone depend on every bone's rotation up the chains and on every shape parameter.
    pose.grad = betas.grad = None
    hand(pose, betas).joints.sum().backward()
    assert (betas.grad.abs().sum(dim=0) > 0).all()


# ----------------------------------------------------------------------------------------- physics


def test_the_simulator_accepts_the_hand(hand, rest):
    """The cube rests on the back of the hand (gravity is +y, the back faces -y), 1 mm deep: for the
    rest pose and for random finger poses the physics core takes the hand and finds the contact."""
    topology = hand.topology()
    sim = Simulator()
    sim.add_hand_topology(topology)
    cube = cube_object()
    sim.add_object(cube)
    centre = np.array([0.05, 0.0, -0.005])
    under = np.all(np.abs(rest[:, [0, 2]] - centre[[0, 2]]) < CUBE_HALF_M, axis=1)
    centre[1] = rest[under, 1].min() - CUBE_HALF_M + 0.001
    g = torch.Generator().manual_seed(4)
    poses = torch.cat([torch.zeros(1, 48), hand.random_pose(3, g, global_rot=False)])
    for k, v in enumerate(forward(hand, poses).verts.double().numpy()):
        r = sim.simulate(job(v, topology, cube, trans=centre, profile=DEEPSIMHO_V1, job_id=f"pose{k}"))
        assert r.status == "ok", (k, r.status, r.error)
        assert r.contact and np.isfinite(r.displacement_m)
