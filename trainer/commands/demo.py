"""``trainer demo``: the main job on the embedded default (:func:`trainer.demo.run_demo`)."""

from __future__ import annotations

import os
from pathlib import Path

from .common import CliError, add_parser, add_transport_args, open_pool, say

SCALE_ENV = "DEEPSIMHO_DEMO_SCALE"
REFINE_BUDGET_ENV = "DEEPSIMHO_DEMO_REFINE_BUDGET"
GRASPS_ENV = "DEEPSIMHO_DEMO_GRASPS"


def register(sub) -> None:
    p = add_parser(sub, "demo", "what the project does, on the embedded default: predictions made stable by trainer "
                                "refine (--train: the whole training pipeline)")
    p.add_argument("--train", action="store_true",
                   help="the whole training pipeline instead: synth, train with DeepSim (Algorithm 1), evaluate, refine "
                        "(about 15 minutes on 2 cores)")
    p.add_argument("--grasps", type=int, default=_env_int(GRASPS_ENV, 200), metavar="N",
                   help=f"synthetic grasps the refinement demo simulates; about 3 in 5 hold (default: ${GRASPS_ENV} or 200)")
    p.add_argument("--out", default="out/demo", metavar="DIR", help="where the run, the table and the pictures go")
    p.add_argument("--data", default="out/demo/synth", metavar="DIR", help="the synthetic data set's folder")
    p.add_argument("--num", type=int, default=240, help="with --train: synthetic samples")
    p.add_argument("--image-size", type=int, default=96, help="image side in pixels")
    p.add_argument("--scale", type=float, default=float(os.environ.get(SCALE_ENV, "1")),
                   help=f"multiplies the data set size and every step count (default: ${SCALE_ENV} or 1)")
    p.add_argument("--refine-budget", type=int, default=_env_int(REFINE_BUDGET_ENV, 16), metavar="N",
                   help=f"simulations per sample of step 5, the test predictions refined (trainer refine "
                        f"--surrogate default); 0 skips it (default: ${REFINE_BUDGET_ENV} or 16)")
    p.add_argument("--seed", type=int, default=0, help="data and training seed")
    p.add_argument("--label-cache", default=None, metavar="FILE", help="label cache (default: OUT/labels.sqlite)")
    add_transport_args(p)
    p.set_defaults(func=run)


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    return default if v in (None, "") else int(v)


def run(args) -> int:
    from ..demo import run_demo
    from ..labels.pool import PoolError

    if args.scale <= 0:
        raise CliError(f"--scale must be positive, got {args.scale:g}")
    if args.refine_budget < 0:
        raise CliError(f"--refine-budget must be >= 0, got {args.refine_budget}")
    if args.grasps < 1:
        raise CliError(f"--grasps must be >= 1, got {args.grasps}")
    with open_pool(args) as pool:
        try:
            if not args.train:
                from ..demo import run_refine_demo

                run_refine_demo(Path(args.out), pool, args.grasps, args.refine_budget, args.seed, log=say,
                                label_cache=args.label_cache)
                return 0
            run_demo(Path(args.out), Path(args.data), pool, args.num, args.image_size, args.scale, args.label_cache,
                     args.seed, log=say, refine_budget=args.refine_budget)
        except (PoolError, FileNotFoundError, ValueError) as exc:
            raise CliError(str(exc)) from None
    return 0
