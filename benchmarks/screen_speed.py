"""What the search's screen costs per candidate: the near-field features (the reference implementation the
default surrogate was fitted on, today's torch path, the compiled pass, the compiled pass given rigid moves as
a turn and a shift) and the surrogate's forward, side by side in one run, medians of interleaved repeats.

    python benchmarks/screen_speed.py [--rows 16] [--candidates 128] [--threads 2] [--repeats 12] [--json F]

The candidates are a search's: ``--rows`` synthetic grasps (the embedded generator, five YCB-like objects),
each with ``--candidates`` draws of the first round's spread (object 3 mm and 0.05 rad, the hand's root 3 mm
and 0.03 rad). Figures are milliseconds per 128 candidates (one sample's screen at 16 simulations), on
``--threads`` CPU threads (torch's and numba's).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import HandTopology  # noqa: E402
from trainer.training.batches import ObjectTable  # noqa: E402
from trainer.data.synth import SynthGenerator  # noqa: E402
from trainer.deepsim.nearfield_reference import ReferenceNearFieldFeatures  # noqa: E402
from trainer.deepsim.surrogates import load_surrogate  # noqa: E402
from trainer.hand import load_hand  # noqa: E402
from trainer.hand.lbs import axis_angle_to_matrix  # noqa: E402

OBJECTS = ["061_foam_brick", "025_mug", "006_mustard_bottle", "003_cracker_box", "011_banana"]


def candidates(rows: int, k: int, table, hand) -> dict:
    gen = SynthGenerator(hand, OBJECTS, seed=0, image_size=64)
    rng = np.random.default_rng(0)
    aa = lambda s: axis_angle_to_matrix(torch.tensor(s * rng.standard_normal((k, 3)), dtype=torch.float32)).numpy()  # noqa: E731
    base, row, h_turn, shift, pivot, obj_rot, obj_trans, obj = [], [], [], [], [], [], [], []
    for r in range(rows):
        sc = gen.scene(r)
        base.append(sc.verts)
        row.append(np.full(k, r))
        h_turn.append(aa(0.03))
        shift.append(sc.joints3d[0] + 0.003 * rng.standard_normal((k, 3)))
        pivot.append(np.repeat(sc.joints3d[None, 0], k, 0))
        obj_rot.append(aa(0.05) @ sc.obj_rot)
        obj_trans.append(sc.obj_trans + 0.003 * rng.standard_normal((k, 3)))
        obj.append(np.full(k, table.index[sc.obj.name]))
    c = {k_: np.concatenate(v) for k_, v in dict(row=row, h_turn=h_turn, shift=shift, pivot=pivot, obj_rot=obj_rot,
                                                   obj_trans=obj_trans, obj=obj).items()}
    base = np.stack(base)
    verts = np.einsum("kij,kvj->kvi", c["h_turn"], base[c["row"]] - c["pivot"][:, None]) + c["shift"][:, None]
    off = c["shift"] - np.einsum("kij,kj->ki", c["h_turn"], c["pivot"])
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    return dict(verts=t(verts), root=t(c["shift"]), obj_rot=t(c["obj_rot"]), obj_trans=t(c["obj_trans"]),
                obj_index=torch.as_tensor(c["obj"]), base=t(base), row=torch.as_tensor(c["row"]), h_turn=t(c["h_turn"]),
                off=t(off))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=16)
    ap.add_argument("--candidates", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        import numba

        numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    except ImportError:
        pass
    hand = load_hand("procedural")
    table = ObjectTable(OBJECTS)
    sur = load_surrogate("default")
    feats = sur.features(table, HandTopology(hand.faces.numpy(), hand.parts.numpy()))
    ref = ReferenceNearFieldFeatures(feats.objects, feats.hand_faces, feats.n_hand_verts)
    c = candidates(args.rows, args.candidates, table, hand)
    a = (c["verts"], c["root"], c["obj_rot"], c["obj_trans"], c["obj_index"])

    def torch_path():
        feats.use_kernel = False
        try:
            return feats(*a)
        finally:
            feats.use_kernel = True

    with torch.no_grad():
        x = feats(*a)  # compiles, or loads the compiled pass (the first call of a process)
        runs = {"reference": lambda: ref(*a), "torch": torch_path, "compiled": lambda: feats(*a),
                "compiled_rigid": lambda: feats.rigid(c["base"], c["row"], c["h_turn"], c["off"], c["root"],
                                                      c["obj_rot"], c["obj_trans"], c["obj_index"]),
                "forward": lambda: sur.model.outputs(x)}
        times = {k: [] for k in runs}
        for _ in range(args.repeats + 2):  # interleaved; the first two warm up
            for k, fn in runs.items():
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
    n = len(c["row"])
    ms = {k: 1e3 * statistics.median(v[2:]) / n * 128 for k, v in times.items()}
    out = {"ms_per_128_candidates": ms, "threads": args.threads, "rows": args.rows, "candidates_per_row": args.candidates,
           "repeats": args.repeats,
           "speedup_features": ms["reference"] / ms["compiled_rigid"],
           "speedup_features_and_forward": (ms["reference"] + ms["forward"]) / (ms["compiled_rigid"] + ms["forward"]),
           "screen_ms_per_sample_16_sims": ms["compiled_rigid"] + ms["forward"]}
    print(f"ms per 128 candidates on {args.threads} threads ({n} candidates, medians of {args.repeats}):")
    for k, v in ms.items():
        print(f"  {k:<15}{v:8.2f}")
    print(f"features {out['speedup_features']:.1f}x faster than the reference, features and forward "
          f"{out['speedup_features_and_forward']:.1f}x: {out['screen_ms_per_sample_16_sims']:.1f} ms per sample at 16 "
          f"simulations (128 candidates)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
