"""Does DeepSim's gradient point downhill in the simulator? A check of the critic alone, without the base
network: for a checkpoint's predictions on the test split, move each object by ``--step-mm`` along
-dSD_hat/dt (DeepSim's descent direction for the object translation), along +dSD_hat/dt, and along a
random direction, simulate all four configurations and compare the simulated SD; then the same for the
hand mesh (every vertex moved along -dSD_hat/dv, scaled so the largest move is ``--step-mm``).

    python benchmarks/deepsim_gradient.py --checkpoint out/bench/deepsim/checkpoint.pt [--step-mm 5]

If DeepSim's gradient describes the simulator, the descent step lowers the simulated SD more often and
by more than a random step of the same length, and the ascent step raises it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from trainer.evaluation import evaluate as ev  # noqa: E402
from trainer.training.factory import load_samples, load_trained, object_table  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402
from trainer.deepsim.fit import gradient_moves  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--step-mm", type=float, default=5.0)
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    trained = load_trained(Path(args.checkpoint))
    cfg, hand, deepsim = trained.cfg, trained.hand, trained.deepsim
    if deepsim is None:
        raise SystemExit(f"{args.checkpoint}: a run without DeepSim")
    samples = load_samples(cfg, cfg.data.test_split, cfg.data.max_test_samples)
    table = object_table(cfg, samples)
    pred = ev.predict(trained.net, samples, table, cfg.model.image_size)
    features = trained.features(table)
    t = lambda k: torch.tensor(pred[k], dtype=torch.float32)  # noqa: E731
    trans = t("obj_trans").requires_grad_(True)
    verts = t("hand_verts").requires_grad_(True)
    idx = torch.tensor([table.index[str(n)] for n in pred["obj_name"]])
    sd_hat = deepsim.predict_sd(features(verts, t("root"), t("obj_rot"), trans, idx))
    grad, grad_v = torch.autograd.grad(sd_hat.sum(), [trans, verts])
    grad_v = grad_v.double().numpy()
    unit_v = grad_v / np.linalg.norm(grad_v, axis=2).max(axis=1)[:, None, None].clip(min=1e-12)
    step = args.step_mm / 1000
    obj = gradient_moves(pred["obj_trans"], grad.double().numpy(), step, args.seed)  # shared with deepsim_learning.py
    moves = {"as predicted": {}, **{f"object {k}": {"obj_trans": v} for k, v in obj.items()},
             "hand descent": {"hand_verts": pred["hand_verts"] - step * unit_v},
             "hand ascent": {"hand_verts": pred["hand_verts"] + step * unit_v}}
    profile = get_profile(cfg.pool.profile)
    topology = hand.topology()
    sd = {}
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        pool.add_assets(topology, *table.assets())
        for name, d in moves.items():
            moved = dict(pred, **d)
            res = ev.simulate(pool, moved, topology, table, profile)
            sd[name] = np.array([r.displacement_m if r.status == "ok" else np.nan for r in res])
    base = sd["as predicted"]
    print(f"{len(base)} test predictions, step {args.step_mm:g} mm, DeepSim |dSD_hat/dt| median "
          f"{np.median(np.linalg.norm(grad.numpy(), axis=1)):.3f}")
    print(f"{'move':<18}{'SD mean (cm)':>14}{'SR (%)':>9}{'median dSD (mm)':>17}{'SD lower (%)':>14}")
    for name, v in sd.items():
        dsd = v - base
        print(f"{name:<18}{100 * np.nanmean(v):>14.2f}{100 * np.nanmean(v < profile.stable_threshold_m):>9.1f}"
              f"{1000 * np.nanmedian(dsd):>17.2f}{100 * np.nanmean(dsd < 0):>14.1f}")


if __name__ == "__main__":
    main()
