"""Linear blend skinning with shape and pose blend shapes, as in MANO; batched torch, differentiable.

Units: metres. Frames: the hand model's own frame (MANO's), then a global rotation about the root
joint and a translation ``trans``: x = R_root (x_rest - J_root) + J_root + ... + trans, exactly as
manopth/smplx do, so that MANO parameters from DexYCB and HO3D reproduce their meshes.
"""

from __future__ import annotations

import torch


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation matrices (Rodrigues), differentiable at 0."""
    angle = torch.linalg.norm(aa, dim=-1, keepdim=True)
    # sin(t)/t and (1-cos t)/t^2 with their Taylor series near 0 so gradients stay finite.
    small = angle < 1e-6
    t2 = angle * angle
    safe = torch.where(small, torch.ones_like(angle), angle)
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(safe)) / (safe * safe))
    x, y, z = aa.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*aa.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def forward_kinematics(rot: torch.Tensor, joints: torch.Tensor, parents: list[int]):
    """rot (B, J, 3, 3) local rotations, joints (B, J, 3) rest joint positions.

    Returns the posed joint positions (B, J, 3) and the skinning transforms (B, J, 4, 4) that map a
    rest-pose point to its posed position for each joint."""
    b, j = joints.shape[:2]
    rel = joints.clone()
    rel[:, 1:] = joints[:, 1:] - joints[:, parents[1:]]
    local = torch.zeros(b, j, 4, 4, dtype=rot.dtype, device=rot.device)
    local[..., :3, :3] = rot
    local[..., :3, 3] = rel
    local[..., 3, 3] = 1.0
    chain = [local[:, 0]]
    for i in range(1, j):
        chain.append(chain[parents[i]] @ local[:, i])
    world = torch.stack(chain, dim=1)
    posed_joints = world[..., :3, 3]
    # Skinning transform: world @ [I, -J_rest]: subtract the rest joint position first.
    corr = torch.einsum("bjik,bjk->bji", world[..., :3, :3], joints)
    skin = world.clone()
    skin[..., :3, 3] = world[..., :3, 3] - corr
    return posed_joints, skin


def lbs(
    pose: torch.Tensor,  # (B, J, 3) axis-angle or (B, J, 3, 3) rotation per joint (joint 0: global rotation)
    betas: torch.Tensor,  # (B, S)
    v_template: torch.Tensor,  # (V, 3)
    shapedirs: torch.Tensor,  # (V, 3, S)
    posedirs: torch.Tensor | None,  # (V, 3, 9 (J-1)) or None
    j_regressor: torch.Tensor,  # (J, V)
    parents: list[int],
    weights: torch.Tensor,  # (V, J)
):
    """Posed vertices (B, V, 3) and joints (B, J, 3), in the model frame (no translation)."""
    v_shaped = v_template + torch.einsum("vcs,bs->bvc", shapedirs, betas)
    joints = torch.einsum("jv,bvc->bjc", j_regressor, v_shaped)
    rot = pose if pose.dim() == 4 else axis_angle_to_matrix(pose)
    v_posed = v_shaped
    if posedirs is not None:
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        feat = (rot[:, 1:] - eye).reshape(rot.shape[0], -1)
        v_posed = v_shaped + torch.einsum("vcp,bp->bvc", posedirs, feat)
    posed_joints, skin = forward_kinematics(rot, joints, parents)
    # the blended transforms' top three rows, (B, V, 3, 4), by one batched product (the (B, V, 4, 4) of an
    # einsum over the whole transforms was most of a forward's time at thousands of poses)
    b, n_j = skin.shape[:2]
    t = torch.matmul(weights.to(skin.dtype), skin[..., :3, :].reshape(b, n_j, 12)).reshape(b, -1, 3, 4)
    verts = (t[..., :3] * v_posed[:, :, None, :]).sum(-1) + t[..., 3]
    return verts, posed_joints
