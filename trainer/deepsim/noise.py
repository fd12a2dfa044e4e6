"""The refinement benchmark's input noise (:class:`Noise`): hand global rotation, finger angles, hand root
offset, object rotation and translation; :func:`calibrate` scales it to a target MJE and SMCE without
simulation; :func:`errors_cm` measures those two."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..training.batches import ObjectTable
from ..hand.lbs import axis_angle_to_matrix
from ..training.losses import symmetric_corner_error
from ..labels.configs import Config

# ------------------------------------------------------------------------------------------ noise


@dataclass(frozen=True)
class Noise:
    """Standard deviations of the perturbation: per axis of a rotation vector (rad) or a translation (m).
    The global hand rotation turns the hand about its root joint; finger noise is added to every other
    joint's axis-angle; the root offset moves the hand relative to the object; the object turns about
    its canonical origin and moves."""

    hand_rot_rad: float = 0.06
    finger_rad: float = 0.12
    root_m: float = 0.006
    obj_rot_rad: float = 0.07
    obj_trans_m: float = 0.006

    def scaled(self, hand: float, obj: float) -> "Noise":
        """The hand's terms times ``hand``, the object's and the root offset's times ``obj``."""
        return Noise(self.hand_rot_rad * hand, self.finger_rad * hand, self.root_m * obj, self.obj_rot_rad * obj,
                     self.obj_trans_m * obj)

    def apply(self, c: Config, gen: torch.Generator) -> Config:
        b = len(c)
        n = lambda *shape: torch.randn(*shape, generator=gen)  # noqa: E731
        joints = axis_angle_to_matrix(torch.cat([n(b, 1, 3) * self.hand_rot_rad, n(b, 15, 3) * self.finger_rad], 1))
        rot = torch.cat([joints[:, :1] @ c.rot[:, :1], c.rot[:, 1:] @ joints[:, 1:]], 1)
        return Config(rot, c.betas, c.trans + n(b, 3) * self.root_m,
                      axis_angle_to_matrix(n(b, 3) * self.obj_rot_rad) @ c.obj_rot, c.obj_trans + n(b, 3) * self.obj_trans_m,
                      c.obj_index)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# The refinement benchmarks' noise, as :func:`calibrate` found it on their 348 held-out ground-truth-stable
# grasps (benchmarks/refine_budget.py, out/refine_budget/noise.json): the errors of the paper's DexYCB base
# network, MJE 1.12 cm and SMCE 1.70 cm. What the demo perturbs the ground truth with, standing in for an
# estimator at the paper's error level.
PAPER_LEVEL = Noise(hand_rot_rad=0.06402, finger_rad=0.12803, root_m=0.008520, obj_rot_rad=0.09940, obj_trans_m=0.008520)

def errors_cm(hand, table: ObjectTable, pred: Config, gt: Config) -> tuple[float, float]:
    """(MJE, SMCE) in cm of ``pred`` against ``gt`` (MJE: joints after aligning the roots; SMCE: the
    bounding-box corners minimised over the object's symmetries)."""
    with torch.no_grad():
        j = hand(pred.rot, pred.betas, pred.trans).joints
        g = hand(gt.rot, gt.betas, gt.trans).joints
        mje = ((j - j[:, :1]) - (g - g[:, :1])).norm(dim=-1).mean()
        smce = symmetric_corner_error(table.corners[gt.obj_index], pred.obj_rot, pred.obj_trans, gt.obj_rot,
                                      gt.obj_trans, table.symmetries[gt.obj_index]).mean()
    return 100 * float(mje), 100 * float(smce)


def calibrate(base: Noise, hand, table: ObjectTable, gt: Config, mje_cm: float, smce_cm: float,
              seed: int) -> tuple[Noise, dict]:
    """``base`` scaled (its hand terms, and its object terms) so that the noisy ``gt`` has the target
    MJE and SMCE, by bisection on each scale with the noise of ``seed`` (no simulation involved)."""
    def measure(k_h, k_o):
        return errors_cm(hand, table, base.scaled(k_h, k_o).apply(gt, torch.Generator().manual_seed(seed)), gt)

    def solve(which, target):
        lo, hi = 0.0, 1.0
        while measure(*((hi, 1.0) if which == 0 else (1.0, hi)))[which] < target:
            hi *= 2
        for _ in range(40):
            mid = (lo + hi) / 2
            if measure(*((mid, 1.0) if which == 0 else (1.0, mid)))[which] < target:
                lo = mid
            else:
                hi = mid
        return (lo + hi) / 2

    k_h, k_o = solve(0, mje_cm), solve(1, smce_cm)
    mje, smce = measure(k_h, k_o)
    return base.scaled(k_h, k_o), {"hand_scale": k_h, "object_scale": k_o, "MJE_cm": mje, "SMCE_cm": smce}
