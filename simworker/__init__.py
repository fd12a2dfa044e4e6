"""Stateless MuJoCo workers that label hand-object configurations with their stability.

Three pieces, each usable alone: :mod:`simworker.scene` (build the MuJoCo scene),
:mod:`simworker.run` (step the profile) and :mod:`simworker.measure` (the metrics);
:mod:`simworker.engine` ties them together for one job. This package never imports ``trainer``
and needs no torch. Importing it changes nothing in the importing process: the worker processes'
own settings (one BLAS thread each) are made where they start, in :mod:`simworker.entry`.
"""

__version__ = "0.1.0"
