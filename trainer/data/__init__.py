"""Data sets: the embedded synthetic set and loaders for DexYCB and HO3D, all giving HandObjectSample.

:data:`DATASETS` names them (``data.kind`` in the configuration); :func:`open_dataset` opens one split.
A new data set is one loader module and one entry here.
"""

from __future__ import annotations

from .dexycb import DexYCB
from .ho3d import HO3D
from .sample import HandObjectSample


def _synthetic(data, split: str):
    from .synth import SyntheticDataset

    return SyntheticDataset(data.root, split)


DATASETS = {
    "synthetic": _synthetic,
    "dexycb": lambda data, split: DexYCB(data.root, split, mano_dir=data.mano_dir),
    "ho3d": lambda data, split: HO3D(data.root, split, mano_dir=data.mano_dir),
}


def open_dataset(data, split: str):
    """The ``split`` of the data set that ``data`` (a ``DataConfig``) names; indexable, with ``len``."""
    try:
        make = DATASETS[data.kind]
    except KeyError:
        raise ValueError(f"unknown data kind {data.kind!r}: one of {', '.join(DATASETS)}") from None
    return make(data, split)


__all__ = ["DATASETS", "DexYCB", "HO3D", "HandObjectSample", "open_dataset"]
