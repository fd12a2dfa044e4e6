"""The object points' signed distance to the hand mesh (DeepSim's features, every training step): forward and
backward of ``trainer.geometry.points_to_mesh_signed_distance`` against the formulation it replaced, which
differentiated the closest point on every candidate face (the faces around each point's 4 nearest vertices)
where today the nearest face is chosen without autograd and only it is differentiated. Side by side in one run,
medians of interleaved repeats; the two must give the same values and gradients, bit for bit.

    python benchmarks/signed_distance.py [--rows 16] [--threads 2] [--repeats 12]

The inputs are DeepSim's: ``--rows`` synthetic grasps (the embedded generator, five YCB-like objects), each
object's 1,000 surface points posed in the camera frame, the procedural hand (1,102 vertices), distances
clipped where DeepSim clips them.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trainer.data.synth import SynthGenerator  # noqa: E402
from trainer.deepsim.models import DISTANCE_CLIP_M  # noqa: E402
from trainer.geometry import (closest_point_on_triangles, nearest_vertices, points_to_mesh_signed_distance,  # noqa: E402
                              vertex_faces, vertex_normals)
from trainer.hand import load_hand  # noqa: E402
from trainer.training.batches import ObjectTable  # noqa: E402

OBJECTS = ["061_foam_brick", "025_mug", "006_mustard_bottle", "003_cracker_box", "011_banana"]


def every_candidate_differentiated(points, verts, faces, vert_faces, k: int = 4, max_dist=None):
    """The baseline: the same distance with the closest point on all k * deg candidate faces in the graph."""
    b, p_n = points.shape[:2]
    with torch.no_grad():
        nearest_d, nearest = nearest_vertices(points, verts, k)
        near = nearest_d[..., 0] <= max_dist if max_dist is not None else torch.ones_like(nearest_d[..., 0], dtype=bool)
        bi, pi = torch.nonzero(near, as_tuple=True)
        cand = vert_faces[nearest[bi, pi]].flatten(1)
        valid = cand >= 0
        cand = cand.clamp(min=0)
    out = torch.full((b, p_n), float(max_dist) if max_dist is not None else float("inf"), dtype=points.dtype)
    tri = faces[cand]
    corners = verts[bi[:, None, None], tri]
    p = points[bi, pi][:, None, :]
    q, bary = closest_point_on_triangles(p, corners[..., 0, :], corners[..., 1, :], corners[..., 2, :])
    best = ((p - q) ** 2).sum(-1).masked_fill(~valid, float("inf")).argmin(dim=-1)
    rows = torch.arange(len(best))
    q_best, bary_best, tri_best = q[rows, best], bary[rows, best], tri[rows, best]
    with torch.no_grad():
        vn = vertex_normals(verts, faces)
        n = (vn[bi[:, None], tri_best] * bary_best[..., None]).sum(-2)
        sign = torch.where(((p[:, 0] - q_best) * n).sum(-1) < 0, -1.0, 1.0)
    dist = torch.sqrt(((p[:, 0] - q_best) ** 2).sum(-1) + 1e-12)
    return out.index_put((bi, pi), (sign * dist).to(out.dtype))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=12)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    hand = load_hand("procedural")
    table = ObjectTable(OBJECTS)
    gen = SynthGenerator(hand, OBJECTS, seed=0, image_size=64)
    scenes = [gen.scene(r) for r in range(args.rows)]
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    verts0 = t(np.stack([s.verts for s in scenes]))
    pts = torch.stack([table.geometry[table.index[s.obj.name]].points for s in scenes]).float()
    rot, trans = t(np.stack([s.obj_rot for s in scenes])), t(np.stack([s.obj_trans for s in scenes]))
    posed0 = pts @ rot.transpose(1, 2) + trans[:, None]
    faces = hand.faces
    vf = vertex_faces(faces, verts0.shape[1])
    max_dist = DISTANCE_CLIP_M + 0.01  # as deepsim_features asks
    arms = {"every candidate differentiated (baseline)": every_candidate_differentiated,
            "the nearest face alone (today)": points_to_mesh_signed_distance}
    ms = {name: [] for name in arms}
    got = {}
    for rep in range(args.repeats + 1):  # the first round warms up and is not timed
        for name, fn in arms.items():
            verts, posed = verts0.clone().requires_grad_(), posed0.clone().requires_grad_()
            t0 = time.perf_counter()
            d = fn(posed, verts, faces, vf, max_dist=max_dist)
            (d * torch.linspace(0.5, 1.5, d.numel()).reshape(d.shape)).sum().backward()
            if rep:
                ms[name].append(1000 * (time.perf_counter() - t0))
            got[name] = (d.detach(), posed.grad, verts.grad)
    (a, b) = got.values()
    same = all(torch.equal(x, y) for x, y in zip(a, b))
    near = float((a[0] < max_dist).float().mean())
    print(f"{args.rows} grasps x {pts.shape[1]} object points ({near:.0%} within {max_dist * 100:.0f} cm of the hand), "
          f"{verts0.shape[1]}-vertex hand, {args.threads} threads, {args.repeats} interleaved repeats")
    med = {name: statistics.median(v) for name, v in ms.items()}
    for name, m in med.items():
        print(f"  {name:44s} {m:8.1f} ms forward + backward (median)")
    base, today = med.values()
    print(f"  ratio baseline / today: {base / today:.2f}; same values and gradients bit for bit: {same}")
    return {"ms": med, "ratio": base / today, "bit_identical": same}


if __name__ == "__main__":
    main()
