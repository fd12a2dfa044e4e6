"""The secure router configs of deploy/zenoh: user/password, access control, TLS, with real sessions."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from protocol import DEEPSIMHO_V1, PROTOCOL_VERSION, Keys, packb
from simworker.transport import PASSWORD_FILE_ENV, USER_ENV, free_loopback_endpoint, make_config
from trainer.labels.pool import PoolOptions, SimPool
from zenoh_helpers import WorkerProcess, cube_workload, wait_until

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
pytestmark = pytest.mark.timeout(180)


def render(name: str, out: Path, **replace: str) -> Path:
    """A deploy config with its machine-specific paths and endpoints replaced for this test."""
    text = (DEPLOY / "zenoh" / name).read_text()
    for old, new in replace.items():
        assert old in text, f"{old!r} not in {name}"
        text = text.replace(old, new)
    path = out / name
    path.write_text(text)
    return path


@pytest.fixture
def credentials(tmp_path):
    path = tmp_path / "credentials.txt"
    path.write_text((DEPLOY / "zenoh" / "credentials.example.txt").read_text())
    return path


@pytest.fixture
def secure_router(tmp_path, credentials):
    ep = free_loopback_endpoint()
    cfg = render("router-secure.json5", tmp_path, **{"tcp/[::]:7447": ep, "/run/secrets/zenoh-credentials.txt": str(credentials)})
    router = zenoh.open(zenoh.Config.from_file(str(cfg)))
    yield ep
    router.close()


def client_cfg(tmp_path, user="worker", password="change-me-worker", name="client-secure.json5", **replace):
    """A client config of deploy/zenoh with a user and password written in (the deployed clients take them
    from DEEPSIMHO_ZENOH_USER and DEEPSIMHO_ZENOH_PASSWORD_FILE instead; tested below)."""
    out = tmp_path / f"{user}-{password}"
    out.mkdir(exist_ok=True)
    auth = f'    auth: {{ usrpwd: {{ user: "{user}", password: "{password}" }} }},\n'
    path = render(name, out, **replace)
    text = path.read_text()
    if "  transport: {\n" in text:
        text = text.replace("  transport: {\n", "  transport: {\n" + auth, 1)
    else:
        text = text.replace("  transport: { shared_memory: { enabled: false } },\n",
                            "  transport: {\n    shared_memory: { enabled: false },\n" + auth + "  },\n", 1)
    assert auth in text
    path.write_text(text)
    return path


def session(endpoint, tmp_path, user, password=None):
    return zenoh.open(make_config("client", [endpoint], (), str(client_cfg(tmp_path, user, password or f"change-me-{user}"))))


def test_wrong_password_cannot_connect(secure_router, tmp_path):
    bad = client_cfg(tmp_path, password="wrong")
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config("client", [secure_router], (), str(bad)))
    unknown = client_cfg(tmp_path, user="mallory", password="change-me-worker")
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config("client", [secure_router], (), str(unknown)))
    # A worker with the wrong password says so in one line and exits with status 2.
    p = subprocess.run([sys.executable, "-m", "simworker", "serve", "--connect", secure_router, "--zenoh-config",
                        str(bad), "--connect-timeout", "1"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert "simworker: error: could not open a Zenoh client session" in p.stderr


def test_keys_outside_the_namespace_are_denied(secure_router, tmp_path):
    a = session(secure_router, tmp_path, "trainer")
    b = session(secure_router, tmp_path, "observer")
    inside, elsewhere = "deepsimho/default/train/r/metrics", "deepsimho/elsewhere/train/r/metrics"
    try:
        got = []
        subs = [b.declare_subscriber(k, lambda s: got.append(str(s.key_expr))) for k in (inside, "other/probe", elsewhere)]
        q = b.declare_queryable("other/answer", lambda query: query.reply("other/answer", b"leak"))
        time.sleep(0.5)
        for k in (inside, "other/probe", elsewhere):
            a.put(k, b"x")
        replies = list(a.get("other/answer", timeout=1.0))
        wait_until(lambda: got, 5, "the put inside the namespace")
        time.sleep(0.5)
        assert got == [inside]
        assert not [r for r in replies if r.ok is not None]
        for s in subs:
            s.undeclare()
        q.undeclare()
    finally:
        a.close()
        b.close()


def _round_trip(endpoint, trainer_cfg, worker_cfg, tmp_path):
    batch = cube_workload(12)
    w = WorkerProcess(endpoint, "default", tmp_path, "--zenoh-config", str(worker_cfg))
    try:
        with SimPool(PoolOptions(connect=[endpoint], zenoh_config=str(trainer_cfg), batch_size=4)) as pool:
            pool.add_assets(batch.topology, batch.object)
            pool.wait_for_workers(1, 60)
            got = pool.map(batch.jobs(DEEPSIMHO_V1))
    finally:
        assert w.stop() == 0, w.log()
    assert [r.status for r in got] == ["ok"] * 12


def test_pool_works_through_the_secure_router(secure_router, tmp_path):
    _round_trip(secure_router, client_cfg(tmp_path, "trainer", "change-me-trainer"), client_cfg(tmp_path), tmp_path)


def test_pool_works_over_tls_and_refuses_an_unverified_router(tmp_path, credentials):
    certs = tmp_path / "certs"
    subprocess.run([str(DEPLOY / "make-certs.sh"), str(certs), "localhost"], check=True, capture_output=True)
    port = free_loopback_endpoint().rsplit(":", 1)[1]
    ep = f"tls/localhost:{port}"
    cfg = render("router-tls.json5", tmp_path, **{"tls/[::]:7447": ep, "/run/secrets/zenoh-credentials.txt": str(credentials),
                                                  "/etc/zenoh/certs/": f"{certs}/"})
    router = zenoh.open(zenoh.Config.from_file(str(cfg)))
    try:
        tls = {"/etc/zenoh/certs/ca.pem": str(certs / "ca.pem")}
        trainer = client_cfg(tmp_path, "trainer", "change-me-trainer", name="client-tls.json5", **tls)
        worker = client_cfg(tmp_path, name="client-tls.json5", **tls)
        _round_trip(ep, trainer, worker, tmp_path)
        # Without the CA the client cannot verify the router and does not connect.
        plain = client_cfg(tmp_path, "trainer", "change-me-trainer")
        with pytest.raises(zenoh.ZError):
            zenoh.open(make_config("client", [ep], (), str(plain)))
    finally:
        router.close()


def test_both_routers_enforce_the_same_roles():
    acl = [json5_access_control((DEPLOY / "zenoh" / n).read_text()) for n in ("router-secure.json5", "router-tls.json5")]
    assert acl[0] == acl[1]
    assert {u for s in acl[0]["subjects"] for u in s["usernames"]} == {"worker", "trainer", "observer"}
    users = {line.split(":")[0] for line in (DEPLOY / "zenoh" / "credentials.example.txt").read_text().split()}
    assert users == {"worker", "trainer", "observer"}
    for name in ("client-secure.json5", "client-tls.json5"):  # no password in a tracked client config
        cfg = zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))
        assert json.loads(cfg.get_json("transport/auth/usrpwd/password")) is None


def json5_access_control(text: str) -> dict:
    cfg = zenoh.Config.from_json5(text)
    return json.loads(cfg.get_json("access_control"))


def test_a_worker_cannot_publish_training_metrics_or_serve_assets(secure_router, tmp_path):
    trainer = session(secure_router, tmp_path, "trainer")
    observer = session(secure_router, tmp_path, "observer")
    worker = session(secure_router, tmp_path, "worker")
    keys = Keys("default")
    try:
        seen = []
        sub = observer.declare_subscriber(keys.all_train_metrics, lambda s: seen.append(bytes(s.payload.to_bytes())))
        # a worker that serves assets: nobody gets its answer
        fake = worker.declare_queryable(keys.all_assets, lambda q: q.reply(str(q.key_expr), b"poisoned"))
        time.sleep(0.5)
        worker.put(keys.train_metrics("run-1"), b"forged")
        trainer.put(keys.train_metrics("run-1"), b"real")
        other = session(secure_router, tmp_path, "worker")
        asked = [r for r in session_get(other, keys.asset("0" * 16)) if r.ok is not None]
        other.close()
        assert asked == []  # another worker asking for an asset gets nothing from the impostor
        wait_until(lambda: seen, 5, "the trainer's metrics")
        time.sleep(0.5)
        assert seen == [b"real"]  # the forged put never reached the observer
        fake.undeclare()
        sub.undeclare()
    finally:
        for s in (trainer, observer, worker):
            s.close()


def session_get(s, key, timeout=1.0, payload=None):
    return list(s.get(key, timeout=timeout, payload=payload))


def test_an_observer_reads_stats_but_cannot_submit_jobs(secure_router, tmp_path):
    batch = cube_workload(4)
    w = WorkerProcess(secure_router, "default", tmp_path, "--zenoh-config", str(client_cfg(tmp_path)))
    observer = session(secure_router, tmp_path, "observer")
    keys = Keys("default")
    try:
        stats = wait_until(lambda: [json.loads(r.ok.payload.to_bytes()) for r in session_get(observer, keys.all_workers_stats)
                                    if r.ok is not None], 60, "the worker's stats, read by the observer")
        wid = stats[0]["worker_id"]
        job = batch.jobs(DEEPSIMHO_V1)[0]
        payload = packb({"v": PROTOCOL_VERSION, "kind": "jobs", "jobs": [job.to_wire()]})
        replies = session_get(observer, keys.worker_jobs(wid), timeout=3.0, payload=payload)
        assert replies == []  # the query never reached the worker: no result, no error reply
        after = [json.loads(r.ok.payload.to_bytes()) for r in session_get(observer, keys.all_workers_stats)
                 if r.ok is not None]
        assert after[0]["batches"] == 0 and after[0]["bad_messages"] == 0
        # nor can it serve assets in a trainer's place
        q = observer.declare_queryable(keys.all_assets, lambda query: query.reply(str(query.key_expr), b"x"))
        worker = session(secure_router, tmp_path, "worker")
        time.sleep(0.5)
        assert [r for r in session_get(worker, keys.asset("0" * 16)) if r.ok is not None] == []
        worker.close()
        q.undeclare()
    finally:
        observer.close()
        assert w.stop() == 0, w.log()


def test_credentials_come_from_a_file_named_by_the_environment(secure_router, tmp_path):
    """A worker started with DEEPSIMHO_ZENOH_USER and DEEPSIMHO_ZENOH_PASSWORD_FILE (what compose and
    Kubernetes give it) and the tracked config, which holds no password, serves a trainer."""
    secret = tmp_path / "worker_password"
    secret.write_text("change-me-worker\n")
    plain = render("client-secure.json5", tmp_path)
    env = {USER_ENV: "worker", PASSWORD_FILE_ENV: str(secret)}
    w = WorkerProcess(secure_router, "default", tmp_path, "--zenoh-config", str(plain), env=env)
    batch = cube_workload(8)
    try:
        with SimPool(PoolOptions(connect=[secure_router], zenoh_config=str(client_cfg(tmp_path, "trainer",
                                                                                       "change-me-trainer")))) as pool:
            pool.add_assets(batch.topology, batch.object)
            pool.wait_for_workers(1, 60)
            assert [r.status for r in pool.map(batch.jobs(DEEPSIMHO_V1))] == ["ok"] * 8
    finally:
        assert w.stop() == 0, w.log()
    # a missing password file is one line and status 2
    env[PASSWORD_FILE_ENV] = str(tmp_path / "nowhere")
    p = subprocess.run([sys.executable, "-m", "simworker", "serve", "--connect", secure_router, "--zenoh-config",
                        str(plain)], capture_output=True, text=True, timeout=60, env={**os.environ, **env})
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1].startswith(f"simworker: error: {PASSWORD_FILE_ENV}=")


def test_a_worker_answers_only_under_its_own_login(secure_router, tmp_path):
    """A worker's id begins with the login the router authenticated ("worker.<host>-<pid>-<hex>"): the
    router lets it serve and announce only such ids, so it cannot answer as a worker of another login."""
    w = WorkerProcess(secure_router, "default", tmp_path, "--zenoh-config", str(client_cfg(tmp_path)))
    trainer = session(secure_router, tmp_path, "trainer")
    worker = session(secure_router, tmp_path, "worker")
    keys = Keys("default")
    try:
        real = wait_until(lambda: [json.loads(r.ok.payload.to_bytes()) for r in session_get(trainer, keys.all_workers_stats)
                                   if r.ok is not None], 60, "the worker's stats", 0.2)
        assert [s["worker_id"].split(".", 1)[0] for s in real] == ["worker"]  # its login, then its host
        forged = [worker.declare_queryable(keys.worker_jobs(wid), lambda q: q.reply(str(q.key_expr), b"forged"))
                  for wid in ("trainer.host-1-abcd", "host-1-abcd", "workerX.host-1-abcd")]
        tokens = [worker.liveliness().declare_token(keys.worker_alive(wid)) for wid in ("trainer.host-1-abcd",
                                                                                        "host-1-abcd")]
        own = worker.declare_queryable(keys.worker_jobs("worker.host-1-abcd"), lambda q: q.reply(str(q.key_expr), b"own"))
        # the positive control first, waited for: once the queryable declared last answers, the declarations
        # before it have reached the router too, so the refusals below are the router's, not a slow start
        own_answers = lambda: [r.ok.payload.to_bytes() for r in session_get(trainer, keys.worker_jobs("worker.host-1-abcd"))  # noqa: E731
                               if r.ok is not None]
        assert wait_until(lambda: own_answers() == [b"own"], 30, "the worker's own queryable", 0.1)
        for wid in ("trainer.host-1-abcd", "host-1-abcd", "workerX.host-1-abcd"):
            assert [r for r in session_get(trainer, keys.worker_jobs(wid)) if r.ok is not None] == []
        alive = {str(r.ok.key_expr) for r in trainer.liveliness().get(keys.all_workers_alive, timeout=1.0)
                 if r.ok is not None}
        assert keys.worker_alive(real[0]["worker_id"]) in alive
        assert not alive & {keys.worker_alive("trainer.host-1-abcd"), keys.worker_alive("host-1-abcd")}
        assert own_answers() == [b"own"]  # under its own login it may (one login shared by all workers)
        for q in (*forged, own):
            q.undeclare()
        for t in tokens:
            t.undeclare()
    finally:
        for s in (trainer, worker):
            s.close()
        w.stop()


def _two_login_router(tmp_path, credentials):
    """The secure router with a second worker login, ``liar``, with its own rules (its ids begin with it)."""
    credentials.write_text(credentials.read_text() + "liar:change-me-liar\n")
    ep = free_loopback_endpoint()
    rules = '      // (queries reach it on any worker'
    subjects = '      { id: "trainers", usernames: ["trainer"] },'
    policies = '      { id: "trainer-policy", subjects: ["trainers"],'
    liar_rules = (
        '      { id: "liar-serves", flows: ["ingress"], permission: "allow", messages: ["declare_queryable", "reply"],\n'
        '        key_exprs: ["deepsimho/default/workers/liar.$*/jobs", "deepsimho/default/workers/liar.$*/stats"] },\n'
        '      { id: "liar-token", flows: ["ingress"], permission: "allow", messages: ["liveliness_token"],\n'
        '        key_exprs: ["deepsimho/default/workers/liar.$*/alive"] },\n')
    cfg = render("router-secure.json5", tmp_path, **{
        "tcp/[::]:7447": ep, "/run/secrets/zenoh-credentials.txt": str(credentials),
        rules: liar_rules + rules,
        subjects: '      { id: "liars", usernames: ["liar"] },\n' + subjects,
        policies: '      { id: "liar-policy", subjects: ["liars"], rules: ["liar-serves", "liar-token", '
                  '"worker-gets-jobs", "worker-fetches-assets", "worker-receives-assets"] },\n' + policies})
    return ep, zenoh.open(zenoh.Config.from_file(str(cfg)))


def test_with_logins_a_restarted_liar_stays_quarantined(tmp_path, credentials):
    """``audit_logins`` on a secure mesh where the liar has its own login: once the audit quarantines it,
    the liar restarted (a new process, a new id under the same login) is quarantined from its first
    appearance and gets no job; the honest workers of the other login keep serving."""
    from test_audit import WRONG_WORKER

    ep, router = _two_login_router(tmp_path, credentials)
    honest = WorkerProcess(ep, "default", tmp_path, "--zenoh-config", str(client_cfg(tmp_path)), procs=2)
    liar_cfg = str(client_cfg(tmp_path, "liar", "change-me-liar"))
    liars = [WorkerProcess(ep, "default", tmp_path, "--zenoh-config", liar_cfg, program=WRONG_WORKER)]
    try:
        with SimPool(PoolOptions(connect=[ep], zenoh_config=str(client_cfg(tmp_path, "trainer", "change-me-trainer")),
                                 audit_logins=True, audit_fraction=1.0, batch_size=2, audit_seed=0)) as pool:
            batch = cube_workload(40, seed=21)
            pool.add_assets(batch.topology, batch.object)
            pool.wait_for_workers(3, 60)
            first = {w for w in pool.workers if w.startswith("liar.")}
            assert len(first) == 1 and all(w.startswith(("liar.", "worker.")) for w in pool.workers)
            pool.map(batch.jobs(DEEPSIMHO_V1))
            wait_until(lambda: first <= pool.quarantined(), 60, "the liar's quarantine")
            assert liars[0].stop() == 0
            liars.append(WorkerProcess(ep, "default", tmp_path, "--zenoh-config", liar_cfg, program=WRONG_WORKER))
            again = wait_until(lambda: {w for w in pool.workers if w.startswith("liar.")} - first, 60, "the restart")
            assert again <= pool.quarantined()  # quarantined before it answered anything
            more = cube_workload(40, seed=22)
            got = pool.map(more.jobs(DEEPSIMHO_V1))
            assert all(r.status == "ok" and r.worker_id.startswith("worker.") for r in got)
            assert not any(w.startswith("worker.") for w in pool.quarantined())
    finally:
        for w in (honest, *liars):
            w.stop()
        router.close()
