"""The worker's message handling without the network: every malformed request gets a precise answer."""

import numpy as np

from helpers import job
from malformed import batch, cases, valid_job
from protocol import error_from_wire, packb, results_from_wire, unpackb
from simworker.engine import SIMULATOR, Simulator
from simworker.service import JobService
from simworker.stats import WorkerStats


def make_service(topo, obj, serve_assets=True):
    served = {topo.hash: packb(topo.to_wire()), obj.hash: packb(obj.to_wire())} if serve_assets else {}
    fetched = []

    def fetch(h):
        fetched.append(h)
        return served.get(h)

    return JobService(Simulator(), fetch, WorkerStats("test", SIMULATOR)), fetched


def check_reply(ok, reply, expect):
    if expect[0] == "error":
        assert not ok, f"expected an error reply containing {expect[1]!r}"
        msg, retry = error_from_wire(unpackb(reply))
        assert msg and not retry
        assert expect[1] in msg, msg
    else:
        assert ok, error_from_wire(unpackb(reply))
        (r,) = results_from_wire(unpackb(reply))
        assert r.status == expect[1], (r.status, r.error)
        assert expect[2] in r.error, r.error


def test_more_than_a_thousand_malformed_requests_each_get_their_answer():
    all_cases, (topo, obj, v) = cases(seed=1)
    assert len(all_cases) >= 1000
    service, _ = make_service(topo, obj)
    for payload, expect in all_cases:
        ok, reply = service.handle(payload)
        check_reply(ok, reply, expect)
    # ... and the service still simulates a valid batch correctly.
    ok, reply = service.handle(packb(batch(valid_job(topo, obj, v, "good"))))
    (r,) = results_from_wire(unpackb(reply))
    ref = Simulator()
    ref.add_hand_topology(topo)
    ref.add_object(obj)
    want = ref.simulate(job(v, topo, obj, job_id="good"))
    assert r.status == "ok" and r.job_id == "good"
    assert r.displacement_m == want.displacement_m and r.stable
    np.testing.assert_array_equal(r.trajectory, want.trajectory)
    snap = service.stats.snapshot()
    assert snap["bad_messages"] >= 500 and snap["jobs"] >= 450


def test_a_bad_job_does_not_spoil_its_batch():
    _, (topo, obj, v) = cases(n_random=0)
    service, _ = make_service(topo, obj)
    bad = dict(valid_job(topo, obj, v, "bad"))
    bad.pop("obj_rot")
    nan = dict(valid_job(topo, obj, v, "nan"), obj_trans=np.array([np.nan, 0, 0]))
    ok, reply = service.handle(packb(batch(valid_job(topo, obj, v, "a"), bad, nan, valid_job(topo, obj, v, "b"))))
    assert ok
    rs = results_from_wire(unpackb(reply))
    assert [r.job_id for r in rs] == ["a", "bad", "nan", "b"]
    assert [r.status for r in rs] == ["ok", "error", "invalid", "ok"]
    assert rs[0].displacement_m == rs[3].displacement_m


def test_assets_are_fetched_once_and_verified():
    _, (topo, obj, v) = cases(n_random=0)
    service, fetched = make_service(topo, obj)
    for i in range(3):
        service.handle(packb(batch(valid_job(topo, obj, v, f"j{i}"))))
    assert sorted(fetched) == sorted([topo.hash, obj.hash])
    snap = service.stats.snapshot()
    assert snap["asset_fetches"] == 2 and snap["asset_hits"] == 4

    # A served asset whose content does not match its hash is refused.
    liar, _ = make_service(topo, obj)
    liar.fetch_asset = lambda h: packb(topo.to_wire()) if h == obj.hash else packb(topo.to_wire())
    ok, reply = liar.handle(packb(batch(valid_job(topo, obj, v, "x"))))
    (r,) = results_from_wire(unpackb(reply))
    assert r.status == "error" and "does not match its content" in r.error


def test_unknown_assets_are_looked_up_once_per_ttl():
    _, (topo, obj, v) = cases(n_random=0)
    service, fetched = make_service(topo, obj, serve_assets=False)
    for i in range(5):
        ok, reply = service.handle(packb(batch(valid_job(topo, obj, v, f"j{i}"))))
        (r,) = results_from_wire(unpackb(reply))
        assert r.status == "error" and "unknown asset" in r.error
    assert fetched == [topo.hash]  # the first missing asset, once

