"""The base network's loss terms against answers known without the code."""

import numpy as np
import torch

from trainer.training.losses import symmetric_rotation_error


def rotation_z(deg: float) -> torch.Tensor:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float32)


def test_the_rotation_error_is_the_angle_to_the_nearest_equivalent_pose():
    syms = torch.stack([torch.eye(3), rotation_z(180.0)])[None]  # a 2-fold symmetry about z
    gt = torch.eye(3)[None]
    for deg, expected in ((30.0, 30.0), (170.0, 10.0), (180.0, 0.0), (0.0, 0.0)):
        err = symmetric_rotation_error(rotation_z(deg)[None], gt, syms)
        assert abs(np.degrees(err.item()) - expected) < 0.1
    # without the symmetry (padding: identities) 170 degrees is 170 degrees
    err = symmetric_rotation_error(rotation_z(170.0)[None], gt, torch.eye(3).expand(1, 2, 3, 3))
    assert abs(np.degrees(err.item()) - 170.0) < 0.1
