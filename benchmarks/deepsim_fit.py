"""How well can DeepSim imitate the simulator on noisy grasps, given the labels? Fits each DeepSim variant
offline on the labelled configurations of the refinement benchmark's warm-up (the noisy inputs, their
perturbed copies and the ground truth of ``--steps`` batches, read from the benchmark's label cache: no
simulation) for several epochs and learning rates, and prints its AE on the held-out noisy inputs after
each epoch, beside the AE of one constant prediction (the median SD) and the training error.

    python benchmarks/deepsim_fit.py --out out/refine [--steps 400] [--batch-size 32] [--epochs 8]
        [--lr 1e-4 1e-3] [--variants mlp_s] [--groups all|noisy]

Run benchmarks/refine_gain.py first (same --out, --steps and --batch-size): every label must be in its cache.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import STATUS_OK, get_profile  # noqa: E402
from benchmarks import refinement as rf  # noqa: E402
from trainer.training.algorithm import perturb, step_generator  # noqa: E402
from trainer.data.synth import DEFAULT_OBJECTS  # noqa: E402
from trainer.labels.cache import CachedLabeller, LabelCache  # noqa: E402
from trainer.deepsim.models import SD_CLAMP_M, SimTargets, feature_dim, make_deepsim  # noqa: E402


class CacheOnly:
    """A pool that is never asked: every label must come from the cache."""

    def add_assets(self, *assets):
        return []

    def submit_many(self, jobs):
        if jobs:
            raise SystemExit(f"{len(jobs)} labels are not in the cache: run benchmarks/refine_gain.py first")
        return []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="out/refine")
    ap.add_argument("--train-num", type=int, default=1500)
    ap.add_argument("--test-num", type=int, default=600)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--lr", type=float, nargs="+", default=[1e-4, 1e-3])
    ap.add_argument("--variants", nargs="+", default=["mlp_s"])
    ap.add_argument("--groups", choices=("all", "noisy"), default="all")
    ap.add_argument("--train-profile", default="deepsimho-v1-fast")
    args = ap.parse_args()
    out = Path(args.out)
    labels = CachedLabeller(CacheOnly(), LabelCache(out / "labels.sqlite"))
    profile = get_profile(args.train_profile)
    setup = rf.prepare(out, labels, args.train_num, args.test_num, 0, DEFAULT_OBJECTS, profile,
                       get_profile("deepsimho-v1"), print)
    rc = rf.RefineConfig(batch_size=args.batch_size)
    r = rf.build_refine_run(rc, setup.hand, setup.table, setup.train, setup.noise, labels, profile)
    t0 = time.perf_counter()
    feats, targets, group = [], [], []
    for step in range(args.steps):  # the warm-up's batches, as refine.warm_up draws them
        idx, gt, noisy = rf.training_batch(r, step)
        prot, ptrans = perturb(noisy.obj_rot, noisy.obj_trans, rc.perturb_trans_std_m, rc.perturb_rot_deg,
                               step_generator(rc.seed, step, 13))
        perturbed = rf.Config(noisy.rot, noisy.betas, noisy.trans, prot, ptrans, noisy.obj_index)
        for g, c in enumerate((noisy, perturbed, gt)):
            if args.groups == "noisy" and g:
                continue
            res = rf.simulate_configs(labels, c, setup.table.assets(), setup.hand.topology(), profile, "fit",
                                      hand=setup.hand)
            ok = torch.tensor([x.status == STATUS_OK for x in res])
            with torch.no_grad():
                verts, root, _ = rf.posed(r, c)
                f = r.features(verts, root, c.obj_rot, c.obj_trans, c.obj_index)[ok]
            feats.append(f)
            targets.append(SimTargets.from_results([x for x, k in zip(res, ok) if k], c.obj_rot[ok].numpy(),
                                                   c.obj_trans[ok].numpy()))
            group += [g] * int(ok.sum())
    feats = torch.cat(feats)
    tg = SimTargets(*(torch.cat([getattr(t, k) for t in targets]) for k in
                      ("displacement_m", "delta_trans_m", "delta_rot", "traj_residual_m")))
    print(f"{len(feats)} labelled configurations ({args.groups}) in {time.perf_counter() - t0:.0f} s")

    res = rf.simulate_configs(labels, setup.noisy_test, setup.table.assets(), setup.hand.topology(), profile, "ae",
                              hand=setup.hand)
    sd = torch.tensor([x.displacement_m for x in res]).clamp(max=SD_CLAMP_M)
    with torch.no_grad():
        verts, root, _ = rf.posed(r, setup.noisy_test)
        test_f = r.features(verts, root, setup.noisy_test.obj_rot, setup.noisy_test.obj_trans,
                            setup.noisy_test.obj_index)
    const = 1e3 * float((sd - sd.median()).abs().mean())
    print(f"held-out noisy inputs: {len(sd)}; AE of one constant prediction (the median): {const:.2f} mm")
    g = torch.Generator().manual_seed(0)
    for variant in args.variants:
        for lr in args.lr:
            torch.manual_seed(0)
            net = make_deepsim(variant, feature_dim(setup.hand.n_verts, len(setup.table.geometry[0].points)))
            opt = torch.optim.Adam(net.parameters(), lr=lr, fused=True)
            t0 = time.perf_counter()
            for epoch in range(args.epochs):
                perm = torch.randperm(len(feats), generator=g)
                for k in range(0, len(perm), 256):
                    i = perm[k:k + 256]
                    loss = net.loss(feats[i], SimTargets(*(getattr(tg, n)[i] for n in (
                        "displacement_m", "delta_trans_m", "delta_rot", "traj_residual_m"))))
                    opt.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
                    opt.step()
                with torch.no_grad():
                    ae = 1e3 * float((net.predict_sd(test_f) - sd).abs().mean())
                    sub = torch.arange(0, len(feats), max(1, len(feats) // 4000))
                    train_ae = 1e3 * float((net.predict_sd(feats[sub]) - tg.displacement_m[sub].clamp(max=SD_CLAMP_M))
                                           .abs().mean())
                print(f"{variant} lr {lr:g} epoch {epoch + 1}: held-out AE {ae:.2f} mm, training AE {train_ae:.2f} mm "
                      f"({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
