"""``trainer quarantine list|lift``: the audit's quarantines shared on the mesh (and kept in a label cache)."""

from __future__ import annotations

import time

from .common import CliError, add_parser, add_transport_args, check_transport


def register(sub) -> None:
    p = add_parser(sub, "quarantine", "list the workers the audit quarantined, or lift a quarantine",
                   "The audit's quarantines are shared by every pool client on the mesh and kept in label cache "
                   "files (docs/operations.md, 'The audit'): list them, or lift one everywhere.")
    p.add_argument("action", choices=("list", "lift"), help="list the quarantines, or lift the one of WORKER_ID")
    p.add_argument("worker", nargs="?", metavar="WORKER_ID", help="the worker whose quarantine to lift")
    add_transport_args(p, local=False)
    p.add_argument("--label-cache", metavar="FILE", action="append", default=[],
                   help="a label cache file whose kept quarantines to list or lift as well (repeatable)")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="how long to wait for the clients' answers")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.action == "lift" and not args.worker:
        raise CliError("quarantine lift needs the WORKER_ID to lift (trainer quarantine list shows them)")
    if args.action == "list" and args.worker:
        raise CliError(f"quarantine list takes no worker id, got {args.worker!r}")
    if not args.connect and not args.label_cache:
        raise CliError("give --connect ENDPOINT (the mesh) and/or --label-cache FILE")
    caches = []
    from pathlib import Path

    from ..labels.cache import LabelCache

    for path in args.label_cache:
        if not Path(path).is_file():
            raise CliError(f"--label-cache {path}: no such file")
        caches.append(LabelCache(path))
    records: dict[str, dict] = {}
    where: dict[str, list[str]] = {}
    pool = None
    try:
        if args.connect:
            check_transport(args)
            from ..labels.pool import PoolOptions, SimPool

            pool = SimPool(PoolOptions(namespace=args.namespace, connect=args.connect, zenoh_config=args.zenoh_config,
                                       connect_timeout_s=args.connect_timeout, audit_fraction=0.0, close_wait_s=0.0))
            if args.timeout != 2.0:
                pool.ask_quarantines(args.timeout)
            for r in pool.quarantine_records():
                records[r["worker_id"]] = r
                where.setdefault(r["worker_id"], []).append("mesh")
        for path, cache in zip(args.label_cache, caches):
            for r in cache.quarantine_records():
                records.setdefault(r["worker_id"], r)
                where.setdefault(r["worker_id"], []).append(path)
        if args.action == "list":
            if not records:
                print("no worker is quarantined")
            for wid, r in sorted(records.items()):
                when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r["at_unix"])) if r["at_unix"] else "?"
                print(f"QUARANTINED {wid} (host {r['host'] or '?'}, pid {r['pid'] or '?'}, CPU {r['cpu_model'] or '?'}, "
                      f"{r['simulator'] or '?'}) by {r['by'] or '?'} at {when}: {r['reason'] or '?'} "
                      f"[{', '.join(where[wid])}]")
            return 0
        if args.worker not in records:
            raise CliError(f"worker {args.worker} is not quarantined on {'the mesh' if args.connect else ''}"
                           f"{' or ' if args.connect and caches else ''}{', '.join(args.label_cache)}")
        record = {"worker_id": args.worker, "quarantined": False, "by": "trainer quarantine lift",
                  "at_unix": time.time(), "reason": "lifted by an operator"}
        if pool is not None:
            pool.lift(args.worker, by=record["by"])
        for cache in caches:
            cache.keep_quarantine(record)
        print(f"lifted the quarantine of {args.worker} ({', '.join(where[args.worker])})")
        return 0
    finally:
        if pool is not None:
            pool.close()
        for cache in caches:
            cache.close()
