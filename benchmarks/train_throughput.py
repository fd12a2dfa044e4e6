"""How fast the trainer trains on this machine's device, and whether the workers keep up: images per
second of the base stage, steps per second of the joint stage (Algorithm 1 with labels simulated by
``--local-workers`` local workers, no label cache), the waited-for-labels fraction and the worker cores
that would keep the trainer busy, for the ``synthetic-cpu`` configuration and a DexYCB-shaped one
(ResNet-34, 224 px crops, 256-channel plain deconvolutions, batch 128; on synthetic images).

    python benchmarks/train_throughput.py [--device auto] [--local-workers 2] [--base-steps 4]
        [--joint-steps 4] [--shapes synthetic-cpu dexycb] [--dexycb-batch 128] [--num-workers 0]
        [--amp] [--json FILE]

The first step of each stage is a warm-up (allocation, cuDNN's algorithm search) and is not timed; the
figures are medians over the timed steps. Prints one table; with ``--json`` also writes it.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import trainer  # noqa: E402,F401  (sets MUJOCO_GL before MuJoCo loads)
from protocol import get_profile  # noqa: E402
from trainer.training.algorithm import BASE, TrainState, algorithm_1, base_update  # noqa: E402
from trainer.training.config import load_config  # noqa: E402
from trainer.data.synth import generate  # noqa: E402
from trainer.training.device import device_name  # noqa: E402
from trainer.training.factory import attach_labels, build_run  # noqa: E402
from trainer.hand import load_hand  # noqa: E402
from trainer.labels.pool import PoolOptions, SimPool  # noqa: E402

SHAPES = {
    "synthetic-cpu": [],
    "dexycb": ["model.backbone=resnet34", "model.image_size=224", "model.deconv_channels=256", "model.skips=false"],
}


def sync(run) -> None:
    import torch

    if run.device.type == "cuda":
        torch.cuda.synchronize(run.device)


def base_rate(run, steps: int) -> float:
    """Median seconds of one base-stage step (batch made, copied, forward, backward, Adam)."""
    state, times = TrainState(), []
    for step in range(steps + 1):
        t0 = time.perf_counter()
        base_update(run, state, run.batch(step), BASE)
        sync(run)
        if step:
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def joint_rate(run, pool, steps: int) -> dict:
    """Median seconds of one joint-stage step of Algorithm 1 and the run's feed figures."""
    run.labels = attach_labels(pool, run.topology, run.table, None)
    state, marks = TrainState(), []
    rows = []

    def on_row(row):
        sync(run)
        marks.append(time.perf_counter())
        rows.append(row)

    marks.append(time.perf_counter())
    algorithm_1(run, state, run.total_steps, on_row, checkpoint=lambda: None)
    # not timed: step 0 (labels requested, no update yet) and step 1 (the first update: allocation, cuDNN search)
    step_s = [b - a for a, b in zip(marks[2:], marks[3:])][: steps]
    feed = state.feed(len(pool.workers))
    return {"joint_step_s": statistics.median(step_s), "waited_fraction": state.waited_fraction, **feed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="out/bench/throughput-synth")
    ap.add_argument("--num", type=int, default=160, help="synthetic samples to make (if missing)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--amp", action="store_true", help="bf16 autocast of the base network (CUDA)")
    ap.add_argument("--local-workers", type=int, default=2)
    ap.add_argument("--base-steps", type=int, default=4, help="timed base-stage steps")
    ap.add_argument("--joint-steps", type=int, default=4, help="timed joint-stage steps")
    ap.add_argument("--shapes", nargs="+", default=list(SHAPES), choices=list(SHAPES))
    ap.add_argument("--dexycb-batch", type=int, default=128)
    ap.add_argument("--num-workers", type=int, default=0, help="data.num_workers (DataLoader processes)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = Path(args.data).parent / "throughput-runs"
    rows = {}
    with SimPool(PoolOptions(local_workers=args.local_workers)) as pool:
        generate(Path(args.data), args.num, 0, 224, pool, load_hand(), get_profile("deepsimho-v1"), log=lambda m: None)
        pool.wait_for_workers(args.local_workers, 120)
        for shape in args.shapes:
            batch = args.dexycb_batch if shape == "dexycb" else 16
            common = [f"data.root={args.data}", f"train.device={args.device}", f"train.amp={str(args.amp).lower()}",
                      f"data.num_workers={args.num_workers}", f"train.batch_size={batch}", "model.ik_steps=10",
                      "pool.label_cache=null", "train.checkpoint_every=0", "train.log_every=1000",
                      "train.stability_gate_ae_mm=0", *SHAPES[shape]]
            base = build_run(load_config("synthetic-cpu", common + [
                f"out_dir={out / shape / 'base'}", f"train.base_steps={args.base_steps + 1}", "train.warmup_steps=0",
                "train.joint_steps=0", "train.use_deepsim=false"]))
            step_s = base_rate(base, args.base_steps)
            joint = build_run(load_config("synthetic-cpu", common + [
                f"out_dir={out / shape / 'joint'}", "train.base_steps=0", "train.warmup_steps=0",
                f"train.joint_steps={args.joint_steps + 2}", "train.lookahead=1"]))
            j = joint_rate(joint, pool, args.joint_steps)
            base.close()
            joint.close()
            rows[shape] = {"device": str(base.device), "device_name": device_name(base.device), "batch": batch,
                           "images_per_s": batch / step_s, "base_step_s": step_s,
                           "joint_steps_per_s": 1 / j["joint_step_s"], **j}
            print(f"{shape}: {json.dumps(rows[shape])}", file=sys.stderr, flush=True)
    print(f"\n{'configuration':<16}{'device':>8}{'batch':>7}{'img/s base':>12}{'joint step/s':>14}{'waited':>9}"
          f"{'labels/s':>10}{'ms/label':>10}{'workers':>9}{'needed':>8}")
    for shape, r in rows.items():
        print(f"{shape:<16}{r['device']:>8}{r['batch']:>7}{r['images_per_s']:>12.1f}{r['joint_steps_per_s']:>14.3f}"
              f"{r['waited_fraction']:>9.1%}{r.get('labels_per_s', float('nan')):>10.1f}"
              f"{1e3 * r.get('worker_s_per_label', float('nan')):>10.1f}{r.get('workers', 0):>9}"
              f"{r.get('workers_needed', float('nan')):>8.1f}")
    print(f"device: {next(iter(rows.values()))['device_name']}; {args.local_workers} local workers")
    if args.json:
        Path(args.json).write_text(json.dumps({"local_workers": args.local_workers, "configurations": rows}, indent=1))


if __name__ == "__main__":
    main()
