"""``trainer synth``: generate the synthetic data set, rendered and labelled by the pool."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from protocol import DEFAULT_PROFILE_NAME, profile_names

from .common import CliError, add_parser, add_transport_args, audit_verdict, open_pool


def register(sub) -> None:
    from ..data.synth_spec import TEST_FRACTION, VIEWS

    p = add_parser(sub, "synth", "generate the synthetic data set (rendered, labelled by the pool)")
    p.add_argument("--out", required=True, metavar="DIR", help="the data set's folder (resumed if it exists)")
    p.add_argument("--num", type=int, required=True, help="number of samples")
    p.add_argument("--seed", type=int, default=0, help="sample i is a function of (seed, i)")
    p.add_argument("--image-size", type=int, default=224, help="image side in pixels")
    p.add_argument("--objects", nargs="+", metavar="NAME", help="YCB names (default: ten quick-to-decompose ones)")
    p.add_argument("--profile", default=DEFAULT_PROFILE_NAME, choices=profile_names(), help="simulation profile")
    p.add_argument("--chunk", type=int, default=32, help="samples generated, labelled and written together")
    p.add_argument("--test-fraction", type=float, default=TEST_FRACTION,
                   help="share of samples in the test split (1: a held-out test set)")
    p.add_argument("--views", default="any", choices=VIEWS,
                   help="object orientations: any (uniform on SO(3)) or upright (a camera circling an upright "
                        "object, seen from above)")
    p.add_argument("--cache-dir", type=Path, default=None, help="decomposition cache for local workers")
    add_transport_args(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..data.synth_spec import DEFAULT_OBJECTS
    from ..objects import load_object

    if args.num < 1:
        raise CliError("--num must be at least 1")
    if not 0.0 <= args.test_fraction <= 1.0:
        raise CliError(f"--test-fraction must be in [0, 1], got {args.test_fraction}")
    objects = args.objects or DEFAULT_OBJECTS
    try:
        for name in objects:
            load_object(name)
    except KeyError as exc:
        raise CliError(str(exc.args[0])) from None
    from tqdm import tqdm

    from protocol import get_profile

    from ..data.synth import generate
    from ..training.device import torch_threads
    from ..hand import load_hand
    from ..labels.pool import PoolError

    hand = load_hand("procedural")
    t0 = time.perf_counter()
    try:  # one torch thread: the simulation workers need the other cores
        with torch_threads(1), open_pool(args) as pool, tqdm(total=args.num, unit="sample", desc="synth",
                                                            file=sys.stderr, disable=args.quiet or None) as bar:
            m = generate(Path(args.out), args.num, args.seed, args.image_size, pool, hand, get_profile(args.profile),
                         objects, chunk=args.chunk, progress=bar.update, test_fraction=args.test_fraction,
                         views=args.views)
            code = audit_verdict(pool, args.quiet)
    except (PoolError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if not args.quiet:
        hist = " ".join(f"<{e}:{c}" for e, c in zip(m["sd_histogram"]["edges_m"][1:], m["sd_histogram"]["counts"]))
        print(f"{args.num} samples in {args.out} ({m['last_run']['generated']} generated in "
              f"{time.perf_counter() - t0:.1f} s): stable {m['stable_fraction']:.1%}, kinds {m['kinds']}, "
              f"train {len(m['splits']['train'])}, test {len(m['splits']['test'])} "
              f"(+{len(m['test_excluded_unstable'])} unstable left out); SD histogram (m) {hist}")
    return code
