"""Refinement, the product: making predicted hand-object configurations more stable by searching the
simulator, screened by a DeepSim surrogate (``trainer refine``; docs/refine.md).

- :mod:`.options`: what a search may move and how it spends its simulations (:class:`SearchOptions`);
- :mod:`.search`: the objective, the moves and the search itself (the cross-entropy method, screened);
- :mod:`.fingers`: the fingers' curl space through the hand model;
- :mod:`.run`: a PREDICTIONS file refined (:func:`refine_predictions`, :class:`RefineResult`, :func:`save_refined`).

The refinement benchmark's code (the refiner network, Algorithm 1 around it, the arms' comparison) is
``benchmarks/refinement``, not part of the package. Frames: the camera frame (OpenCV, gravity +y), metres,
radians.
"""

from .options import MOVES, Layout, SearchOptions
from .run import REPORT_KEYS, RefineResult, format_summary, refine_predictions, save_refined

__all__ = ["MOVES", "REPORT_KEYS", "Layout", "RefineResult", "SearchOptions", "format_summary", "refine_predictions",
           "save_refined"]
