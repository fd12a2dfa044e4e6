"""The near-field features as first written: one batched torch operation after another, in the camera
frame, every object point measured against the candidates. Kept as the reference that the fast paths of
:class:`trainer.deepsim.nearfield.NearFieldFeatures` (the compiled pass and the torch path) are tested
against (tests/test_nearfield_kernel.py) and timed against (benchmarks/screen_speed.py); the default
surrogate was fitted on these values. Not used by the trainer.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..geometry import vertex_faces
from .models import ObjectGeometry, object_sdf_at
from .nearfield import (CONTACT_BAND_M, DISTANCE_CLIP_M, DISTANCE_SCALE, FINE_DISTANCE_M, K_HAND, K_OBJ,
                        NEAR_CANDIDATES, POSITION_SCALE, NearFieldFeatures)


class ReferenceNearFieldFeatures(NearFieldFeatures):
    """:class:`~trainer.deepsim.nearfield.NearFieldFeatures`' layout and tables, computed as first written:
    the hand's normals from its padded face lists and every step in the camera frame. Only the
    computation differs from the class it extends; it never takes the compiled pass."""

    def __init__(self, objects: list[ObjectGeometry], hand_faces: torch.Tensor, n_hand_verts: int,
                 k_hand: int = K_HAND, k_obj: int = K_OBJ, hand_points=None):
        super().__init__(objects, hand_faces, n_hand_verts, k_hand, k_obj, hand_points)
        self.vert_faces = vertex_faces(hand_faces, n_hand_verts)  # (V, degree), -1 padded

    def to(self, device) -> "ReferenceNearFieldFeatures":
        super().to(device)
        self.vert_faces = self.vert_faces.to(device)
        return self

    def _hand_normals(self, hand_verts: torch.Tensor, ih: torch.Tensor) -> torch.Tensor:
        """(B, k, 3) area-weighted vertex normals of the hand vertices ``ih`` (B, k) alone: the faces
        around each, as geometry.vertex_normals sums them over the whole mesh."""
        vf = self.vert_faces.to(ih.device)[ih]  # (B, k, degree)
        tri = self.hand_faces.to(ih.device)[vf.clamp(min=0)]  # (B, k, degree, 3) vertex indices
        b = hand_verts.shape[0]
        corners = hand_verts.gather(1, tri.reshape(b, -1, 1).expand(-1, -1, 3)).reshape(*tri.shape, 3)
        fn = torch.cross(corners[..., 1, :] - corners[..., 0, :], corners[..., 2, :] - corners[..., 0, :], dim=-1)
        return F.normalize((fn * (vf >= 0)[..., None]).sum(2), dim=-1)

    def __call__(self, hand_verts, root, obj_rot, obj_trans, obj_index) -> torch.Tensor:
        if self.hand_points is not None:
            hand_verts = self.hand_points(hand_verts)
        b = hand_verts.shape[0]
        dev = hand_verts.device
        points, normals = self._object_samples(obj_index, hand_verts)  # (B, P, 3) each
        obj_posed = points @ obj_rot.transpose(1, 2) + obj_trans[:, None]
        obj_n = normals @ obj_rot.transpose(1, 2)
        # hand side: the object's signed distance at every vertex, the k nearest kept
        sd_h = object_sdf_at(hand_verts, obj_rot, obj_trans, obj_index, self.objects)  # (B, V)
        # the hand vertices nearest the object, nearest first: the first k_hand are the hand's points, the
        # first NEAR_CANDIDATES what the object side measures against (an object point near the hand is
        # near one of those)
        order = sd_h.detach().topk(min(max(self.k_hand, NEAR_CANDIDATES), hand_verts.shape[1]), dim=1,
                                   largest=False).indices
        ih = order[:, :self.k_hand]
        take = lambda x, i: x.gather(1, i[..., None].expand(-1, -1, x.shape[-1]))  # noqa: E731
        h_pos, h_d, h_n = take(hand_verts, ih), sd_h.gather(1, ih), self._hand_normals(hand_verts, ih)
        # object side: each surface point's distance to the nearest candidate, the k_obj nearest kept
        cand = take(hand_verts, order[:, :NEAR_CANDIDATES])
        with torch.no_grad():  # which candidate is nearest: |q|^2 - 2 q.c + |c|^2 by one batched product
            d2 = (cand ** 2).sum(-1)[:, None] - 2 * obj_posed @ cand.transpose(1, 2)
            nearest = d2.argmin(-1)  # (B, P)
        d_o = torch.linalg.norm(obj_posed - take(cand, nearest), dim=-1)  # (B, P), differentiable
        ko = min(self.k_obj, points.shape[1])
        io = d_o.detach().topk(ko, dim=1, largest=False).indices
        o_pos, o_d, o_n = take(obj_posed, io), d_o.gather(1, io), take(obj_n, io)

        def block(pos, d, n, flag):
            rel = (pos - obj_trans[:, None]) * POSITION_SCALE
            lin = d.clamp(-DISTANCE_CLIP_M, DISTANCE_CLIP_M)[..., None] * DISTANCE_SCALE
            fine = torch.tanh(d / FINE_DISTANCE_M)[..., None]
            return torch.cat([rel, lin, fine, n, torch.full_like(lin, flag)], -1)

        pts = torch.cat([block(h_pos, h_d, h_n, 1.0), block(o_pos, o_d, o_n, 0.0)], 1)  # (B, K, C)
        near = torch.sigmoid((CONTACT_BAND_M - sd_h) / 0.001).sum(1) / 100.0  # soft count within 5 mm
        inside = torch.sigmoid(-sd_h / 0.0005).sum(1) / 100.0  # soft count inside
        depth = F.relu(-sd_h).sum(1) * 10.0  # metres of penetration summed, scaled
        glob = torch.cat([(root - obj_trans) * POSITION_SCALE, near[:, None], inside[:, None], depth[:, None],
                          self.descriptors.to(hand_verts)[obj_index.to(dev).long()]], 1)
        return torch.cat([pts.reshape(b, -1), glob], 1)
