"""``trainer label CONFIGS.npz --out RESULTS.npz``: label a configurations file through the pool."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from protocol import DEFAULT_PROFILE_NAME, profile_names

from .common import CliError, add_parser, add_transport_args, audit_verdict, open_pool


def register(sub) -> None:
    p = add_parser(sub, "label", "label CONFIGS.npz through the simulation pool")
    p.add_argument("configs", metavar="CONFIGS.npz", help="configurations of one hand topology and one object")
    p.add_argument("--out", required=True, metavar="RESULTS.npz", help="where the results go")
    add_transport_args(p)
    p.add_argument("--profile", default=DEFAULT_PROFILE_NAME, choices=profile_names(), help="simulation profile")
    p.add_argument("--batch-size", type=int, default=16, help="most jobs per message")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="query timeout per batch (s)")
    p.add_argument("--no-worker-timeout", type=float, default=60.0, metavar="S",
                   help="fail when no worker is available for this long (s)")
    p.add_argument("--cache-dir", type=Path, default=None, help="decomposition cache for local workers")
    p.add_argument("--label-cache", metavar="FILE", default=None,
                   help="answer repeated configurations from this SQLite label cache and add to it; it also keeps "
                        "the audit's quarantines across runs")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=run)


def run(args) -> int:
    from tqdm import tqdm

    from protocol import get_profile
    from simworker.configs import ConfigFileError, load_configs
    from simworker.results import save_results

    from ..labels.cache import CachedLabeller, LabelCache
    from ..labels.pool import PoolError

    profile = get_profile(args.profile)
    try:
        batch = load_configs(args.configs)
    except ConfigFileError as exc:
        raise CliError(f"{args.configs}: {exc}") from None
    t0 = time.perf_counter()
    with open_pool(args, batch_size=args.batch_size, query_timeout_s=args.timeout,
                   no_worker_timeout_s=args.no_worker_timeout) as pool:
        if pool.listen_endpoints:
            print(f"pool {pool.client_id} listening on {', '.join(pool.listen_endpoints)}", file=sys.stderr)
        labels = CachedLabeller(pool, LabelCache(args.label_cache) if args.label_cache else None)
        labels.add_assets(batch.topology, batch.object)
        try:
            if args.local_workers:  # spread the work over all of them, not over the first one up
                pool.wait_for_workers(args.local_workers, args.no_worker_timeout)
            jobs = batch.jobs(profile)
            futures = labels.submit_many(jobs)
            with tqdm(total=len(futures), unit="cfg", desc="label", file=sys.stderr,
                      disable=args.quiet or None) as bar:
                for f in futures:
                    f.add_done_callback(lambda _: bar.update(1))
                results = [f.result() for f in futures]
            # nothing written before the audit's repairs: a quarantined worker's rows simulated again
            settled = labels.settle(jobs, results, None)
        except PoolError as exc:
            raise CliError(str(exc)) from None
        results = settled.results
        stats = pool.stats()
        code = audit_verdict(pool, args.quiet)
    if labels.cache is not None:  # after the pool: closing it may still write the audit's repairs
        labels.cache.close()
    save_results(args.out, results, profile)
    if not args.quiet:
        wall = time.perf_counter() - t0
        ok = sum(r.status == "ok" for r in results)
        print(f"{len(results)} configurations in {wall:.2f} s ({len(results) / wall:.1f} labels/s) on "
              f"{stats['workers']} workers, {stats['retries']} retries: ok {ok}, "
              f"stable {sum(r.stable for r in results)} -> {args.out}")
    return code
