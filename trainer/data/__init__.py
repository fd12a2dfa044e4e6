"""Data sets: the embedded synthetic set and loaders for DexYCB and HO3D, all giving HandObjectSample.

:data:`DATASETS` names them (``data.kind`` in the configuration); :func:`open_dataset` opens one split.
A new data set is one loader module and one entry here.
"""

from __future__ import annotations

import importlib

# The loaders import torch; importing this package does not, so that a command line that only needs the
# package's constants (``trainer synth --help``, a usage error) starts without it.
_LAZY = {"DexYCB": ".dexycb", "HO3D": ".ho3d", "HandObjectSample": ".sample"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _synthetic(data, split: str):
    from .synth import SyntheticDataset

    return SyntheticDataset(data.root, split)


def _dexycb(data, split: str):
    from .dexycb import DexYCB

    return DexYCB(data.root, split, mano_dir=data.mano_dir)


def _ho3d(data, split: str):
    from .ho3d import HO3D

    return HO3D(data.root, split, mano_dir=data.mano_dir)


DATASETS = {"synthetic": _synthetic, "dexycb": _dexycb, "ho3d": _ho3d}


def open_dataset(data, split: str):
    """The ``split`` of the data set that ``data`` (a ``DataConfig``) names; indexable, with ``len``."""
    try:
        make = DATASETS[data.kind]
    except KeyError:
        raise ValueError(f"unknown data kind {data.kind!r}: one of {', '.join(DATASETS)}") from None
    return make(data, split)


__all__ = ["DATASETS", "DexYCB", "HO3D", "HandObjectSample", "open_dataset"]
