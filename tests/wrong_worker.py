"""A simulation worker that answers wrong SDs, for the audit's tests only (never part of the CLI).

    python tests/wrong_worker.py [--offset-m 0.03 | --invert] [--rate R] serve --connect E --namespace N --procs 1

It is ``simworker`` in this process (``serve --procs 1``: one worker) with the simulator's answer changed
after the simulation: every ok result's SD is ``offset_m`` larger and its stable flag follows the new SD, as a
broken build or bad memory might answer; with ``--invert``, every ok answer is on the other stable side
(a stable one 3 cm further, an unstable one at a tenth of the threshold), as a worker that lies would.
With ``--rate R`` only a share R of its answers is wrong, drawn at random per answer, as bad memory or a
driver wrong on some scenes would be.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str]) -> int:
    import random

    offset_m, invert, rate = 0.03, False, 1.0
    if argv[:1] == ["--offset-m"]:
        offset_m, argv = float(argv[1]), argv[2:]
    elif argv[:1] == ["--invert"]:
        invert, argv = True, argv[1:]
    if argv[:1] == ["--rate"]:
        rate, argv = float(argv[1]), argv[2:]
    draw = random.Random()

    from protocol import STATUS_OK, get_profile
    from simworker import engine
    from simworker.cli import main as simworker_main

    honest = engine.Simulator.simulate

    def wrong(self, job):
        r = honest(self, job)
        if r.status == STATUS_OK and draw.random() < rate:
            threshold_m = get_profile(r.profile).stable_threshold_m
            if invert:
                r.displacement_m = r.displacement_m + offset_m if r.stable else 0.1 * threshold_m
            else:
                r.displacement_m += offset_m
            r.stable = r.displacement_m < threshold_m
        return r

    engine.Simulator.simulate = wrong
    return simworker_main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
