"""DeepSim's stability loss in a training loop of your own (the README's example).

    python examples/stability_loss.py [--steps 300]

The network here is the user's, not the project's: a small MLP that corrects a noisy object pose from
the hand's joints (a stand-in for any pose network whose output is hand vertices and an object pose).
It is trained on grasps of the embedded synthetic generator with an accuracy loss, and the stability
loss is added in three lines (marked ``# stability``): the shipped DeepSim surrogate's predicted
displacement of the object, differentiable in the predicted pose. Your MANO hand works with the same
surrogate (``hand=load_hand("mano", DIR)``: it reads any mesh with MANO's 16 parts through its own hand's
points found on that mesh); a surrogate fitted on your hand's own bank (``trainer bank --hand mano`` then
``trainer fit-surrogate``) is the same loss.

Frames: the camera frame (gravity +y), metres.
"""

import argparse

import numpy as np
import torch
from torch import nn

from trainer.data.synth import SynthGenerator
from trainer.deepsim import StabilityLoss, object_from_mesh  # stability
from trainer.hand import load_hand
from trainer.hand.lbs import axis_angle_to_matrix

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--steps", type=int, default=300)
ap.add_argument("--grasps", type=int, default=12)
ap.add_argument("--stability-weight", type=float, default=1.0)  # 0: the accuracy term alone
args = ap.parse_args()

hand = load_hand("procedural")  # your MANO: load_hand("mano", "models/mano")
scenes = [SynthGenerator(hand, ["061_foam_brick"], seed=0, image_size=64).scene(i) for i in range(args.grasps)]
verts = torch.tensor(np.stack([s.verts for s in scenes]), dtype=torch.float32)  # (N, V, 3) the hand
joints = torch.tensor(np.stack([s.joints3d for s in scenes]), dtype=torch.float32)  # (N, 21, 3)
gt_rot = torch.tensor(np.stack([s.obj_rot for s in scenes]), dtype=torch.float32)  # (N, 3, 3)
gt_trans = torch.tensor(np.stack([s.obj_trans for s in scenes]), dtype=torch.float32)  # (N, 3)
obj = scenes[0].obj  # the object's mesh in its own frame

g = torch.Generator().manual_seed(0)  # the inputs: the object moved ~1 cm and turned ~6 degrees
noisy_trans = gt_trans + 0.01 * torch.randn(gt_trans.shape, generator=g)
noisy_rot = axis_angle_to_matrix(0.1 * torch.randn(len(scenes), 3, generator=g)) @ gt_rot


class MyRefiner(nn.Module):
    """The user's network: joints relative to the noisy object -> a translation and a small turn."""

    def __init__(self):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(21 * 3 + 9, 128), nn.ReLU(), nn.Linear(128, 6))
        nn.init.zeros_(self.mlp[-1].weight), nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, joints, rot, trans):
        x = torch.cat([(joints - trans[:, None]).flatten(1) * 10, rot.flatten(1)], 1)
        d = self.mlp(x)
        return axis_angle_to_matrix(0.1 * d[:, 3:]) @ rot, trans + 0.01 * d[:, :3]


torch.manual_seed(0)  # the network's initial weights, so that runs compare
net = MyRefiner()
opt = torch.optim.Adam(net.parameters(), lr=1e-3)
stability = StabilityLoss("default", hand=hand, objects=[object_from_mesh(obj.verts, obj.faces)])  # stability

for step in range(args.steps + 1):
    rot, trans = net(joints, noisy_rot, noisy_trans)
    accuracy = (trans - gt_trans).norm(dim=-1).mean() + 0.01 * (rot - gt_rot).flatten(1).norm(dim=-1).mean()
    loss = accuracy + args.stability_weight * stability(verts, rot, trans)  # stability
    opt.zero_grad()
    loss.backward()
    opt.step()
    if step % 100 == 0:
        with torch.no_grad():
            sd = stability.sd(verts, rot, trans)
            p = stability.stable_probability(verts, rot, trans)
        print(f"step {step:4d}: object error {100 * (trans - gt_trans).norm(dim=-1).mean():.2f} cm, "
              f"DeepSim's SD {100 * sd.mean():.2f} cm, P(stable) {p.mean():.2f}")
