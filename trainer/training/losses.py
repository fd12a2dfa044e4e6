"""Training losses of the base network (DeepSimHO Section 3.4), in metres.

- ``hand``: mean joint distance + mean vertex distance (L_h)
- ``corners``: mean distance of the 8 bounding-box corners under the predicted vs true pose (L_o1)
- ``sym_corners``: the same, minimised over the object's symmetry rotations (L_o2)
- ``rot``: the angle between the predicted and true object rotations, minimised over the object's
  symmetry rotations, in radians (not in the paper; logged, not trained on)
- ``ordinal``: ArtiBoost's ordinal depth loss between hand joints and object corners (L_d)
- ``uvd``: 2.5D keypoint supervision in the heatmap space, and ``heatmap``: cross-entropy of the
  heatmaps' marginals against Gaussians at the true keypoints (both make from-scratch training on a
  CPU budget feasible; the paper starts from a pretrained base network instead)
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def mean_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.norm(a - b, dim=-1).mean()


def posed_corners(corners: torch.Tensor, rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    """corners (B, 8, 3) canonical -> camera frame with rot (B, 3, 3), trans (B, 3)."""
    return corners @ rot.transpose(1, 2) + trans[:, None]


def corner_loss(corners, rot, trans, rot_gt, trans_gt) -> torch.Tensor:
    return mean_distance(posed_corners(corners, rot, trans), posed_corners(corners, rot_gt, trans_gt))


def symmetric_corner_error(corners, rot, trans, rot_gt, trans_gt, symmetries) -> torch.Tensor:
    """(B,) min over symmetries S of the mean corner distance between R c + t and R_gt S c + t_gt.

    ``symmetries`` (B, S, 3, 3), padded with identities for objects with fewer symmetries."""
    pred = posed_corners(corners, rot, trans)  # (B, 8, 3)
    gt = torch.einsum("bij,bsjk,bck->bsci", rot_gt, symmetries, corners) + trans_gt[:, None, None]
    return torch.linalg.norm(pred[:, None] - gt, dim=-1).mean(-1).min(dim=1).values


def symmetric_rotation_error(rot, rot_gt, symmetries) -> torch.Tensor:
    """(B,) min over symmetries S of the geodesic angle (radians) between R and R_gt S.

    ``symmetries`` (B, S, 3, 3), padded with identities."""
    target = torch.einsum("bij,bsjk->bsik", rot_gt, symmetries)
    cos = ((torch.einsum("bij,bsij->bs", rot, target) - 1) / 2).clamp(-1.0, 1.0)
    return torch.acos(cos).min(dim=1).values


def ordinal_depth_loss(hand_z, obj_z, hand_z_gt, obj_z_gt, scale: float = 100.0) -> torch.Tensor:
    """Penalise hand-joint / object-corner pairs whose depth order disagrees with the truth:
    mean softplus(-r (z_h - z_o) * scale) with r = sign(z_h_gt - z_o_gt) (scale: metres -> cm)."""
    r = torch.sign(hand_z_gt[:, :, None] - obj_z_gt[:, None, :])
    diff = hand_z[:, :, None] - obj_z[:, None, :]
    return F.softplus(-r * diff * scale).mean()


def uvd_loss(uvd, uvd_gt, image_size: float, depth_radius_m: float, root_depth=None, root_depth_gt=None):
    """L1 on (u, v, z) scaled to O(1), plus L1 on log root depth when given."""
    scale = uvd.new_tensor([image_size, image_size, depth_radius_m])
    loss = F.l1_loss(uvd / scale, uvd_gt / scale)
    if root_depth is not None:
        loss = loss + F.l1_loss(torch.log(root_depth), torch.log(root_depth_gt))
    return loss


def heatmap_loss(prob_uv, prob_z, uvd_gt, image_size: float, depth_radius_m: float, sigma_bins: float = 1.0):
    """Cross-entropy of the image-plane (B, K, H, W) and depth (B, K, D) marginals against Gaussian
    targets centred on the true (u, v) and z: a dense gradient where the integral (soft-argmax) loss
    alone gives a weak one, so the heatmaps form in tens rather than thousands of steps."""
    b, k, h, w = prob_uv.shape
    d = prob_z.shape[-1]
    cu = uvd_gt[..., 0] / image_size * w - 0.5
    cv = uvd_gt[..., 1] / image_size * h - 0.5
    cz = (uvd_gt[..., 2] / depth_radius_m + 1) / 2 * d - 0.5
    gx = torch.exp(-0.5 * ((torch.arange(w, dtype=prob_uv.dtype, device=prob_uv.device) - cu[..., None]) / sigma_bins) ** 2)
    gy = torch.exp(-0.5 * ((torch.arange(h, dtype=prob_uv.dtype, device=prob_uv.device) - cv[..., None]) / sigma_bins) ** 2)
    target = gy[..., :, None] * gx[..., None, :]
    target = target / target.sum((-1, -2), keepdim=True).clamp(min=1e-12)
    gz = torch.exp(-0.5 * ((torch.arange(d, dtype=prob_z.dtype, device=prob_z.device) - cz[..., None]) / sigma_bins) ** 2)
    gz = gz / gz.sum(-1, keepdim=True).clamp(min=1e-12)
    ce_uv = -(target * torch.log(prob_uv.clamp(min=1e-12))).sum((-1, -2)).mean()
    ce_z = -(gz * torch.log(prob_z.clamp(min=1e-12))).sum(-1).mean()
    return (ce_uv + ce_z) / np.log(h * w)


def accuracy_terms(out, b, table, image_size: int, depth_radius_m: float) -> dict[str, torch.Tensor]:
    """Every accuracy term of the base network's output ``out`` (``models.base.BaseOutput``) against the
    batch ``b`` (``batches.Batch``) whose objects are in ``table``: hand, o1, o2, ordinal, uvd, heatmap,
    and rot (logged only: detached)."""
    corners, sym = table.corners[b.obj_index], table.symmetries[b.obj_index]
    terms = {"hand": mean_distance(out.joints, b.joints) + mean_distance(out.mesh_joints, b.joints)}
    if b.verts is not None:
        terms["hand"] = terms["hand"] + mean_distance(out.verts, b.verts)
    terms["o1"] = corner_loss(corners, out.obj_rot, out.obj_trans, b.obj_rot, b.obj_trans)
    terms["o2"] = symmetric_corner_error(corners, out.obj_rot, out.obj_trans, b.obj_rot, b.obj_trans, sym).mean()
    # The rotation error in radians, which shows a rotation head that ignores the image (docs/training.md).
    terms["rot"] = symmetric_rotation_error(out.obj_rot.detach(), b.obj_rot, sym).mean()
    pc, gc = posed_corners(corners, out.obj_rot, out.obj_trans), posed_corners(corners, b.obj_rot, b.obj_trans)
    terms["ordinal"] = ordinal_depth_loss(out.joints[..., 2], pc[..., 2], b.joints[..., 2], gc[..., 2])
    terms["uvd"] = uvd_loss(out.uvd, b.uvd, image_size, depth_radius_m, out.root_depth_m, b.joints[:, 0, 2])
    terms["heatmap"] = heatmap_loss(out.prob_uv, out.prob_z, b.uvd, image_size, depth_radius_m)
    return terms


def accuracy_loss(terms: dict[str, torch.Tensor], t) -> torch.Tensor:
    """The weighted sum of :func:`accuracy_terms` with the ``[train]`` section's lambdas."""
    return (t.lambda_h * terms["hand"] + t.lambda_o1 * terms["o1"] + t.lambda_o2 * terms["o2"]
            + t.lambda_d * terms["ordinal"] + t.lambda_uvd * terms["uvd"] + t.lambda_heatmap * terms["heatmap"])
