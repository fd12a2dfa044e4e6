"""Zenoh key expressions of the project, built here and nowhere else.

Everything lives under ``deepsimho/<namespace>/``:

=====================================  ==========  =============================================
key                                    kind        payload
=====================================  ==========  =============================================
``workers/<worker_id>/alive``          liveliness  (none): present while the worker serves
``workers/<worker_id>/jobs``           queryable   query: msgpack job batch; reply: msgpack
                                                   result batch, or an error reply (msgpack
                                                   ``{"v", "kind": "error", "error", "retry"}``)
``workers/<worker_id>/stats``          queryable   reply: JSON worker statistics
``assets/<content_hash>``              queryable   reply: msgpack asset (object mesh or hand
                                                   topology), served by the trainer/pool client
``clients/<client_id>/stats``          queryable   reply: JSON pool-client statistics; the same
                                       + put       JSON is also put there every few seconds
``train/<run_id>/metrics``             put         JSON training metrics
=====================================  ==========  =============================================

The JSON payloads are documented in README.md ("Metrics over Zenoh"); any Zenoh client can read them,
e.g. ``z_get -s 'deepsimho/default/workers/*/stats'``.
"""

from __future__ import annotations

import re

ROOT = "deepsimho"
DEFAULT_NAMESPACE = "default"
_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def check_name(name: str, what: str = "namespace") -> str:
    """A single key chunk: letters, digits, ``_ . -``; no ``/``, wildcards or ``$``."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{what} {name!r} must be 1-64 characters of letters, digits, '_', '.' or '-'")
    return name


class Keys:
    """All key expressions of one namespace."""

    def __init__(self, namespace: str = DEFAULT_NAMESPACE):
        self.namespace = check_name(namespace)
        self.prefix = f"{ROOT}/{self.namespace}"

    # workers
    def worker_alive(self, worker_id: str) -> str:
        return f"{self.prefix}/workers/{check_name(worker_id, 'worker id')}/alive"

    def worker_jobs(self, worker_id: str) -> str:
        return f"{self.prefix}/workers/{check_name(worker_id, 'worker id')}/jobs"

    def worker_stats(self, worker_id: str) -> str:
        return f"{self.prefix}/workers/{check_name(worker_id, 'worker id')}/stats"

    @property
    def all_workers_alive(self) -> str:
        return f"{self.prefix}/workers/*/alive"

    @property
    def all_workers_stats(self) -> str:
        return f"{self.prefix}/workers/*/stats"

    def worker_id_of(self, key: str) -> str:
        """The worker id in a ``workers/<id>/...`` key of this namespace."""
        return self._tail(key, "workers", "a worker key").split("/", 1)[0]

    # assets
    def asset(self, content_hash: str) -> str:
        return f"{self.prefix}/assets/{check_name(content_hash, 'asset hash')}"

    @property
    def all_assets(self) -> str:
        return f"{self.prefix}/assets/*"

    def asset_hash_of(self, key: str) -> str:
        return self._tail(key, "assets", "an asset key")

    # pool clients
    def client_stats(self, client_id: str) -> str:
        return f"{self.prefix}/clients/{check_name(client_id, 'client id')}/stats"

    @property
    def all_clients_stats(self) -> str:
        return f"{self.prefix}/clients/*/stats"

    # the audit's quarantines: one record per worker, answered by every client that holds it
    def quarantine(self, worker_id: str) -> str:
        return f"{self.prefix}/quarantine/{check_name(worker_id, 'worker id')}"

    @property
    def all_quarantines(self) -> str:
        return f"{self.prefix}/quarantine/*"

    def quarantined_worker_of(self, key: str) -> str:
        """The worker id in a ``quarantine/<id>`` key of this namespace."""
        return check_name(self._tail(key, "quarantine", "a quarantine key"), "worker id")

    # the audit's records of workers: audits passed since the last charge, evidence (trainer/labels/audit.py)
    def audit_record(self, worker_id: str) -> str:
        return f"{self.prefix}/audit/{check_name(worker_id, 'worker id')}"

    @property
    def all_audit_records(self) -> str:
        return f"{self.prefix}/audit/*"

    def audited_worker_of(self, key: str) -> str:
        """The worker id in an ``audit/<id>`` key of this namespace."""
        return check_name(self._tail(key, "audit", "an audit record key"), "worker id")

    def _tail(self, key: str, family: str, what: str) -> str:
        """What follows ``<prefix>/<family>/`` in ``key``; ValueError naming ``what`` it is not."""
        head = f"{self.prefix}/{family}/"
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not {what} of namespace {self.namespace!r}")
        return key[len(head):]

    # training
    def train_metrics(self, run_id: str) -> str:
        return f"{self.prefix}/train/{check_name(run_id, 'run id')}/metrics"

    @property
    def all_train_metrics(self) -> str:
        return f"{self.prefix}/train/*/metrics"
