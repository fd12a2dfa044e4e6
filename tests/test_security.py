"""The secure router configs of deploy/zenoh: user/password, access control, TLS, with real sessions."""

import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from protocol import DEEPSIMHO_V1
from simworker.transport import free_loopback_endpoint, make_config
from trainer.pool import PoolOptions, SimPool
from zenoh_helpers import WorkerProcess, cube_workload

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
    cfg = render("router-secure.json5", tmp_path, **{"tcp/[::]:7447": ep, "/etc/zenoh/credentials.txt": str(credentials)})
    router = zenoh.open(zenoh.Config.from_file(str(cfg)))
    yield ep
    router.close()


def client_cfg(tmp_path, user="worker", password="change-me-worker", name="client-secure.json5", **replace):
    out = tmp_path / f"{user}-{password}"
    out.mkdir(exist_ok=True)
    return render(name, out, **{'user: "worker"': f'user: "{user}"', '"change-me-worker"': f'"{password}"'}, **replace)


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
    a = zenoh.open(make_config("client", [secure_router], (), str(client_cfg(tmp_path, "trainer", "change-me-trainer"))))
    b = zenoh.open(make_config("client", [secure_router], (), str(client_cfg(tmp_path))))
    try:
        got = []
        subs = [b.declare_subscriber(k, lambda s: got.append(str(s.key_expr)))
                for k in ("deepsimho/default/probe", "other/probe", "deepsimho/elsewhere/probe")]
        q = b.declare_queryable("other/answer", lambda query: query.reply("other/answer", b"leak"))
        time.sleep(0.5)
        for k in ("deepsimho/default/probe", "other/probe", "deepsimho/elsewhere/probe"):
            a.put(k, b"x")
        replies = list(a.get("other/answer", timeout=1.0))
        time.sleep(0.5)
        assert got == ["deepsimho/default/probe"]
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
    cfg = render("router-tls.json5", tmp_path, **{"tls/[::]:7447": ep, "/etc/zenoh/credentials.txt": str(credentials),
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
