"""Refinement, the product: making predicted hand-object configurations more stable by searching the
simulator, screened by a DeepSim surrogate (``trainer refine``; docs/refine.md).

- :mod:`.options`: what a search may move and how it spends its simulations (:class:`SearchOptions`);
- :mod:`.search`: the objective, the moves and the search itself (the cross-entropy method, screened);
- :mod:`.fingers`: the fingers' curl space through the hand model;
- :mod:`.descent`: DeepSim's gradient descent of every sample's move, no simulator needed;
- :mod:`.run`: the one refinement (:func:`refine_rows`) from tensors (:func:`refine`, :class:`Refined`) and from a
  PREDICTIONS file (:func:`refine_predictions`, :class:`RefineResult`, :func:`save_refined`).

The names below are imported from their modules when first used: the command line reads the options
while parsing, without torch. The refinement benchmark's code (the refiner network, Algorithm 1 around
it, the arms' comparison) is ``benchmarks/refinement``, not part of the package. Frames: the camera frame
(OpenCV, gravity +y), metres, radians.
"""

import importlib

_NAMES = {"MOVES": "options", "Layout": "options", "SearchOptions": "options", "REPORT_KEYS": "run",
          "RefineResult": "run", "format_summary": "run", "refine_predictions": "run", "save_refined": "run",
          "refine": "run", "Refined": "run"}


def __getattr__(name: str):
    if name in _NAMES:
        return getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_NAMES)
