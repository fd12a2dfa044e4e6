"""PD's culling (bounding box, then the convex hull) gives the PD of every vertex, on random and
adversarial hands: vertices exactly on the box and on the hull, on the surface, just inside and just
outside it, inside the mug's thin wall and handle."""

import igl
import numpy as np
import pytest

from protocol import DEEPSIMHO_V1
from simworker.measure import penetration_depth_m
from simworker.objects import prepare_object


def pd_of_every_vertex(verts, rot, trans, obj) -> float:
    """PD without any culling: libigl's signed distance of every vertex."""
    p = (np.asarray(verts, np.float64) - trans) @ rot
    sd, _, _, _ = igl.signed_distance(p, obj.verts, obj.faces, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    return float(max(0.0, -sd.min()))


@pytest.fixture(scope="module")
def mug():
    from examples.make_example import mug_mesh
    from protocol import ObjectMesh

    m = mug_mesh()
    return prepare_object(ObjectMesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), "mug"),
                          DEEPSIMHO_V1)


def posed(points_obj, rng):
    """Points given in the object's frame, as a hand in the camera frame under a random pose."""
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot = q * np.sign(np.linalg.det(q))
    trans = rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.5]
    return points_obj @ rot.T + trans, rot, trans


def adversarial_points(obj, rng, n=400) -> np.ndarray:
    v, f = obj.verts, obj.faces
    lo, hi = obj.aabb_min_m, obj.aabb_max_m
    tri = v[f[rng.integers(len(f), size=n)]]
    w = rng.dirichlet(np.ones(3), size=n)
    surface = (w[:, :, None] * tri).sum(1)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    on_box = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(3, size=n)
    on_box[np.arange(n), axis] = np.where(rng.random(n) < 0.5, lo[axis], hi[axis])  # exactly on a box face
    hull_pts = v[rng.integers(len(v), size=n)]  # mesh vertices: on the surface, many on the hull
    return np.concatenate([
        surface, surface - 1e-7 * fn, surface + 1e-7 * fn,  # on, just inside and just outside the surface
        surface - 1e-3 * fn,  # 1 mm inside: within the mug's thin wall and handle
        edge_points(obj, rng, n // 4), hull_pts - 1e-4 * hull_pts / np.linalg.norm(hull_pts, axis=1, keepdims=True),
        on_box, hull_pts, np.array([lo, hi]),
    ])


def edge_points(obj, rng, n) -> np.ndarray:
    """Points inside whose closest surface point is on an edge: 0.5 mm in from an edge's midpoint, along
    its two faces' mean normal."""
    f = obj.faces
    fi = rng.integers(len(f), size=n)
    k = rng.integers(3, size=n)
    a, b = obj.verts[f[fi, k]], obj.verts[f[fi, (k + 1) % 3]]
    edges = {tuple(sorted(e)): [] for e in zip(f[fi, k], f[fi, (k + 1) % 3])}
    fn_all = np.cross(obj.verts[f[:, 1]] - obj.verts[f[:, 0]], obj.verts[f[:, 2]] - obj.verts[f[:, 0]])
    fn_all /= np.linalg.norm(fn_all, axis=1, keepdims=True)
    for j, tri in enumerate(f):
        for e in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            key = tuple(sorted(e))
            if key in edges:
                edges[key].append(fn_all[j])
    mean = np.array([np.mean(edges[tuple(sorted(e))], axis=0) for e in zip(f[fi, k], f[fi, (k + 1) % 3])])
    mean /= np.linalg.norm(mean, axis=1, keepdims=True)
    return (a + b) / 2 - 5e-4 * mean


def test_culling_gives_the_pd_of_every_vertex(mug, monkeypatch):
    import simworker.measure as measure

    fallbacks = []  # points whose sign the cached tree leaves to libigl (closest point on an edge, ...)
    real = igl.signed_distance

    def counted(q, *a, **k):
        fallbacks.append(len(q))
        return real(q, *a, **k)

    monkeypatch.setattr(measure.igl, "signed_distance", counted)
    rng = np.random.default_rng(0)
    lo, hi = mug.aabb_min_m, mug.aabb_max_m
    checked = inside = 0
    for trial in range(60):
        if trial % 3 == 0:  # random hands around and through the object
            pts = rng.uniform(lo - 0.02, hi + 0.02, (300, 3))
        elif trial % 3 == 1:  # adversarial points
            pts = adversarial_points(mug, rng)
        else:  # a hand far from the object: nothing in the box
            pts = rng.uniform(hi + 0.01, hi + 0.05, (300, 3))
        verts, rot, trans = posed(pts, rng)
        want = pd_of_every_vertex(verts, rot, trans, mug)
        fallbacks.pop()  # the reference's own call
        assert penetration_depth_m(verts, rot, trans, mug) == want  # the same float, not a close one
        checked += 1
        inside += want > 0
    assert checked == 60 and inside >= 30  # the random and adversarial trials do penetrate
    assert sum(fallbacks) < 60 * 30  # libigl's own call only for the few within rounding of its thresholds


@pytest.fixture(scope="module")
def wedge():
    """A 20-degree wedge: outside its sharp edges a face's own normal gives the wrong sign, only the
    edge's and the corners' pseudonormals the right one."""
    import trimesh

    from protocol import ObjectMesh

    w = 0.06 * np.tan(np.deg2rad(20.0) / 2)
    corners = np.array([[0, 0, 0], [0.06, w, 0], [0.06, -w, 0], [0, 0, 0.03], [0.06, w, 0.03], [0.06, -w, 0.03]])
    hull = trimesh.convex.convex_hull(corners - corners.mean(axis=0))
    # small faces (libigl's distance branch), each no more than 4 mm across
    m = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(hull.vertices, hull.faces, max_edge=0.004))
    return prepare_object(ObjectMesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), "wedge"),
                          DEEPSIMHO_V1)


@pytest.mark.parametrize("which", ["mug", "wedge"])
def test_the_pseudonormal_sign_is_libigls_point_by_point(which, request):
    """The sign taken from the cached pseudonormals equals igl.signed_distance's for every point it does
    not leave to libigl: points on faces, on edges, at corners, inside and outside, on small faces and on
    the large ones where libigl classifies by barycentric coordinates."""
    from simworker import measure

    obj = request.getfixturevalue(which)
    rng = np.random.default_rng(1)
    lo, hi = obj.aabb_min_m, obj.aabb_max_m
    q = np.concatenate([adversarial_points(obj, rng), rng.uniform(lo - 0.01, hi + 0.01, (3000, 3)),
                        obj.verts + rng.normal(scale=1e-3, size=obj.verts.shape)])  # corners' pseudonormals
    mug = obj
    s = measure._signing(mug)
    sqrd, face, c = s.tree.squared_distance(mug.verts, mug.faces, q)
    face = np.asarray(face).ravel()
    tri = mug.verts[mug.faces[face]]
    edge = np.stack([measure._segment_distance(c, tri[:, (k + 1) % 3], tri[:, (k + 2) % 3]) for k in range(3)], 1)
    n, ambiguous = s.pseudonormals(face, c, tri, edge)
    ours = np.where(np.einsum("ij,ij->i", q - c, n) >= 0, 1.0, -1.0)
    sd, _, _, _ = igl.signed_distance(q, mug.verts, mug.faces, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    theirs = np.where(sd >= 0, 1.0, -1.0)
    decided = ~ambiguous & (sqrd > 0)
    assert decided.sum() > 0.99 * len(q) - (sqrd == 0).sum()
    on_edge = decided & (edge.min(axis=1) < 1e-12)
    assert on_edge.sum() > 500  # edges' and corners' pseudonormals decide many
    if which == "mug":
        assert s.big[face].sum() > 100  # libigl's barycentric branch is exercised too
    else:  # here a face normal would get some of them wrong
        own = np.where(np.einsum("ij,ij->i", q - c, s.face_n[face]) >= 0, 1.0, -1.0)
        assert (own[decided] != theirs[decided]).sum() > 20
    assert np.array_equal(ours[decided], theirs[decided])


def test_the_hull_holds_the_mesh(mug):
    # every vertex of the object is inside its own hull (within the slack): nothing inside is culled
    from simworker.measure import HULL_SLACK_M

    assert (mug.verts @ mug.hull_normals.T + mug.hull_offsets_m <= HULL_SLACK_M).all()
    assert np.allclose(np.linalg.norm(mug.hull_normals, axis=1), 1.0)
