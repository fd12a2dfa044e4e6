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
        on_box, hull_pts, np.array([lo, hi]),
    ])


def test_culling_gives_the_pd_of_every_vertex(mug):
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
        assert penetration_depth_m(verts, rot, trans, mug) == want  # the same float, not a close one
        checked += 1
        inside += want > 0
    assert checked == 60 and inside >= 30  # the random and adversarial trials do penetrate


def test_the_hull_holds_the_mesh(mug):
    # every vertex of the object is inside its own hull (within the slack): nothing inside is culled
    from simworker.measure import HULL_SLACK_M

    assert (mug.verts @ mug.hull_normals.T + mug.hull_offsets_m <= HULL_SLACK_M).all()
    assert np.allclose(np.linalg.norm(mug.hull_normals, axis=1), 1.0)
