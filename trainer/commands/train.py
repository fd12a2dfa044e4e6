"""``trainer train --config NAME|FILE [section.key=value ...]``: train the base network and DeepSim."""

from __future__ import annotations

import sys
from pathlib import Path

from .common import EXIT_UNREPAIRED, CliError, add_parser, say


def register(sub) -> None:
    from ..training.config import NAMED

    p = add_parser(sub, "train", "train the base network and DeepSim (Algorithm 1)",
                   "Train the base network and DeepSim (DeepSimHO's Algorithm 1). Every value is checked against "
                   "its type; docs/training.md lists the keys.")
    p.add_argument("--config", required=True,
                   help=f"a named configuration ({', '.join(NAMED)}) or a JSON/YAML file")
    p.add_argument("overrides", nargs="*", metavar="section.key=value", help="configuration overrides")
    p.add_argument("--no-resume", action="store_true", help="start over even if out_dir has a checkpoint")
    p.add_argument("--print-config", action="store_true",
                   help="print the resolved configuration as YAML and exit without training")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..training.config import load_config

    try:
        cfg = load_config(args.config, args.overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.print_config:
        sys.stdout.write(cfg.to_yaml())
        return 0
    import logging

    from ..pictures.plots import plot_history
    from ..training.train import train

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    from ..training.config import ConfigError

    try:
        tr = train(cfg, resume=not args.no_resume, log_fn=say)
    except (FileNotFoundError, ConfigError) as exc:
        raise CliError(str(exc)) from None
    plots = plot_history(tr.state.history, Path(cfg.out_dir) / "plots")
    print(f"trained {tr.state.step} steps in {tr.state.clock['wall_s']:.0f} s (waited for labels "
          f"{tr.state.waited_fraction:.1%} of it); checkpoint {tr.checkpoint}; metrics "
          f"{Path(cfg.out_dir) / 'metrics.jsonl'}; plots {', '.join(map(str, plots))}")
    return EXIT_UNREPAIRED if (tr.audit or {}).get("outputs", {}).get("unrepaired") else 0
