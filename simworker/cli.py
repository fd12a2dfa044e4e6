"""The ``simworker`` command line."""

from __future__ import annotations

import argparse
import collections
import functools
import sys
import time
from pathlib import Path

from protocol import DEFAULT_PROFILE_NAME, get_profile, profile_names
from protocol.profile import ENGINE_MUJOCO

from . import __version__
from .clihelp import HelpFormatter

EXIT_USAGE = 2


class CliError(Exception):
    """One line for the user; the command exits with status 2."""


def _profile(name: str):
    try:
        return get_profile(name)
    except KeyError as exc:
        raise CliError(exc.args[0]) from None


def _load(path: str):
    from .configs import ConfigFileError, load_configs

    try:
        return load_configs(path)
    except ConfigFileError as exc:
        raise CliError(f"{path}: {exc}") from None


def cmd_simulate(args) -> int:
    from tqdm import tqdm

    from .batch import make_simulator, simulate_configs
    from .objects import ObjectMeshError
    from .results import save_results
    from .warp_backend import WarpUnavailable

    profile = _profile(args.profile)
    if args.procs < 1:
        raise CliError("--procs must be at least 1")
    if profile.engine != ENGINE_MUJOCO:
        from .warp_backend import load_warp

        try:
            load_warp()  # before anything is decomposed or simulated
        except WarpUnavailable as exc:
            raise CliError(f"--profile {profile.name}: {exc}") from None
    batch = _load(args.configs)
    sim = make_simulator(batch, args.cache_dir)
    t0 = time.perf_counter()
    try:
        obj = sim.prepared_object(profile, batch.object.hash)
        if not args.quiet and obj.pieces_source == "coacd":
            print(f"decomposed the object into {obj.n_pieces} convex pieces with CoACD in "
                  f"{time.perf_counter() - t0:.1f} s (cached for next time)", file=sys.stderr)
    except ObjectMeshError:
        pass  # every row reports it
    t0 = time.perf_counter()
    tqdm.monitor_interval = 0  # no monitor thread: worker processes may be forked
    with tqdm(total=len(batch), unit="cfg", desc="simulate", disable=args.quiet or None, file=sys.stderr) as bar:
        try:
            results = simulate_configs(batch, profile, procs=args.procs, cache_dir=args.cache_dir,
                                       progress=bar.update, simulator=sim, device=args.device)
        except WarpUnavailable as exc:  # a warp profile without the warp extra
            raise CliError(f"--profile {profile.name}: {exc}") from None
    wall = time.perf_counter() - t0
    save_results(args.out, results, profile)
    if not args.quiet:
        counts = collections.Counter(r.status for r in results)
        ok = [r for r in results if r.status == "ok"]
        stable = sum(r.stable for r in ok)
        print(
            f"{len(results)} configurations in {wall:.2f} s ({len(results) / wall:.1f} labels/s, {args.procs} procs), "
            f"profile {profile.name} [{profile.hash}]: "
            + ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))
            + f"; stable {stable} of {len(ok)} ok -> {args.out}"
        )
        for i, r in enumerate(results):
            if r.status != "ok":
                print(f"  row {i}: {r.status}: {r.error}")
    return 0


def cmd_export_scene(args) -> int:
    from .batch import make_simulator
    from .objects import ObjectMeshError
    from .scene import export_scene

    profile = _profile(args.profile)
    batch = _load(args.configs)
    if not 0 <= args.index < len(batch):
        raise CliError(f"--index {args.index} out of range: the file has {len(batch)} configurations")
    sim = make_simulator(batch, args.cache_dir)
    try:
        scene = sim.export_scene(batch.job(args.index, profile))
    except (ValueError, ObjectMeshError) as exc:
        raise CliError(f"row {args.index} cannot be exported: {exc}") from None
    path = export_scene(scene, Path(args.out))
    print(f"wrote {path} ({len(scene.assets)} meshes); view it with: python -m mujoco.viewer --mjcf {path}")
    return 0


def cmd_report(args) -> int:
    import json

    from .report import format_metrics, physics_metrics
    from .results import load_results

    try:
        results = load_results(args.results)
    except (OSError, ValueError, KeyError) as exc:
        raise CliError(f"{args.results}: not a RESULTS.npz ({exc.__class__.__name__})") from None
    m = physics_metrics(results)
    print(f"{args.results}: profile {results['profile']} [{results['profile_hash']}], {results['simulator']}")
    print(format_metrics(m))
    if args.json:
        Path(args.json).write_text(json.dumps(m, indent=2) + "\n")
    return 0


def cmd_serve(args) -> int:
    from protocol.keys import check_name

    from .serve import ServeOptions, serve_main

    try:
        check_name(args.namespace)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.procs < 0:
        raise CliError("--procs must be at least 1 (or 0: one per usable CPU)")
    if args.procs == 0:
        from .cpus import available_cpus

        procs = available_cpus()  # the CPUs it may run on, within the container's CPU quota
    else:
        procs = args.procs
    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise CliError(f"--zenoh-config {args.zenoh_config}: no such file")
    if args.backend == "warp":
        if args.procs != 1:
            raise CliError("--backend warp runs one worker per device (it simulates a whole batch at once): "
                           "leave --procs at 1")
        if args.max_worlds is not None and args.max_worlds < 1:
            raise CliError("--max-worlds must be at least 1")
        from .warp_backend import WarpUnavailable, load_warp

        try:
            load_warp()  # a missing extra is a usage error, said before anything connects
        except WarpUnavailable as exc:
            raise CliError(str(exc)) from None
    elif args.device is not None or args.max_worlds is not None:
        raise CliError("--device and --max-worlds are options of --backend warp")
    return serve_main(ServeOptions(connect=args.connect or [], namespace=args.namespace,
                                   zenoh_config=args.zenoh_config, procs=procs, cache_dir=args.cache_dir,
                                   asset_timeout_s=args.asset_timeout, connect_timeout_s=args.connect_timeout,
                                   parent_pid=args.parent_pid, nice=args.nice, backend=args.backend,
                                   device=args.device, max_worlds=args.max_worlds))


def _mesh_of(path: str):
    """An object mesh from CONFIGS.npz (its obj_verts/obj_faces) or a mesh file, exactly as given:
    the decomposition cache is keyed by the exact vertex and face arrays."""
    import numpy as np
    import trimesh

    from protocol import ObjectMesh

    if path.endswith(".npz"):
        return _load(path).object
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file
        raise CliError(f"{path}: not a readable mesh ({exc.__class__.__name__}: {exc})") from None
    return ObjectMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), Path(path).stem)


def cmd_decompose(args) -> int:
    from .objects import ObjectMeshError, check_object_mesh
    from .decompose import convex_pieces, decomposition_key

    profile = _profile(args.profile)
    for path in args.meshes:
        mesh = _mesh_of(path)
        try:
            faces = check_object_mesh(mesh.verts, mesh.faces, path)
        except ObjectMeshError as exc:
            raise CliError(str(exc)) from None
        t0 = time.perf_counter()
        pieces, source = convex_pieces(mesh.verts, faces, mesh.hash, profile.decomposition, args.cache_dir)
        key = decomposition_key(mesh.hash, profile.decomposition) if source != "convex" else "-"
        print(f"{path}: {len(pieces)} convex pieces ({source}, {time.perf_counter() - t0:.1f} s), "
              f"mesh {mesh.hash}, cache key {key}")
    return 0


def cmd_ping(args) -> int:
    """Exit 0 when at least one worker (on this host, with --this-host) answers its stats query."""
    import json
    import socket

    from protocol import Keys

    from .transport import ConnectError, open_session

    try:
        session = open_session("client", args.connect or [], (), args.zenoh_config, retry_s=args.timeout)
    except ConnectError as exc:
        raise CliError(str(exc)) from None
    try:
        answers = []
        for reply in session.get(Keys(args.namespace).all_workers_stats, timeout=args.timeout):
            if reply.ok is not None:
                answers.append(json.loads(reply.ok.payload.to_bytes()))
    finally:
        session.close()
    if args.this_host:
        answers = [a for a in answers if a.get("host") == socket.gethostname()]
    where = " on this host" if args.this_host else ""
    print(f"{len(answers)} workers answering{where}: {', '.join(a['worker_id'] for a in answers) or '-'}")
    return 0 if answers else 1


def cmd_router(args) -> int:
    """A Zenoh router in this process, until SIGTERM/SIGINT: what ``eclipse/zenoh`` runs in compose, for
    machines without Docker and for the tests. ``--config`` is a router JSON5 config (deploy/zenoh/*.json5);
    ``--listen`` endpoints replace its listen endpoints and ``--connect`` ones join another router (a mesh)."""
    import signal
    import threading

    import zenoh

    from .transport import ConnectError, make_config

    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if not (args.config or args.listen):
        raise CliError("give --listen ENDPOINT or --config FILE: a router must listen somewhere")
    try:
        config = make_config("router", args.connect or (), args.listen or (), args.config)
        session = zenoh.open(config)
    except (zenoh.ZError, ValueError, ConnectError) as exc:
        raise CliError(f"cannot start the router: {str(exc).split(' at ')[0]}") from None
    where = ", ".join(args.listen or []) or f"the endpoints of {args.config}"
    print(f"router listening on {where}" + (f", joined to {', '.join(args.connect)}" if args.connect else ""),
          flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


def cmd_profiles(args) -> int:
    for name in profile_names():
        p = get_profile(name)
        print(f"{name}\t{p.hash}\thand_geometry={p.hand_geometry}\t{p.n_steps} x {p.timestep_s} s\tengine={p.engine}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="simworker", description="DeepSimHO stability labelling with MuJoCo.")
    parser.add_argument("--version", action="version", version=f"%(prog)s (deepsimho) {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser = functools.partial(sub.add_parser, formatter_class=HelpFormatter)
    cache_help = "decomposition cache directory (default: $DEEPSIMHO_CACHE_DIR or ~/.cache/deepsimho)"

    p = sub.add_parser("simulate", help="simulate every configuration of CONFIGS.npz")
    p.add_argument("configs", metavar="CONFIGS.npz", help="configurations of one hand topology and one object")
    p.add_argument("--out", required=True, metavar="RESULTS.npz", help="where the results go")
    p.add_argument("--profile", default=DEFAULT_PROFILE_NAME, metavar="NAME",
                   help=f"simulation profile, one of {', '.join(profile_names())} (default: %(default)s)")
    p.add_argument("--procs", type=int, default=1, help="worker processes (a mujoco-warp profile runs in one)")
    p.add_argument("--device", default=None, help="Warp device for a mujoco-warp profile, e.g. cuda:0 or cpu "
                                                  "(default: the first GPU, else the CPU)")
    p.add_argument("--cache-dir", type=Path, default=None, help=cache_help)
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("export-scene", help="write one configuration as MJCF plus meshes")
    p.add_argument("configs", metavar="CONFIGS.npz", help="configurations of one hand topology and one object")
    p.add_argument("--index", type=int, required=True, help="which configuration")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for scene.xml and its meshes")
    p.add_argument("--profile", default=DEFAULT_PROFILE_NAME, metavar="NAME",
                   help=f"simulation profile, one of {', '.join(profile_names())} (default: %(default)s)")
    p.add_argument("--cache-dir", type=Path, default=None, help=cache_help)
    p.set_defaults(func=cmd_export_scene)

    p = sub.add_parser("serve", help="serve simulation jobs over Zenoh")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint of a router (or the trainer), e.g. tcp/10.0.0.5:7447; repeatable")
    p.add_argument("--procs", type=int, default=1,
                   help="worker processes (0: one per CPU it may use, within the cgroup's CPU quota)")
    p.add_argument("--namespace", default="default", help="key namespace: deepsimho/<NS>/...")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (user/password, TLS, ...)")
    p.add_argument("--cache-dir", type=Path, default=None, help=cache_help)
    p.add_argument("--asset-timeout", type=float, default=10.0, metavar="S", help="asset fetch timeout (s)")
    p.add_argument("--connect-timeout", type=float, default=120.0, metavar="S",
                   help="keep trying to reach the router for this long at start (s)")
    p.add_argument("--nice", type=int, default=0, help="lower the workers' CPU priority by this much (0-19)")
    p.add_argument("--backend", choices=("mujoco", "warp"), default="mujoco",
                   help="mujoco: CPU MuJoCo, one job at a time; warp: MuJoCo Warp, a batch of configurations in "
                        "parallel worlds on a GPU, for the deepsimho-v1-warp profile (needs the warp extra: "
                        "pip install 'deepsimho[warp]'; other profiles still run on the CPU)")
    p.add_argument("--device", default=None, help="Warp device for --backend warp, e.g. cuda:1 or cpu "
                                                  "(default: the first GPU, else the CPU)")
    p.add_argument("--max-worlds", type=int, default=None, metavar="N",
                   help="--backend warp: worlds per device batch (default: 256 on a GPU, 32 on the CPU)")
    p.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("ping", help="check that workers answer (exit status 1 if none): a health check")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh router endpoint; repeatable")
    p.add_argument("--namespace", default="default", help="key namespace: deepsimho/<NS>/...")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (user/password, TLS, ...)")
    p.add_argument("--this-host", action="store_true", help="only workers running on this host count")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="how long to wait for answers (s)")
    p.set_defaults(func=cmd_ping)

    p = sub.add_parser("router", help="run a Zenoh router in this process (what compose's router service runs)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="where workers and trainers connect, e.g. tcp/127.0.0.1:7447; repeatable")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to join (a router mesh); repeatable")
    p.add_argument("--config", metavar="FILE", help="a Zenoh router JSON5 config (credentials, access control, TLS)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("decompose", help="decompose object meshes with CoACD into the cache, ahead of time")
    p.add_argument("meshes", nargs="+", metavar="MESH", help="mesh files (OBJ, STL, PLY, ...) or CONFIGS.npz files")
    p.add_argument("--profile", default=DEFAULT_PROFILE_NAME, metavar="NAME",
                   help="simulation profile whose decomposition parameters are used (default: %(default)s)")
    p.add_argument("--cache-dir", type=Path, default=None, help=cache_help)
    p.set_defaults(func=cmd_decompose)

    p = sub.add_parser("report", help="print the paper's physics metrics (CP, PD, SD, SR) of RESULTS.npz")
    p.add_argument("results", metavar="RESULTS.npz", help="results written by simworker simulate or trainer label")
    p.add_argument("--json", metavar="FILE", help="also write the metrics as JSON")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("profiles", help="list the simulation profiles and their hashes")
    p.set_defaults(func=cmd_profiles)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CliError as exc:
        print(f"simworker: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
