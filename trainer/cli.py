"""The ``trainer`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

EXIT_USAGE = 2


class CliError(Exception):
    """One line for the user; the command exits with status 2."""


def _add_transport_args(p: argparse.ArgumentParser, local: bool = True) -> None:
    g = p.add_mutually_exclusive_group(required=local)
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh router endpoint(s) the workers are connected to, e.g. tcp/10.0.0.5:7447")
    if local:
        g.add_argument("--local-workers", type=int, metavar="N",
                       help="start N simworker processes on this machine, connected to this process")
    p.add_argument("--namespace", default="default", help="key namespace deepsimho/<NS>/... (default: default)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (user/password, TLS, ...)")
    p.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="keep trying to reach the router for this long (s)")


def _check_transport(args) -> None:
    from protocol.keys import check_name

    try:
        check_name(args.namespace)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise CliError(f"--zenoh-config {args.zenoh_config}: no such file")
    if getattr(args, "local_workers", None) is not None and args.local_workers < 1:
        raise CliError("--local-workers must be at least 1")


def cmd_label(args) -> int:
    from tqdm import tqdm

    from protocol import get_profile
    from simworker.configs import ConfigFileError, load_configs
    from simworker.results import save_results

    from .pool import PoolError, SimPool

    _check_transport(args)
    try:
        profile = get_profile(args.profile)
    except KeyError as exc:
        raise CliError(exc.args[0]) from None
    try:
        batch = load_configs(args.configs)
    except ConfigFileError as exc:
        raise CliError(f"{args.configs}: {exc}") from None

    opts = _pool_options(args, batch_size=args.batch_size, query_timeout_s=args.timeout,
                         no_worker_timeout_s=args.no_worker_timeout)
    t0 = time.perf_counter()
    with SimPool(opts) as pool:
        if pool.listen_endpoints:
            print(f"pool {pool.client_id} listening on {', '.join(pool.listen_endpoints)}", file=sys.stderr)
        pool.add_asset(batch.topology)
        pool.add_asset(batch.object)
        if opts.local_workers:  # spread the work over all of them, not over the first one up
            try:
                pool.wait_for_workers(opts.local_workers, opts.no_worker_timeout_s)
            except PoolError as exc:
                raise CliError(str(exc)) from None
        futures = pool.submit_many(batch.jobs(profile))
        results = []
        with tqdm(total=len(futures), unit="cfg", desc="label", file=sys.stderr, disable=args.quiet or None) as bar:
            for f in futures:
                f.add_done_callback(lambda _: bar.update(1))
            try:
                results = [f.result() for f in futures]
            except PoolError as exc:
                raise CliError(str(exc)) from None
        stats = pool.stats()
    save_results(args.out, results, profile)
    if not args.quiet:
        wall = time.perf_counter() - t0
        ok = sum(r.status == "ok" for r in results)
        print(f"{len(results)} configurations in {wall:.2f} s ({len(results) / wall:.1f} labels/s) on "
              f"{stats['workers']} workers, {stats['retries']} retries: ok {ok}, "
              f"stable {sum(r.stable for r in results)} -> {args.out}")
    return 0


def _get_json(session, key: str, timeout_s: float) -> list[dict]:
    out = []
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is not None:
            try:
                out.append(json.loads(reply.ok.payload.to_bytes()))
            except ValueError:
                pass
    return out


def cmd_status(args) -> int:
    from protocol import Keys
    from simworker.transport import open_session

    _check_transport(args)
    keys = Keys(args.namespace)
    session = open_session("client", args.connect or [], (), args.zenoh_config, retry_s=args.connect_timeout)
    try:
        workers = sorted(_get_json(session, keys.all_workers_stats, args.timeout), key=lambda w: w["worker_id"])
        clients = sorted(_get_json(session, keys.all_clients_stats, args.timeout), key=lambda c: c["client_id"])
        runs = sorted(_get_json(session, keys.all_train_metrics, args.timeout), key=lambda r: r["run_id"])
    finally:
        session.close()
    if args.json:
        print(json.dumps({"workers": workers, "clients": clients, "trainings": runs}, indent=2))
        return 0
    print(format_status(keys.prefix, workers, clients, runs))
    return 0


def cmd_train(args) -> int:
    import logging

    from .config import load_config
    from .plots import plot_history
    from .train import train

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    try:
        cfg = load_config(args.config, args.overrides)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        tr = train(cfg, resume=not args.no_resume, log_fn=lambda m: print(m, file=sys.stderr, flush=True))
    except FileNotFoundError as exc:
        raise CliError(str(exc)) from None
    plots = plot_history(tr.history, Path(cfg.out_dir) / "plots")
    waited = tr.clock["waited_s"] / max(tr.clock["wall_s"], 1e-9)
    print(f"trained {tr.step} steps in {tr.clock['wall_s']:.0f} s (waited for labels {waited:.1%} of it); "
          f"checkpoint {Path(cfg.out_dir) / 'checkpoint.pt'}; plots {', '.join(map(str, plots))}")
    return 0


def cmd_evaluate(args) -> int:
    from .evaluate_cli import evaluate_command

    return evaluate_command(args, CliError)


def cmd_demo(args) -> int:
    from .demo import demo_command

    return demo_command(args, CliError)


def cmd_render(args) -> int:
    from .render_sim import render_from_configs

    gif = args.gif or str(Path(args.out).with_suffix(".gif"))
    try:
        sd = render_from_configs(args.configs, args.index, args.out, gif, args.profile)
    except (ValueError, KeyError) as exc:
        raise CliError(str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - e.g. an unusable CONFIGS file
        from simworker.configs import ConfigFileError

        if isinstance(exc, ConfigFileError):
            raise CliError(f"{args.configs}: {exc}") from None
        raise
    print(f"wrote {args.out} and {gif}: SD {100 * sd:.2f} cm ({'stable' if sd < 0.01 else 'unstable'})")
    return 0


def _ms(x) -> str:
    return "-" if x is None else f"{1e3 * x:.1f}"


def format_status(prefix: str, workers: list[dict], clients: list[dict], runs: list[dict] = ()) -> str:
    lines = [f"{prefix}: {len(workers)} workers, {len(clients)} pool clients", ""]
    head = (f"{'worker':<34} {'jobs':>7} {'errors':>6} {'labels/s':>9} {'p50 ms':>7} {'p95 ms':>7} "
            f"{'busy':>5} {'queue':>5} {'assets h/m':>10} {'uptime':>8}")
    lines.append(head)
    for w in workers:
        lines.append(
            f"{w['worker_id']:<34} {w['jobs']:>7} {w['errors']:>6} {w['labels_per_s']:>9.1f} "
            f"{_ms(w['latency_p50_s']):>7} {_ms(w['latency_p95_s']):>7} {100 * w['busy_fraction']:>4.0f}% "
            f"{w['queue_depth']:>5} {w['asset_hits']:>5}/{w['asset_misses']:<4} {w['uptime_s']:>7.0f}s")
    if clients:
        lines += ["", f"{'client':<34} {'workers':>7} {'queue':>7} {'in flight':>9} {'done':>8} {'failed':>6} "
                      f"{'retries':>7} {'labels/s':>9}"]
        for c in clients:
            lines.append(f"{c['client_id']:<34} {c['workers']:>7} {c['queue_depth']:>7} {c['in_flight_batches']:>9} "
                         f"{c['done']:>8} {c['failed']:>6} {c['retries']:>7} {c['labels_per_s']:>9.1f}")
    if runs:
        lines += ["", f"{'training':<34} {'step':>7} {'stage':>7} {'loss':>9} {'DeepSim AE mm':>14} {'waited':>7}"]
        for r in runs:
            fmt = lambda k, f: format(r[k], f) if isinstance(r.get(k), (int, float)) else "-"  # noqa: E731
            lines.append(f"{r['run_id']:<34} {fmt('step', 'd'):>7} {r.get('stage', '-'):>7} {fmt('loss', '.4g'):>9} "
                         f"{fmt('deepsim_ae_mm', '.2f'):>14} {fmt('waited_fraction', '.1%'):>7}")
    return "\n".join(lines)


def cmd_show(args) -> int:
    from .objects import list_objects
    from .show import show

    objects = []
    for name in args.object or []:
        objects += list_objects() if name == "all" else [name]
    try:
        show("procedural" if args.hand and not args.mano else ("mano" if args.hand else None), args.pose, objects,
             args.out, args.width, args.height, args.seed, args.mano)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        raise CliError(str(exc).strip("'\"")) from None
    print(f"wrote {args.out}")
    return 0


def _pool_options(args, **over):
    from .pool import PoolOptions

    return PoolOptions(namespace=args.namespace, connect=args.connect or [], zenoh_config=args.zenoh_config,
                       local_workers=args.local_workers or 0, connect_timeout_s=args.connect_timeout,
                       cache_dir=getattr(args, "cache_dir", None), **over)


def cmd_synth(args) -> int:
    from tqdm import tqdm

    from protocol import get_profile

    from .data.synth import DEFAULT_OBJECTS, TEST_FRACTION, VIEWS, generate
    from .hand import load_hand
    from .pool import PoolError, SimPool

    _check_transport(args)
    if args.num < 1:
        raise CliError("--num must be at least 1")
    test_fraction = TEST_FRACTION if args.test_fraction is None else args.test_fraction
    if not 0.0 <= test_fraction <= 1.0:
        raise CliError(f"--test-fraction must be in [0, 1], got {test_fraction}")
    if args.views not in VIEWS:
        raise CliError(f"--views must be one of {', '.join(VIEWS)}, got {args.views!r}")
    objects = args.objects or DEFAULT_OBJECTS
    try:
        from .objects import load_object

        for name in objects:
            load_object(name)
        profile = get_profile(args.profile)
    except KeyError as exc:
        raise CliError(str(exc.args[0])) from None
    import torch

    torch.set_num_threads(1)  # the simulation workers need the other cores
    hand = load_hand("procedural")
    t0 = time.perf_counter()
    with SimPool(_pool_options(args)) as pool, tqdm(total=args.num, unit="sample", desc="synth", file=sys.stderr,
                                                   disable=args.quiet or None) as bar:
        try:
            m = generate(Path(args.out), args.num, args.seed, args.image_size, pool, hand, profile, objects,
                         chunk=args.chunk, progress=bar.update, test_fraction=test_fraction, views=args.views)
        except (PoolError, ValueError) as exc:
            raise CliError(str(exc)) from None
    if not args.quiet:
        hist = " ".join(f"<{e}:{c}" for e, c in zip(m["sd_histogram"]["edges_m"][1:], m["sd_histogram"]["counts"]))
        print(f"{args.num} samples in {args.out} ({m['last_run']['generated']} generated in "
              f"{time.perf_counter() - t0:.1f} s): stable {m['stable_fraction']:.1%}, kinds {m['kinds']}, "
              f"train {len(m['splits']['train'])}, test {len(m['splits']['test'])} "
              f"(+{len(m['test_excluded_unstable'])} unstable left out); SD histogram (m) {hist}")
    return 0


def cmd_show_data(args) -> int:
    from .data.synth import SyntheticDataset
    from .data.sheet import contact_sheet

    try:
        ds = SyntheticDataset(args.data, args.split)
    except (FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from None
    contact_sheet([ds[i] for i in range(min(args.num, len(ds)))], args.out, columns=args.columns)
    print(f"wrote {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="trainer", description="DeepSimHO trainer.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("label", help="label CONFIGS.npz through the simulation pool")
    p.add_argument("configs", metavar="CONFIGS.npz")
    p.add_argument("--out", required=True, metavar="RESULTS.npz")
    _add_transport_args(p)
    p.add_argument("--profile", default="deepsimho-v1")
    p.add_argument("--batch-size", type=int, default=16, help="most jobs per message (default 16)")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="query timeout per batch (s)")
    p.add_argument("--no-worker-timeout", type=float, default=60.0, metavar="S",
                   help="fail when no worker is available for this long (s)")
    p.add_argument("--cache-dir", type=Path, default=None, help="decomposition cache for local workers")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_label)

    p = sub.add_parser("show", help="render the hand model and/or objects to a PNG")
    p.add_argument("--hand", action="store_true", help="show the hand (the procedural hand, or MANO with --mano)")
    p.add_argument("--mano", metavar="DIR", help="folder with MANO_RIGHT.pkl")
    p.add_argument("--pose", default="rest", help="rest, random or fist")
    p.add_argument("--object", action="append", metavar="NAME", help="YCB name or id, or 'all'; repeatable")
    p.add_argument("--out", required=True, metavar="FILE.png")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("synth", help="generate the synthetic data set (rendered, labelled by the pool)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--num", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--objects", nargs="+", metavar="NAME", help="YCB names (default: ten quick-to-decompose ones)")
    p.add_argument("--profile", default="deepsimho-v1")
    p.add_argument("--chunk", type=int, default=32, help="samples generated, labelled and written together")
    p.add_argument("--test-fraction", type=float, default=None,
                   help="share of samples in the test split (default: the generator's TEST_FRACTION; "
                        "1: a held-out test set)")
    p.add_argument("--views", default="any",
                   help="object orientations: any (uniform on SO(3), the default) or upright (a camera circling an "
                        "upright object, seen from above)")
    p.add_argument("--cache-dir", type=Path, default=None, help="decomposition cache for local workers")
    _add_transport_args(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("show-data", help="contact sheet of samples with projected joints and object corners")
    p.add_argument("data", metavar="DIR")
    p.add_argument("--out", required=True, metavar="FILE.png")
    p.add_argument("--split", default="train")
    p.add_argument("--num", type=int, default=16)
    p.add_argument("--columns", type=int, default=4)
    p.set_defaults(func=cmd_show_data)

    p = sub.add_parser("train", help="train the base network and DeepSim (Algorithm 1)")
    p.add_argument("--config", required=True, help="a named configuration (synthetic-cpu, dexycb, ho3d) or a JSON/YAML file")
    p.add_argument("overrides", nargs="*", metavar="section.key=value")
    p.add_argument("--no-resume", action="store_true", help="start over even if out_dir has a checkpoint")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="print the paper's table for a checkpoint or a predictions file")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="FILE")
    src.add_argument("--predictions", metavar="FILE")
    p.add_argument("--data", metavar="DIR", help="the data set (default: the checkpoint's)")
    p.add_argument("--split", default=None, help="default: the configuration's test split")
    p.add_argument("--json", metavar="FILE", help="write the table as JSON (default: next to the checkpoint)")
    p.add_argument("--save-predictions", metavar="FILE")
    p.add_argument("--name", default=None, help="row name in the table")
    _add_transport_args(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("demo", help="the main job on the embedded default: synth, train with DeepSim, evaluate")
    p.add_argument("--out", default="out/demo", metavar="DIR")
    p.add_argument("--data", default="out/demo/synth", metavar="DIR")
    p.add_argument("--num", type=int, default=240, help="synthetic samples (default 240)")
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--scale", type=float, default=float(os.environ.get("DEEPSIMHO_DEMO_SCALE", "1")),
                   help="multiplies the data set size and every step count (default 1, or $DEEPSIMHO_DEMO_SCALE)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--label-cache", default=None, metavar="FILE")
    _add_transport_args(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("render", help="a configuration before and after simulation, as PNG and GIF")
    p.add_argument("configs", metavar="CONFIGS.npz")
    p.add_argument("--index", type=int, required=True)
    p.add_argument("--out", required=True, metavar="FILE.png")
    p.add_argument("--gif", default=None, metavar="FILE.gif", help="default: next to --out")
    p.add_argument("--profile", default="deepsimho-v1")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("status", help="print the live pool: workers and clients")
    _add_transport_args(p, local=False)
    p.add_argument("--timeout", type=float, default=2.0, metavar="S")
    p.add_argument("--json", action="store_true", help="print the raw JSON")
    p.set_defaults(func=cmd_status)
    return parser


def main(argv: list[str] | None = None) -> int:
    from simworker.transport import ConnectError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConnectError as exc:
        print(f"trainer: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except CliError as exc:
        print(f"trainer: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
