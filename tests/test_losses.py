"""The base network's object targets against answers known without the code."""

import numpy as np
import torch

from trainer.geometry import random_rotations
from trainer.losses import canonical_symmetry, corner_uvd_targets, symmetric_rotation_error
from trainer.objects import load_object


def rotation_z(deg: float) -> torch.Tensor:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)


def test_symmetry_equivalent_poses_get_the_same_canonical_pose():
    box = load_object("004_sugar_box")  # a box: 4 symmetry rotations, the identity among them
    syms = torch.tensor(np.asarray(box.symmetries), dtype=torch.float32)
    assert len(syms) == 4
    r = random_rotations(20, torch.Generator().manual_seed(0), torch.float32)
    canon = canonical_symmetry(r, syms.expand(20, -1, -1, -1))
    for s in syms:  # the image of R S is the image of R: the canonical pose must not change
        torch.testing.assert_close(canonical_symmetry(r @ s, syms.expand(20, -1, -1, -1)), canon)
    # it is one of the equivalent poses, the one with the largest trace
    poses = torch.einsum("bij,sjk->bsik", r, syms)
    traces = poses.diagonal(dim1=-2, dim2=-1).sum(-1)
    torch.testing.assert_close(canon.diagonal(dim1=-2, dim2=-1).sum(-1), traces.max(1).values)


def test_corner_targets_project_a_known_corner_to_its_known_pixel():
    # one corner at (0.1, -0.05, 0.5) in the camera frame: with f = 100 px and centre (32, 32) it is at
    # u = 32 + 100 * 0.1 / 0.5 = 52, v = 32 - 100 * 0.05 / 0.5 = 22; the root at 0.45 m depth gives z = 0.05
    corners = torch.zeros(1, 8, 3)
    corners[0, 0] = torch.tensor([0.1, -0.05, 0.0])
    K = torch.tensor([[[100.0, 0.0, 32.0], [0.0, 100.0, 32.0], [0.0, 0.0, 1.0]]])
    eye = torch.eye(3).expand(1, 1, 3, 3)
    uvd = corner_uvd_targets(corners, torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]]), eye, K,
                             torch.tensor([0.45]), 64, 0.15)
    torch.testing.assert_close(uvd[0, 0], torch.tensor([52.0, 22.0, 0.05]))
    torch.testing.assert_close(uvd[0, 1], torch.tensor([32.0, 32.0, 0.05]))  # the others at the object origin
    # out of the crop and of the heatmaps' depth range: clamped to them
    far = corner_uvd_targets(corners, torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]]), eye, K,
                             torch.tensor([0.2]), 40, 0.15)
    torch.testing.assert_close(far[0, 0], torch.tensor([40.0, 22.0, 0.15]))


def test_the_rotation_error_is_the_angle_to_the_nearest_equivalent_pose():
    syms = torch.stack([torch.eye(3), rotation_z(180.0)])[None]  # a 2-fold symmetry about z
    gt = torch.eye(3)[None]
    for deg, expected in ((30.0, 30.0), (170.0, 10.0), (180.0, 0.0)):
        err = symmetric_rotation_error(rotation_z(deg)[None], gt, syms)
        assert abs(np.degrees(err.item()) - expected) < 0.1
