"""``trainer fit-surrogate BANK --out FILE.pt``: fit a DeepSim surrogate on a label bank, print what its error
means (a constant and the labels' own noise floor on the same held-out inputs), write it with its card."""

from __future__ import annotations

import json
from pathlib import Path

from .common import CliError, add_parser, add_transport_args, open_pool, say


def register(sub) -> None:
    p = add_parser(sub, "fit-surrogate", "fit a DeepSim surrogate on a label bank and write it with its card",
                   "Fitted on the bank's training grasps, kept at its best validation error, scored on held-out "
                   "grasps' noisy inputs: per-sample and aggregate AE, balanced accuracy and ROC AUC, beside one "
                   "constant and, with a pool (--local-workers or --connect), the floor: |SD - median of jittered "
                   "re-simulations|. `trainer refine --surrogate FILE` and trainer.deepsim.StabilityLoss(FILE, ...) "
                   "load the result.")
    p.add_argument("bank", type=Path, metavar="BANK", help="a folder that `trainer bank` wrote")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.pt", help="the checkpoint (its card beside, .md)")
    p.add_argument("--variant", choices=("point", "summary"), default="point", help="the near-field network")
    p.add_argument("--steps", type=int, default=2000, help="Adam steps")
    p.add_argument("--batch", type=int, default=512, help="rows per step")
    p.add_argument("--lr", type=float, default=1e-3, help="the learning rate (cosine decay)")
    p.add_argument("--seed", type=int, default=0, help="the split's and the fit's seed")
    p.add_argument("--heldout-fraction", type=float, default=0.1, help="share of the grasps held out for scoring")
    p.add_argument("--floor-rows", type=int, default=200, help="held-out inputs the floor is measured on")
    p.add_argument("--floor-jitters", type=int, default=4, help="jittered re-simulations per floor input")
    add_transport_args(p, required=False)  # a pool only for the floor
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ..deepsim.fit import card_lines, card_markdown, fit_on_bank, save_surrogate
    from ..labels.pool import PoolError

    if args.steps < 1 or args.batch < 1:
        raise CliError("--steps and --batch must be at least 1")
    if not 0.0 < args.heldout_fraction < 0.5:
        raise CliError(f"--heldout-fraction must be in (0, 0.5), got {args.heldout_fraction:g}")
    if args.out.suffix != ".pt" or not args.out.parent.is_dir():
        raise CliError(f"--out {args.out}: a .pt file in an existing folder")
    if args.floor_jitters < 1 or args.floor_rows < 0:
        raise CliError("--floor-jitters must be at least 1 and --floor-rows at least 0")
    torch.manual_seed(args.seed)
    pooled = bool(args.connect or args.local_workers)

    def fit(labels):
        try:
            return fit_on_bank(args.bank, args.variant, args.steps, args.batch, args.lr, args.seed,
                               args.heldout_fraction, labels, args.floor_rows, args.floor_jitters, say)
        except (FileNotFoundError, ValueError) as exc:
            raise CliError(str(exc).splitlines()[0]) from None
        except PoolError as exc:
            raise CliError(str(exc)) from None

    if pooled:
        with open_pool(args) as pool:
            if args.local_workers:
                pool.wait_for_workers(args.local_workers, 60)
            model, card = fit(pool)
    else:
        model, card = fit(None)
    from ..deepsim.bank import BankManifest
    from ..hand import load_hand

    m = BankManifest.load(args.bank)
    save_surrogate(args.out, args.variant, model, {"card": card}, hand=load_hand(m.hand, m.mano_dir))
    args.out.with_suffix(".md").write_text(card_markdown(card, args.out.stem))
    args.out.with_suffix(".json").write_text(json.dumps(card, indent=1, default=float) + "\n")
    print("\n".join(card_lines(card)))
    say(f"wrote {args.out} (card: {args.out.with_suffix('.md')}, {args.out.with_suffix('.json')})")
    return 0
