"""CoACD decompositions of the embedded library objects, shipped so that a first run does not spend
minutes in CoACD (about 130 CPU-seconds for the 21 objects, most of it the pitcher, bowl and mug).

The folder is laid out like a worker's decomposition cache (``coacd/<key>.npz``, the key hashing the
mesh, the decomposition parameters and the CoACD version; see :mod:`simworker.decompose`), so an entry
is used only when all three match; otherwise the worker computes and caches its own. The pool serves
these to workers that ask for a decomposition by key (:meth:`trainer.labels.pool.SimPool`), after the
machine's own cache. Regenerate with ``python -m trainer.objects.decompositions`` after a change to the
library, the profile's decomposition parameters or the CoACD version.
"""

from __future__ import annotations

from pathlib import Path

SHIPPED_CACHE_DIR = Path(__file__).resolve().parent


def regenerate(profile_name: str = "deepsimho-v1", log=print) -> list[str]:
    """Decompose every non-convex library object into this folder; returns the keys written or kept."""
    import time

    from protocol import get_profile
    from simworker.decompose import convex_pieces, decomposition_key
    from simworker.objects import check_object_mesh

    from .. import list_objects, load_object

    params = get_profile(profile_name).decomposition
    keys = []
    for name in list_objects():
        obj = load_object(name)
        faces = check_object_mesh(obj.verts, obj.faces, name)
        t0 = time.perf_counter()
        pieces, source = convex_pieces(obj.verts, faces, obj.hash, params, SHIPPED_CACHE_DIR)
        if source != "convex":
            keys.append(decomposition_key(obj.hash, params))
            log(f"{name}: {len(pieces)} pieces ({source}, {time.perf_counter() - t0:.1f} s), key {keys[-1]}")
    stale = [p for p in (SHIPPED_CACHE_DIR / "coacd").glob("*") if p.stem not in keys]
    for p in stale:
        p.unlink()
    log(f"{len(keys)} decompositions in {SHIPPED_CACHE_DIR / 'coacd'}; removed {len(stale)} stale files")
    return keys


