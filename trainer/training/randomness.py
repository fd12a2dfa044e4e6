"""Randomness that resumes exactly: generators drawn from (seed, step, stream) alone, and the reference's
perturbation of an object's pose (the label group DeepSim learns free falls from)."""

from __future__ import annotations

import numpy as np
import torch

from ..geometry import random_rotations


def perturb(rot: torch.Tensor, trans: torch.Tensor, std_m: float, max_deg: float, gen: torch.Generator):
    """Object translation + N(0, std) per axis and a random rotation about the object's origin
    (uniform over SO(3) for max_deg >= 180, else up to max_deg about a random axis)."""
    b = rot.shape[0]
    noise = torch.randn(b, 3, generator=gen) * std_m  # drawn on the CPU: the same on every device
    if max_deg >= 180:
        r = random_rotations(b, gen)
    else:
        from ..hand.lbs import axis_angle_to_matrix

        axis = torch.nn.functional.normalize(torch.randn(b, 3, generator=gen), dim=1)
        r = axis_angle_to_matrix(axis * torch.rand(b, 1, generator=gen) * np.deg2rad(max_deg))
    return r.to(rot) @ rot, trans + noise.to(trans)


def step_generator(seed: int, step: int, stream: int) -> torch.Generator:
    """A torch generator drawn from (seed, step, stream) alone: what makes resume exact."""
    return torch.Generator().manual_seed(int(np.random.default_rng([seed, step, stream]).integers(2**62)))
