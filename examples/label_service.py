"""Stability labels for your own predictions, from another PyTorch training loop (the README's example).

    python examples/label_service.py

Grasps of the embedded synthetic generator stand in for a pose network's output: any (N, V, 3) hand
vertices and (N, 3, 3), (N, 3) object poses in the camera frame, in metres, as tensors or arrays, work
the same. Two local worker processes simulate them; `LabelService(connect=["tcp/<router>:7447"])` uses the
workers behind a router instead. It writes the labels to out/labels.npz, the RESULTS.npz format.
"""

import numpy as np
import torch

from trainer.data.synth import SynthGenerator
from trainer.hand import load_hand
from trainer.labels import LabelService

hand = load_hand("procedural")  # your MANO: load_hand("mano", "models/mano")
scenes = [SynthGenerator(hand, ["061_foam_brick"], seed=0, image_size=64).scene(i) for i in range(8)]
verts = torch.tensor(np.stack([s.verts for s in scenes]))  # (N, V, 3): what your network predicts
rot = torch.tensor(np.stack([s.obj_rot for s in scenes]))  # (N, 3, 3)
trans = torch.tensor(np.stack([s.obj_trans for s in scenes]))  # (N, 3)
obj = scenes[0].obj  # the object's mesh in its own frame: .verts (M, 3), .faces (K, 3)

with LabelService(local_workers=2) as service:  # or LabelService(connect=["tcp/<router>:7447"])
    labels = service.label(verts, hand.faces, hand.parts, obj.verts, obj.faces, rot, trans)  # blocks
    future = service.submit(verts, hand.faces, hand.parts, obj.verts, obj.faces, rot + 0.0, trans + 0.01)
    moved = future.result()  # submit() returns at once; the workers simulate meanwhile
print("stable:", labels.stable, "SD (cm):", np.round(100 * labels.displacement_m, 2))
print("moved 1 cm along each axis, stable:", moved.stable)
labels.save("out/labels.npz")  # what `simworker simulate` writes for the same configurations
