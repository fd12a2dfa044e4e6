"""Differentiable geometry against known answers."""

import numpy as np
import pytest
import torch
import trimesh

from trainer.geometry import (
    SDFGrid,
    closest_point_on_triangles,
    matrix_to_rot6d,
    points_to_mesh_signed_distance,
    random_rotations,
    rot6d_to_matrix,
    vertex_faces,
)


def test_rot6d_round_trip_and_orthonormality():
    r = random_rotations(50, torch.Generator().manual_seed(0), torch.float64)
    torch.testing.assert_close(rot6d_to_matrix(matrix_to_rot6d(r)), r)
    m = rot6d_to_matrix(torch.randn(20, 6, dtype=torch.float64))
    torch.testing.assert_close(m.transpose(1, 2) @ m, torch.eye(3, dtype=torch.float64).expand(20, 3, 3))
    assert torch.allclose(torch.linalg.det(m), torch.ones(20, dtype=torch.float64))


def test_closest_point_on_a_triangle_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b, c = (torch.tensor(rng.normal(size=3)) for _ in range(3))
    p = torch.tensor(rng.normal(size=(500, 3)) * 2)
    q, bary = closest_point_on_triangles(p, a, b, c)
    # Brute force: dense barycentric samples of the triangle.
    s = np.linspace(0, 1, 301)
    u, v = np.meshgrid(s, s)
    keep = u + v <= 1
    pts = (1 - u[keep] - v[keep])[:, None] * a.numpy() + u[keep][:, None] * b.numpy() + v[keep][:, None] * c.numpy()
    brute = np.sqrt(((p.numpy()[:, None] - pts[None]) ** 2).sum(-1)).min(1)
    ours = torch.linalg.norm(p - q, dim=-1).numpy()
    assert np.all(ours <= brute + 1e-9)
    np.testing.assert_allclose(ours, brute, atol=2e-2)
    assert torch.all(bary >= -1e-9) and torch.allclose(bary.sum(-1), torch.ones(500, dtype=torch.float64))


def test_points_to_a_sphere_mesh_have_their_known_signed_distance():
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    verts = torch.tensor(s.vertices, dtype=torch.float64)[None]
    faces = torch.tensor(s.faces)
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    radii = rng.uniform(0.02, 0.09, 300)
    pts = torch.tensor(dirs * radii[:, None])[None]
    d = points_to_mesh_signed_distance(pts, verts, faces, vertex_faces(faces, len(s.vertices)))
    # The polyhedron sits at most ~0.2 mm inside the sphere of radius 5 cm at this subdivision.
    np.testing.assert_allclose(d[0].numpy(), radii - 0.05, atol=3e-4)


def test_signed_distance_is_differentiable_in_points_and_vertices():
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    verts = torch.tensor(s.vertices, dtype=torch.float64)[None].requires_grad_()
    faces = torch.tensor(s.faces)
    pts = torch.tensor([[[0.08, 0.01, 0.0], [0.0, 0.0, 0.03]]], dtype=torch.float64, requires_grad=True)
    d = points_to_mesh_signed_distance(pts, verts, faces, vertex_faces(faces, len(s.vertices)))
    d.sum().backward()
    # Moving the outside point outwards increases its distance; moving the hand mesh too.
    assert pts.grad[0, 0, 0] > 0.9 and torch.isfinite(verts.grad).all() and verts.grad.abs().sum() > 0


def test_the_distance_gradient_is_the_unit_vector_from_the_closest_point_of_the_whole_mesh():
    """Against answers known without the code: the gradient of a point's distance to a mesh in the point is
    the unit vector from its closest point on the mesh (libigl's exact search over every face), signed;
    moving the mesh by what moves the point moves the distance by the opposite amount (the vertices'
    gradients sum to minus the point's)."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    faces = torch.tensor(s.faces)
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(40, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts_np = dirs * rng.uniform(0.03, 0.08, 40)[:, None]
    import igl

    sq, _, closest = igl.point_mesh_squared_distance(pts_np, np.asarray(s.vertices), np.asarray(s.faces))
    dist = np.sqrt(sq)
    inside = np.linalg.norm(pts_np, axis=1) < np.linalg.norm(closest, axis=1)
    # the unit vector, times d / sqrt(d^2 + 1e-12): the distance is smoothed at 0 (3e-9 m at d = 0.2 mm)
    want = np.where(inside, -1.0, 1.0)[:, None] * (pts_np - closest) / np.sqrt(dist ** 2 + 1e-12)[:, None]
    for i in range(len(pts_np)):  # one point a call: the vertices' gradient is that point's alone
        verts = torch.tensor(s.vertices, dtype=torch.float64)[None].requires_grad_()
        pts = torch.tensor(pts_np[i][None, None], requires_grad=True)
        d = points_to_mesh_signed_distance(pts, verts, faces, vertex_faces(faces, len(s.vertices)))
        d.sum().backward()
        assert d.item() == pytest.approx((-1 if inside[i] else 1) * dist[i], abs=1e-8)
        np.testing.assert_allclose(pts.grad[0, 0].numpy(), want[i], atol=1e-6)
        np.testing.assert_allclose(verts.grad[0].sum(0).numpy(), -want[i], atol=1e-6)
        assert (verts.grad[0].abs().sum(1) > 0).sum() <= 3  # one face's corners carry it


def test_sdf_grid_matches_exact_signed_distance_and_grows_outside():
    import igl

    box = trimesh.creation.box(extents=[0.08, 0.05, 0.12])
    grid = SDFGrid.from_mesh(box.vertices, box.faces, resolution=48)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-0.08, 0.08, size=(2000, 3))
    exact, _, _, _ = igl.signed_distance(pts, box.vertices, box.faces.astype(np.int64),
                                         sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    ours = grid.query(torch.tensor(pts, dtype=torch.float32)).numpy()
    inside_grid = np.all((pts > grid.lo.numpy()) & (pts < grid.hi.numpy()), axis=1)
    assert np.abs(ours - exact)[inside_grid].max() < grid.spacing_m
    far = grid.query(torch.tensor([[1.0, 0.0, 0.0]]))
    assert far.item() == pytest.approx(1.0 - 0.04, abs=0.01)
    p = torch.tensor([[0.0, 0.0, 0.01]], requires_grad=True)
    grid.query(p).sum().backward()
    assert torch.isfinite(p.grad).all()
