"""The label client: everything between a caller's configurations and the simulation workers.

- :mod:`.service`: :class:`LabelService`, the Python API (tensors or arrays in, labels out);
- :mod:`.pool`: :class:`SimPool`, the workers found on the mesh, jobs dispatched in batches, retried,
  expired; :mod:`.assets` serves the meshes, :mod:`.local` starts local worker processes;
- :mod:`.audit`: the audit's ledger and its decisions (a share of the labels simulated again elsewhere);
- :mod:`.cache`: the SQLite label cache (:class:`LabelCache`, :class:`CachedLabeller`);
- :mod:`.jobs`: jobs from poses (:func:`jobs_of`) and what results say (no torch); :mod:`.configs`:
  configurations and grasps as tensors (:class:`Config`, :func:`submit_configs`).

The names below are imported from their modules when first used (the transport is not loaded by code
that only builds jobs).
"""

import importlib

_NAMES = {
    "LabelService": "service", "Labels": "service", "SimPool": "pool", "PoolOptions": "pool", "PoolError": "pool",
    "NoWorkersError": "pool", "LabelCache": "cache", "CachedLabeller": "cache", "Config": "configs",
    "submit_configs": "configs", "simulate_configs": "configs", "stable_flags": "jobs", "capped_sd_m": "jobs",
    "jobs_of": "jobs",
}


def __getattr__(name: str):
    if name in _NAMES:
        return getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = sorted(_NAMES)
