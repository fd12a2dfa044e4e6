"""Refine hand-object configurations from tensors, in your own code: ``trainer.refine.refine``, the same
refinement that ``trainer refine`` runs on a PREDICTIONS file.

    python examples/refine_tensors.py [--grasps 8] [--budget 16] [--local-workers 2]

The configurations are grasps of the embedded synthetic generator with the object moved about 1 cm and
turned about 6 degrees, standing in for any estimator's output (hand vertices, joints, an object pose).
First DeepSim alone (``budget=0``: the default surrogate's gradient, no simulator: what the predicted
displacement did), then with the simulator (2 local MuJoCo workers: DeepSim's answer as the start of a
screened search of ``--budget`` simulations per sample, scored by the exact profile: what SR did).
Your MANO hand: ``hand=load_hand("mano", "models/mano")``; the default surrogate reads any hand with
MANO's 16 parts. Frames: the camera frame (gravity +y), metres.
"""

import argparse

import numpy as np
import torch

from trainer.data.synth import SynthGenerator
from trainer.hand import load_hand
from trainer.hand.lbs import axis_angle_to_matrix
from trainer.labels import LabelService
from trainer.refine import refine

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--grasps", type=int, default=8)
ap.add_argument("--budget", type=int, default=16)
ap.add_argument("--local-workers", type=int, default=2)
args = ap.parse_args()

hand = load_hand("procedural")
objects = ["061_foam_brick", "025_mug"]
scenes = [SynthGenerator(hand, objects, seed=0, image_size=64).scene(i) for i in range(args.grasps)]
verts = torch.tensor(np.stack([s.verts for s in scenes]), dtype=torch.float32)  # (N, V, 3)
joints = torch.tensor(np.stack([s.joints3d for s in scenes]), dtype=torch.float32)  # (N, 21, 3)
obj_index = torch.tensor([objects.index(s.obj.name) for s in scenes])  # (N,) into objects
g = torch.Generator().manual_seed(0)
obj_rot = axis_angle_to_matrix(0.1 * torch.randn(args.grasps, 3, generator=g)) @ torch.tensor(
    np.stack([s.obj_rot for s in scenes]), dtype=torch.float32)
obj_trans = torch.tensor(np.stack([s.obj_trans for s in scenes]), dtype=torch.float32) + 0.01 * torch.randn(
    args.grasps, 3, generator=g)

# DeepSim alone: no simulator anywhere
alone = refine(verts, obj_rot, obj_trans, objects, hand=hand, obj_index=obj_index, joints=joints, budget=0,
               moves="object+root")
s = alone.summary
print(f"DeepSim alone: predicted SD {s['predicted_SD_before_cm']:.2f} -> {s['predicted_SD_after_cm']:.2f} cm, "
      f"object moved {s['obj_moved_mm']:.1f} mm, hand {s['hand_moved_mm']:.1f} mm, "
      f"{s['descent_s_per_sample']:.3f} s per sample; SR not simulated")
assert alone.obj_trans.shape == obj_trans.shape and alone.obj_trans.dtype == obj_trans.dtype

# with the simulator: DeepSim's answer, then the screened search from it
with LabelService(local_workers=args.local_workers) as service:
    out = refine(verts, obj_rot, obj_trans, objects, hand=hand, obj_index=obj_index, joints=joints, labels=service,
                 budget=args.budget, moves="object+root", start="deepsim")
s = out.summary
print(f"with the simulator: SR {s['SR_before_pct']:.0f}% -> {s['SR_after_pct']:.0f}% ({s['gained']} gained, "
      f"{s['lost']} lost), {s['simulations_per_sample']:.0f} simulations per sample")
print("refined:", tuple(out.hand_verts.shape), tuple(out.obj_rot.shape), tuple(out.obj_trans.shape))
