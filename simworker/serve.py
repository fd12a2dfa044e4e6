"""``simworker serve``: stateless workers answering job batches over Zenoh.

Each worker process is a Zenoh client with its own keys (``protocol.keys``): a queryable for job
batches, a queryable for its statistics, and a liveliness token by which pool clients discover it.
It fetches the assets a job references by content hash from whoever serves them and keeps them (and
the object decompositions, on disk) for later jobs.

With ``--procs N`` a supervisor process (which opens no Zenoh session) starts N workers with
``spawn``, restarts any that die, and on SIGTERM/SIGINT asks them to stop. A stopping worker first
withdraws its liveliness token and its queryable so that no new work reaches it, finishes the batch
it is simulating, answers the batches still queued with a retryable error (callers resend them at
once elsewhere), and closes its session.

With ``--backend warp`` the worker is one process holding a MuJoCo Warp device
(:mod:`simworker.warp_backend`): it hands each request's jobs to the device as one batch of parallel
worlds, and its stats ask pool clients for larger batches and more of them in flight.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import queue
import re
import secrets
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol import DEFAULT_NAMESPACE, Keys, error_to_wire, packb

log = logging.getLogger("simworker.serve")

# Requests waiting beyond this many are refused with a retryable error instead of queued.
MAX_QUEUED_REQUESTS = 64
POLL_S = 0.2


@dataclass
class ServeOptions:
    connect: list[str] = field(default_factory=list)
    namespace: str = DEFAULT_NAMESPACE
    zenoh_config: str | None = None
    procs: int = 1
    cache_dir: Path | None = None
    asset_timeout_s: float = 10.0
    connect_timeout_s: float = 120.0
    parent_pid: int | None = None  # stop when this process is gone (local mode)
    nice: int = 0  # added niceness: local workers yield the CPU to the trainer they serve
    backend: str = "mujoco"  # or "warp": MuJoCo Warp profiles in parallel worlds (simworker.warp_backend)
    device: str | None = None  # the Warp device (default: the first GPU, else the CPU)
    max_worlds: int | None = None  # worlds per device batch (warp; default 256 on a GPU)


def _setup_logging() -> None:
    level = os.environ.get("DEEPSIMHO_LOG_LEVEL", "INFO").upper()
    logging.basicConfig(level=getattr(logging, level, logging.INFO),
                        format="%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s")


def make_worker_id(login: str | None = None) -> str:
    """``<host>-<pid>-<hex>``; on a mesh with logins, ``<login>.<host>-<pid>-<hex>``: a secure router that
    binds each login to the ids it begins (deploy/zenoh/router-secure.json5) makes the prefix proof of who
    answers (docs/operations.md, "Identity")."""
    prefix = f"{login_chunk(login)}." if login else ""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:min(40, 50 - len(prefix))] or "host"
    return f"{prefix}{host}-{os.getpid()}-{secrets.token_hex(2)}"


def login_chunk(login: str) -> str:
    """A login as the first part of a worker id: letters, digits, '_' and '-' (a '.' ends it), 20 at most."""
    return re.sub(r"[^A-Za-z0-9_\-]", "-", login)[:20]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _install_stop_handlers(stop: threading.Event) -> None:
    def handler(signum, frame):
        if stop.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


# Batches in flight a pool client may keep on a GPU worker: one simulating, the rest decoded and
# queued, so that the device never waits for the network.
WARP_MAX_IN_FLIGHT = 4


def make_worker_simulator(opts: ServeOptions):
    """The worker's simulator and its WorkerStats arguments; raises WarpUnavailable (a RuntimeError)
    for ``--backend warp`` without MuJoCo Warp."""
    if opts.backend == "warp":
        from .warp_backend import WarpSimulator

        sim = WarpSimulator(opts.cache_dir, device=opts.device, max_worlds=opts.max_worlds)
        log.info("warp backend: %s, up to %d worlds per batch", sim.simulator, sim.max_worlds)
        return sim, dict(simulator=sim.simulator, backend="warp", max_batch=sim.max_worlds,
                         max_in_flight=WARP_MAX_IN_FLIGHT)
    from .engine import SIMULATOR, Simulator

    return Simulator(opts.cache_dir), dict(simulator=SIMULATOR)


def worker_main(opts: ServeOptions, watch_parent: bool = False) -> int:
    """Run one worker until SIGTERM/SIGINT (or until its parent is gone). Returns the exit status."""
    import zenoh

    from .service import JobService
    from .stats import WorkerStats
    from .transport import ConnectError, login_of, open_session

    _setup_logging()
    # Zenoh hands queries to a Python callback thread; with the default 5 ms GIL switch interval
    # that thread can wait that long behind the simulating main thread before it sees a query.
    sys.setswitchinterval(0.0005)
    if opts.nice:
        os.nice(opts.nice)
    stop = threading.Event()
    _install_stop_handlers(stop)
    parent = os.getppid() if watch_parent else opts.parent_pid

    try:
        simulator, stats_args = make_worker_simulator(opts)
    except RuntimeError as exc:  # WarpUnavailable: the extra is missing or the device is not there
        log.error("%s", exc)
        print(f"simworker: error: {exc}", file=sys.stderr)
        return 2
    keys = Keys(opts.namespace)
    try:
        wid = make_worker_id(login_of(opts.zenoh_config))
    except ConnectError as exc:
        log.error("%s", exc)
        print(f"simworker: error: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_session("client", opts.connect, (), opts.zenoh_config, retry_s=opts.connect_timeout_s)
    except ConnectError as exc:
        log.error("%s", exc)
        print(f"simworker: error: {exc}", file=sys.stderr)
        return 2
    stats = WorkerStats(wid, **stats_args)

    def fetch_asset(h: str) -> bytes | None:
        for reply in session.get(keys.asset(h), timeout=opts.asset_timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    service = JobService(simulator, fetch_asset, stats)
    jobs_key = keys.worker_jobs(wid)
    retry_later = packb(error_to_wire("worker is shutting down or overloaded; send it elsewhere", retry=True))
    inbox: queue.Queue = queue.Queue()

    def on_query(q) -> None:
        if stop.is_set() or inbox.qsize() >= MAX_QUEUED_REQUESTS:
            with q:
                q.reply_err(retry_later)
            return
        inbox.put((time.monotonic(), q))
        stats.queue_depth = inbox.qsize()

    stats_key = keys.worker_stats(wid)

    def on_stats(q) -> None:
        with q:  # reply on our own concrete key: replies on one key would be merged into one
            q.reply(stats_key, json.dumps(stats.snapshot()), encoding=zenoh.Encoding.APPLICATION_JSON)

    jobs_q = session.declare_queryable(jobs_key, on_query)
    stats_q = session.declare_queryable(stats_key, on_stats)
    token = session.liveliness().declare_token(keys.worker_alive(wid))  # last: now it can be found
    log.info("worker %s serving %s (%s)", wid, jobs_key, ", ".join(opts.connect) or "default Zenoh config")

    try:
        while not stop.is_set():
            try:
                arrived, q = inbox.get(timeout=POLL_S)
            except queue.Empty:
                if parent and not _pid_alive(parent) or (watch_parent and os.getppid() != parent):
                    log.info("parent process %s is gone; stopping", parent)
                    stop.set()
                continue
            stats.queue_depth = inbox.qsize()
            with q:
                ok, reply = service.handle(q.payload.to_bytes() if q.payload is not None else b"", arrived)
                if ok:
                    q.reply(jobs_key, reply)
                else:
                    q.reply_err(reply)
    finally:
        token.undeclare()
        jobs_q.undeclare()
        drained = 0
        while True:
            try:
                _, q = inbox.get_nowait()
            except queue.Empty:
                break
            with q:
                q.reply_err(retry_later)
            drained += 1
        stats_q.undeclare()
        session.close()
        log.info("worker %s stopped after %d jobs (%d queued requests handed back)", wid, stats.jobs, drained)
    return 0


def _child(opts: ServeOptions) -> None:
    sys.exit(worker_main(opts, watch_parent=True))


def serve_main(opts: ServeOptions) -> int:
    """``simworker serve``: one worker in this process, or a supervisor of ``opts.procs`` workers."""
    if opts.procs <= 1:
        return worker_main(opts)
    _setup_logging()
    stop = threading.Event()
    _install_stop_handlers(stop)
    ctx = multiprocessing.get_context("spawn")  # never fork: workers open Zenoh sessions

    def start():
        p = ctx.Process(target=_child, args=(opts,), daemon=False)
        p.start()
        return p, time.monotonic()

    children = [start() for _ in range(opts.procs)]
    status = 0
    log.info("supervising %d workers: %s", opts.procs, ", ".join(str(p.pid) for p, _ in children))
    try:
        while not stop.wait(POLL_S):
            if opts.parent_pid and not _pid_alive(opts.parent_pid):
                log.info("parent process %s is gone; stopping", opts.parent_pid)
                break
            for i, (p, started) in enumerate(children):
                if p.is_alive():
                    continue
                if p.exitcode == 2:  # it could not connect: restarting would not help
                    log.error("worker %s could not start (status 2); stopping", p.pid)
                    status = 2
                    stop.set()
                    break
                log.warning("worker %s exited with status %s; restarting", p.pid, p.exitcode)
                if time.monotonic() - started < 5.0:
                    time.sleep(2.0)  # crash loop: do not spin
                children[i] = start()
    finally:
        for p, _ in children:
            if p.is_alive():
                os.kill(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 60.0
        for p, _ in children:
            p.join(max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join()
    return status
