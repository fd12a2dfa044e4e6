"""Refinement: making hand-object configurations more stable, after the network that predicted them.

Its rooms, each importable on its own:

- :mod:`.search`: the search through the simulator (the cross-entropy method over the object's pose and,
  optionally, the hand's root), on PREDICTIONS arrays; ``trainer refine`` and :func:`.search.refine_predictions`;
- :mod:`.configs`: ground-truth grasps and batches of configurations as tensors, to the simulator;
- :mod:`.noise`: the refinement benchmark's calibrated input noise;
- :mod:`.refiner`: the refiner network and Algorithm 1 around it (w/o DeepSim, with DeepSim, FD);
- :mod:`.experiment`: the benchmark's comparison (grasp sets, warm-ups, arms, paired tests).

The names of the last four are also reachable here (``trainer.refine.Config``, ...), imported when first
used, so that ``trainer refine`` loads the search and nothing of the benchmark.

Frames: the camera frame (OpenCV, gravity +y), metres, radians.
"""

from __future__ import annotations

import importlib

_ROOMS = ("configs", "noise", "refiner", "experiment")


def __getattr__(name: str):
    if name in _ROOMS or name == "search":
        return importlib.import_module(f".{name}", __name__)
    for room in _ROOMS:
        module = importlib.import_module(f".{room}", __name__)
        if hasattr(module, name):
            return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
