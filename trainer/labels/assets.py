"""The assets that jobs reference (object meshes and hand topologies, by content hash), served by the
pool's client on ``deepsimho/<ns>/assets/<hash>``: a worker fetches each once. A decomposition this
machine has cached (``simworker decompose``) or that ships with the library's objects is served too, so a
cluster of workers does not run CoACD once per machine."""

from __future__ import annotations

import threading

from protocol import HandTopology, ObjectMesh, packb


class AssetServer:
    def __init__(self, session, keys, cache_dir=None):
        self.keys, self.cache_dir = keys, cache_dir
        self._assets: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(keys.all_assets, self._on_query)

    def add(self, asset: ObjectMesh | HandTopology) -> str:
        """Serve ``asset``; returns its content hash (what jobs reference)."""
        h = asset.hash
        with self._lock:
            if h not in self._assets:
                self._assets[h] = packb(asset.to_wire())
        return h

    def _on_query(self, query) -> None:
        with query:
            try:
                h = self.keys.asset_hash_of(str(query.key_expr))
            except ValueError:
                return
            data = self._assets.get(h)
            if data is None:
                data = self._cached_decomposition(h)
            if data is not None:
                query.reply(self.keys.asset(h), data)

    def _cached_decomposition(self, key: str) -> bytes | None:
        from simworker.decompose import cached_pieces, to_decomposition

        from ..objects.decompositions import SHIPPED_CACHE_DIR

        pieces = cached_pieces(key, self.cache_dir)
        if pieces is None:
            pieces = cached_pieces(key, SHIPPED_CACHE_DIR)
        return None if pieces is None else packb(to_decomposition(key, pieces).to_wire())

    def close(self) -> None:
        from .discovery import undeclare

        undeclare(self._queryable)
