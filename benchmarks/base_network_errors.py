"""Where a base network is wrong, keypoint by keypoint, and whether its object rotation depends on the image.

    python benchmarks/base_network_errors.py --checkpoint out/bench/base/checkpoint.pt \
        [--data out/bench/synth] [--split train] [--num 300]

Prints, on the first ``--num`` samples of the split (crops without jitter, eval mode): the median 2D
distance in crop pixels of the hand joints and of the object centre, their median depth error relative
to the root, the root depth error; then the object rotation: the standard deviation of the predicted
rotation matrices' entries over the samples against the truth's, and per object the median rotation
error (minimised over its symmetries) of the predictions against that of one constant rotation, the
projection of the mean prediction onto SO(3). A rotation head that ignores the image has a small spread
and the constant's error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from trainer.training.batches import make_batch  # noqa: E402
from trainer.training.factory import load_samples, load_trained, object_table  # noqa: E402
from trainer.training.losses import symmetric_rotation_error  # noqa: E402
from trainer.models.base import N_HAND  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", default=None, help="data set directory (default: the checkpoint's)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--num", type=int, default=300)
    args = ap.parse_args()
    trained = load_trained(Path(args.checkpoint))
    cfg, net = trained.cfg, trained.net
    if args.data:
        cfg.data.root = args.data
    samples = load_samples(cfg, args.split, args.num)
    table = object_table(cfg, samples)
    net.eval()
    px, dz, droot, rot, rot_gt, idx = [], [], [], [], [], []
    with torch.no_grad():
        for start in range(0, len(samples), 32):
            b = make_batch(samples, list(range(start, min(start + 32, len(samples)))), table,
                           cfg.model.image_size, 0.0, None)
            o = net(b.images, b.K)
            px.append((o.uvd[..., :2] - b.uvd[..., :2]).norm(dim=-1))
            dz.append((o.uvd[..., 2] - b.uvd[..., 2]).abs())
            droot.append((o.root_depth_m - b.joints[:, 0, 2]).abs())
            rot.append(o.obj_rot)
            rot_gt.append(b.obj_rot)
            idx.append(b.obj_index)
    px, dz, droot = torch.cat(px), torch.cat(dz), torch.cat(droot)
    rot, rot_gt, idx = torch.cat(rot), torch.cat(rot_gt), torch.cat(idx)
    print(f"{len(samples)} {args.split} samples of {cfg.data.root}, median errors:")
    print(f"  hand joints {px[:, :N_HAND].median():.1f} px, depth {100 * dz[:, 1:N_HAND].median():.2f} cm; "
          f"object centre {px[:, N_HAND].median():.1f} px, depth {100 * dz[:, N_HAND].median():.2f} cm; "
          f"root depth {100 * droot.median():.2f} cm")
    print(f"object rotation: entries' standard deviation {rot.std(0).mean():.3f} (truth {rot_gt.std(0).mean():.3f})")
    u, _, vt = torch.linalg.svd(rot.mean(0))
    const = (u @ torch.diag(torch.tensor([1.0, 1.0, torch.linalg.det(u @ vt).item()])) @ vt).expand_as(rot)
    syms = table.symmetries[idx]
    err = np.degrees(symmetric_rotation_error(rot, rot_gt, syms).numpy())
    err_const = np.degrees(symmetric_rotation_error(const, rot_gt, syms).numpy())
    print(f"  {'object':<22} {'n':>4} {'symmetries':>10} {'median error (deg)':>19} {'one constant rotation':>22}")
    for i, name in enumerate(table.names):
        m = idx.numpy() == i
        if m.any():
            print(f"  {name:<22} {m.sum():>4} {len(table.models[i].symmetries):>10} {np.median(err[m]):>19.1f} "
                  f"{np.median(err_const[m]):>22.1f}")
    print(f"  {'all':<22} {len(err):>4} {'':>10} {np.median(err):>19.1f} {np.median(err_const):>22.1f}")


if __name__ == "__main__":
    main()
