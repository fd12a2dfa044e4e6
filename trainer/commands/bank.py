"""``trainer bank OUT --grasps N``: make or resume a label bank through the pool, for a hand topology and a
set of objects: what a DeepSim surrogate is fitted on (``trainer fit-surrogate``)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from .common import CliError, add_parser, add_transport_args, open_pool, say


def register(sub) -> None:
    from protocol import profile_names

    p = add_parser(sub, "bank", "make or resume a label bank (many labelled configurations around many grasps)",
                   "Every grasp of the synthetic generator contributes its ground truth, noisy inputs at the "
                   "refinement benchmark's calibrated noise, noisy inputs at 0.5-2x of it and the reference's "
                   "perturbed group, labelled through the pool. Written in chunks: a run that is stopped resumes "
                   "at the first missing chunk (docs/deepsim.md).")
    p.add_argument("out", type=Path, metavar="OUT", help="the bank's folder (bank.json and the chunk files)")
    p.add_argument("--grasps", type=int, required=True, metavar="N", help="training grasps in the bank")
    p.add_argument("--hand", choices=("procedural", "mano"), default="procedural", help="the hand model")
    p.add_argument("--mano-dir", metavar="DIR", help="the folder of MANO_RIGHT.pkl (with --hand mano)")
    p.add_argument("--objects", nargs="+", metavar="NAME", help="object names (default: the synthetic data's)")
    p.add_argument("--profile", default="deepsimho-v1-fast", choices=profile_names(),
                   help="the profile the labels come from (the one that will drive a search)")
    p.add_argument("--seed", type=int, default=0, help="the grasp generator's seed")
    p.add_argument("--noisy", type=int, default=30, help="noisy inputs per grasp at the calibrated noise")
    p.add_argument("--noisy-wide", type=int, default=10, help="noisy inputs per grasp at 0.5-2x of it")
    p.add_argument("--perturbed", type=int, default=9, help="the reference's perturbed configurations per grasp")
    p.add_argument("--grasps-per-chunk", type=int, default=250, help="grasps per chunk file")
    p.add_argument("--noise-file", type=Path, metavar="JSON",
                   help="the noise's standard deviations (Noise's fields; default: the procedural hand's calibration)")
    p.add_argument("--label-cache", metavar="FILE", help="answer repeated labels from this SQLite cache")
    add_transport_args(p)
    p.set_defaults(func=run)


def _manifest(args):
    from ..data.synth_spec import DEFAULT_OBJECTS
    from ..deepsim.bank import CALIBRATED_NOISE, BankManifest, BankSpec
    from ..objects import list_objects

    if args.grasps < 1:
        raise CliError(f"--grasps must be at least 1, got {args.grasps}")
    for flag in ("noisy", "noisy_wide", "perturbed"):
        if getattr(args, flag) < 0:
            raise CliError(f"--{flag.replace('_', '-')} must be at least 0")
    if args.grasps_per_chunk < 1:
        raise CliError("--grasps-per-chunk must be at least 1")
    if args.hand == "mano" and not args.mano_dir:
        raise CliError("--hand mano needs --mano-dir DIR (the folder of MANO_RIGHT.pkl)")
    objects = sorted(set(args.objects or DEFAULT_OBJECTS))
    unknown = [o for o in objects if o not in list_objects()]
    if unknown:
        raise CliError(f"--objects: unknown object {unknown[0]!r}")
    noise = dict(CALIBRATED_NOISE)
    if args.noise_file:
        try:
            given = json.loads(Path(args.noise_file).read_text())
            given = given.get("noise", given)
            bad = set(given) - set(noise)
            if bad or not all(isinstance(v, (int, float)) and v >= 0 for v in given.values()):
                raise ValueError(f"unknown or negative fields {sorted(bad) or given}")
        except (OSError, ValueError, AttributeError) as exc:
            raise CliError(f"--noise-file {args.noise_file}: {exc}") from None
        noise.update(given)
    spec = BankSpec(args.noisy, args.noisy_wide, args.perturbed, args.grasps_per_chunk)
    m = BankManifest(args.hand, str(args.mano_dir) if args.mano_dir else None, objects, args.profile, args.seed,
                     spec.__dict__, noise, args.grasps)
    old = args.out / "bank.json"
    if old.is_file():
        prev = BankManifest.load(args.out)
        same = {k: v for k, v in prev.__dict__.items() if k != "grasps"} == {k: v for k, v in m.__dict__.items()
                                                                             if k != "grasps"}
        if not same:
            raise CliError(f"{args.out}: a bank of other settings is there (see its bank.json); choose another folder")
    return m


def run(args) -> int:
    from protocol import get_profile

    from ..training.batches import ObjectTable
    from ..deepsim.bank import build_bank
    from ..hand import load_hand
    from ..labels.pool import PoolError
    from ..deepsim.noise import Noise

    m = _manifest(args)
    try:
        hand = load_hand(m.hand, m.mano_dir)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc).splitlines()[0]) from None
    args.out.mkdir(parents=True, exist_ok=True)
    m.save(args.out)
    table = ObjectTable(m.objects, None, m.sdf_resolution)
    t0 = time.perf_counter()
    with open_pool(args) as pool:
        labels = pool
        if args.label_cache:
            from ..labels.cache import CachedLabeller, LabelCache

            labels = CachedLabeller(pool, LabelCache(args.label_cache))
        if args.local_workers:
            pool.wait_for_workers(args.local_workers, 60)
        try:
            paths = build_bank(args.out, labels, hand, table, Noise(**m.noise), get_profile(m.profile), m.grasps,
                               m.seed, m.bank_spec, say=say, hand_args=(m.hand, m.mano_dir))
        except PoolError as exc:
            raise CliError(str(exc)) from None
    n = m.bank_spec.per_grasp * m.grasps
    print(f"bank {args.out}: {m.grasps} grasps, {n} labels in {len(paths)} chunks "
          f"({m.profile}; {time.perf_counter() - t0:.0f} s)", file=sys.stdout)
    return 0
