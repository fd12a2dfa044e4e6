"""The pool's audit: a wrong worker (tests/wrong_worker.py, real processes over Zenoh on 127.0.0.1) is
quarantined and its labels replaced; an honest pool raises no alarm; the book's rules on their own."""

import collections
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import DEEPSIMHO_V1, STATUS_ERROR, STATUS_OK, SimResult
from simworker.batch import simulate_configs
from trainer.labels.audit import AuditBook, AuditCase, disagreement
from trainer.labels.cache import CachedLabeller, LabelCache
from trainer.labels.pool import PoolOptions, SimPool
from zenoh_helpers import WorkerProcess, cube_workload, free_loopback_endpoint, unique_namespace, wait_until

pytestmark = pytest.mark.timeout(300)

WRONG_WORKER = (str(Path(__file__).with_name("wrong_worker.py")),)
# What a CPU without FMA and AVX2 runs: glibc's libm picks other code for exp, sin, pow (labels may
# differ in the last bits; benchmarks/audit_tolerance.py).
OTHER_CPU = {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"}


def result(sd_m: float, status: str = STATUS_OK) -> SimResult:
    return SimResult("j", status, displacement_m=sd_m, stable=sd_m < DEEPSIMHO_V1.stable_threshold_m)


# ------------------------------------------------------------------------------------------ the rules


def test_two_answers_agree_only_on_status_side_and_sd_within_the_tolerance():
    tol, rel = 0.001, 0.1  # 1 mm, or 10% of the larger SD
    assert disagreement(result(0.002), result(0.0029), tol, rel) is None
    assert "SD" in disagreement(result(0.002), result(0.0031), tol, rel)
    assert disagreement(result(0.100), result(0.109), tol, rel) is None  # 9 mm of 109: within 10%
    assert "SD" in disagreement(result(0.100), result(0.112), tol, rel)
    assert "stable" in disagreement(result(0.0095), result(0.0105), tol, rel)  # 1 mm apart, across the threshold
    assert "status" in disagreement(result(0.002), result(np.nan, STATUS_ERROR), tol, rel)
    assert disagreement(result(np.nan, STATUS_ERROR), result(np.nan, STATUS_ERROR), tol, rel) is None
    assert disagreement(result(np.nan), result(0.002), tol, rel) is not None  # NaN never agrees


def test_the_book_quarantines_after_the_stated_charges_in_its_window_and_keeps_every_label():
    book = AuditBook(0.5, window=4, quarantine_after=2, history=3, seed=0)
    for seq in range(5):
        book.record_label("w", seq, f"job{seq}")
    w = book.workers["w"]
    assert w.history_dropped == 2 and [s for s, _ in w.history] == [2, 3, 4]  # at most 3 kept
    book.passed("w", 3)
    assert [s for s, _ in w.history] == [2, 3, 4]  # a passed audit clears nothing: a worker wrong now and then passes most
    assert not book.charge("w")
    for _ in range(3):
        book.passed("w", 3)  # 1 charge in the last 4: no
    assert not book.charge("w")  # the first charge left the window: still 1 of 4 (and evidence 6.7 < 11.5)
    assert book.charge("w")  # 2 of the last 4
    assert book.quarantine("w") == ["job2", "job3", "job4"] and w.quarantined and w.quarantined_after == 7
    # a fair share is sampled, from the seed
    half, never = AuditBook(0.5, seed=1), AuditBook(0.0)
    assert 400 < sum(half.sample() for _ in range(1000)) < 600
    assert not any(never.sample() for _ in range(100))


def test_the_sequential_rule_quarantines_a_worker_wrong_now_and_then_and_no_honest_one():
    """Charges against a worker's audits, drawn at random: wrong on a tenth of them, it is quarantined within
    60 audits in most runs (P(at least 4 charges) = 0.87); wrong on every one, at its fourth; honest (charged
    at the tolerance study's bound, one in 1,000), never in 20 runs of 5,000 audits; two charges among many
    passes are not enough."""
    import random

    from trainer.labels.audit import EVIDENCE_THRESHOLD

    def run(rate, audits, seed, window=10, after=3):
        book, rng = AuditBook(0.01, window=window, quarantine_after=after, seed=seed), random.Random(seed)
        for k in range(audits):
            if rng.random() < rate:
                if book.charge("w"):
                    return k + 1
            else:
                book.passed("w", k)
        return None

    tenth = [run(0.1, 60, seed, window=1000, after=1000) for seed in range(200)]  # the sequential rule alone
    assert sum(t is not None for t in tenth) >= 160
    assert run(1.0, 10, 0, window=1000, after=1000) == 4
    assert all(run(0.001, 5000, seed, window=1000, after=1000) is None for seed in range(20))
    book = AuditBook(0.01, seed=0)
    book.charge("w")
    for k in range(100):
        book.passed("w", k)
    assert not book.charge("w") and not book.charge("w") and book.workers["w"].evidence < EVIDENCE_THRESHOLD


def test_a_workers_first_labels_are_all_audited_and_again_after_a_charge():
    book = AuditBook(0.0001, probation=30, seed=0)
    sampled = []
    for seq in range(100):
        book.record_label("w", seq, f"job{seq}")
        sampled.append(book.sample("w"))
        if seq == 59:
            book.charge("w")  # a failed audit: its record starts again
    assert all(sampled[:30]) and not any(sampled[30:60]) and all(sampled[60:90]) and not any(sampled[90:])


@pytest.mark.parametrize("bad", [dict(fraction=1.5), dict(fraction=-0.1), dict(fraction=0.1, quarantine_after=11),
                                 dict(fraction=0.1, quarantine_after=0), dict(fraction=0.1, sd_tolerance_m=-1.0),
                                 dict(fraction=0.1, sd_rel_tolerance=-0.1),
                                 dict(fraction=0.1, history=-1)])
def test_a_wrong_audit_option_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="audit_"):
        AuditBook(**bad)


def test_an_audit_case_pairs_are_counted():
    book = AuditBook(1.0)
    case = AuditCase(None, "a", result(0.002), 0)
    assert book.compare(case, result(0.002), result(0.0021)) is None
    assert book.compare(case, result(0.002), result(0.02)) is not None
    s = book.summary(labels=10)
    assert s["same_side_fraction"] == 0.5 and s["dsd_median_m"] == pytest.approx((0.0001 + 0.018) / 2)


def test_the_audit_is_shown_in_status_and_in_the_metrics_rows():
    from types import SimpleNamespace

    from trainer.training.algorithm import pool_audit
    from trainer.commands.status import format_audit

    book = AuditBook(0.01, sd_tolerance_m=0.005, sd_rel_tolerance=0.1)
    case = AuditCase(None, "w1", result(0.002), 0)
    for sd in (0.002, 0.0021, 0.02):
        book.compare(case, result(0.002), result(sd))
    book.counts.update(audited=3, agreed=2, disagreed=1, refereed=1, audit_sims=3, referee_sims=1)
    book.worker("w2").host, book.worker("w2").cpu_model = "node-7", "Some CPU"
    book.charge("w2")
    book.quarantine("w2")
    summary = book.summary(labels=400)
    text = format_audit("pool-1", summary)
    assert "3 labels audited (1% sampled, 0 skipped), 2 agreed, 1 disagreed" in text
    assert "same side 66.67%" in text and "|dSD| median 0.100 mm" in text and "(1.00% of labels)" in text
    assert "(tolerance 5.000 mm or 10%)" in text
    assert "QUARANTINED w2 (host node-7, pid ?, CPU Some CPU" in text
    row = pool_audit(SimpleNamespace(labels=SimpleNamespace(pool=SimpleNamespace(stats=lambda: {"audit": summary}))))
    assert row == {"audit_audited": 3, "audit_disagreed": 1, "audit_quarantined": 1, "audit_cost_pct": 1.0,
                   "audit_same_side": pytest.approx(2 / 3, abs=1e-6),
                   "audit_dsd_p95_mm": pytest.approx(1e3 * np.percentile([0, 0.0001, 0.018], 95))}


# ------------------------------------------------------------------------------------------ real workers


def endpoint(pool: SimPool) -> str:
    return pool.listen_endpoints[0]


def honest_results(batch):
    return simulate_configs(batch, DEEPSIMHO_V1)


def submit(labels, batch, tag):
    labels.add_assets(batch.topology, batch.object)
    jobs = [batch.job(i, DEEPSIMHO_V1, f"{tag}-{i}") for i in range(len(batch))]
    return jobs, [f.result(timeout=120) for f in labels.submit_many(jobs)]


def same_label(a: SimResult, b: SimResult) -> bool:
    return (a.status, bool(a.stable), bool(a.contact)) == (b.status, bool(b.stable), bool(b.contact)) and (
        a.displacement_m == b.displacement_m or (np.isnan(a.displacement_m) and np.isnan(b.displacement_m)))


@pytest.fixture
def pool_and_workers(tmp_path):
    started, pools = [], []
    endpoint, namespace = free_loopback_endpoint(), unique_namespace()

    def start(**over):
        opts = dict(namespace=namespace, listen=[endpoint], batch_size=2, query_timeout_s=60.0, audit_seed=0)
        pool = SimPool(PoolOptions(**{**opts, **over}))
        pools.append(pool)
        return pool

    def worker(*, procs=1, wrong=False, env=None, wrong_args=()):
        w = WorkerProcess(endpoint, namespace, tmp_path, procs=procs, env=env,
                          **({"program": WRONG_WORKER + tuple(wrong_args)} if wrong else {}))
        started.append(w)
        return w

    yield start, worker
    for p in pools:
        p.close()
    for w in started:
        w.stop()


def test_a_wrong_worker_is_quarantined_and_the_cache_ends_with_the_honest_labels(pool_and_workers, tmp_path):
    start, worker = pool_and_workers
    pool = start(audit_fraction=1.0, audit_window=10, audit_quarantine_after=3)
    worker(procs=2)
    bad = worker(wrong=True)
    pool.wait_for_workers(3, timeout_s=60)
    wait_until(lambda: len(pool.stats()["audit"]["workers"]) == 3
               and all(w["pid"] for w in pool.stats()["audit"]["workers"].values()), 30, "the workers' stats", 0.05)
    cache = LabelCache(tmp_path / "labels.sqlite")
    labels = CachedLabeller(pool, cache)
    first, second = cube_workload(60, seed=1), cube_workload(60, seed=2)

    jobs1, got1 = submit(labels, first, "a")
    assert pool.drain_audit(120)
    audit = pool.stats()["audit"]
    assert len(audit["quarantined"]) == 1, audit
    q = audit["workers"][audit["quarantined"][0]]
    assert q["pid"] == bad.pid  # the wrong one, and only it
    assert q["quarantined_after"] == 3 and q["disagreements"] >= 3  # every audit of it went against it
    assert all(not w["quarantined"] and w["disagreements"] == 0 for wid, w in audit["workers"].items()
               if wid != audit["quarantined"][0])
    honest1 = honest_results(first)
    assert any(not same_label(g, h) for g, h in zip(got1, honest1))  # its labels did reach the trainer first

    p = subprocess.run([sys.executable, "-m", "trainer", "status", "--connect", endpoint(pool), "--namespace",
                        pool.keys.namespace], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert f"QUARANTINED {audit['quarantined'][0]}" in p.stdout and f"pid {bad.pid}" in p.stdout
    assert f"audit of {pool.client_id}: {audit['audited']} labels audited" in p.stdout

    jobs2, got2 = submit(labels, second, "b")  # after the quarantine: only honest labels
    assert all(same_label(g, h) for g, h in zip(got2, honest_results(second)))
    assert pool.wait_repairs(120, "the test")  # the repairs ran (whether close waits for them: a test of its own)
    pool.close()
    # every relabel queued was answered (a relabel lost would leave relabelled below relabel_sims, and the
    # cache with the liar's labels below)
    audit = pool.stats()["audit"]
    assert audit["relabel_sims"] > 0 and audit["relabelled"] == audit["relabel_sims"]

    # The cache holds exactly the labels of an all-honest run: the quarantined worker's were replaced.
    cached = cache.get_many(jobs1 + jobs2)
    assert all(c is not None for c in cached)
    assert all(same_label(c, h) for c, h in zip(cached, honest1 + honest_results(second)))
    audit = pool.stats()["audit"]
    assert labels.replaced >= audit["relabelled"] > 0
    assert audit["extra_sims"] == audit["audit_sims"] + audit["referee_sims"] + audit["relabel_sims"]
    assert audit["cost_pct"] == pytest.approx(100 * audit["extra_sims"] / 120, abs=0.01)


def test_at_the_defaults_a_worker_wrong_now_and_then_is_caught_and_every_settled_label_is_honest(pool_and_workers):
    """The audit as a user runs it (the default 1% share, window and rules, the mesh's probation of 30), a
    worker wrong on a third of its answers (tests/wrong_worker.py --invert --rate 0.33) beside two honest
    ones: it is quarantined on its probation, and every label settle() gives is the simulator's offline
    answer, the rows it answered simulated again by the others."""
    from trainer.labels.audit import MESH_PROBATION

    start, worker = pool_and_workers
    pool = start(batch_size=PoolOptions().batch_size)  # the defaults but the fixture's seed
    assert pool.audit.fraction == PoolOptions().audit_fraction == 0.01 and pool.audit.probation == MESH_PROBATION
    worker(procs=2)
    pool.wait_for_workers(2, 60)
    honest = set(pool.workers)
    worker(wrong=True, wrong_args=("--invert", "--rate", "0.33"))
    pool.wait_for_workers(3, 60)
    (liar,) = set(pool.workers) - honest
    batch = cube_workload(240, seed=5)
    jobs, results = submit(pool, batch, "sometimes")
    assert any(r.worker_id == liar for r in results)  # it answered
    wait_until(lambda: liar in pool.quarantined(), 60, "the liar's quarantine")
    settled = pool.settle(jobs, results, wait_s=None)
    want = honest_results(batch)
    assert not settled.unrepaired and sum(r.worker_id == liar for r in settled.results) == 0
    assert all(same_label(a, b) for a, b in zip(settled.results, want))
    assert pool.audit.counts["probation"] >= MESH_PROBATION and not (honest & pool.quarantined())


def test_an_honest_pool_raises_no_alarm_over_2000_jobs(pool_and_workers, tmp_path):
    start, worker = pool_and_workers
    pool = start(audit_fraction=0.1, batch_size=16)
    worker(procs=2)
    worker(env=OTHER_CPU)  # a second CPU kind: libm without FMA and AVX2
    pool.wait_for_workers(3, timeout_s=60)
    batch = cube_workload(2000, seed=3)
    jobs, got = submit(pool, batch, "h")
    assert pool.drain_audit(120)
    audit = pool.stats()["audit"]
    assert audit["disagreed"] == 0 and audit["quarantined"] == [] and audit["unresolved"] == 0
    # each worker's first MESH_PROBATION labels (3 workers, 90), then a tenth of the other 1,910 (191)
    from trainer.labels.audit import MESH_PROBATION

    expected = 3 * MESH_PROBATION + 0.1 * (2000 - 3 * MESH_PROBATION)
    assert expected - 60 <= audit["audited"] <= expected + 60 and audit["skipped"] == 0
    assert audit["same_side_fraction"] == 1.0 and audit["dsd_p95_m"] < 1e-6
    assert audit["cost_pct"] == pytest.approx(100 * audit["audited"] / 2000, abs=0.01)
    per_worker = collections.Counter({w: d["audited"] for w, d in audit["workers"].items()})
    assert len(per_worker) == 3 and sum(per_worker.values()) == 2 * audit["audited"]
    assert all(d["cpu_model"] and d["host"] and d["simulator"].startswith("mujoco")
               for d in audit["workers"].values())
    assert all(same_label(g, h) for g, h in zip(got, honest_results(batch)))


def test_an_audit_goes_to_another_host_when_the_pool_has_one():
    """The pool's choice of auditor (its queue and workers set by hand, no session): a label from host a
    is audited on host b while b has a worker, else on any other worker; never by the worker that
    answered it, nor by a quarantined one."""

    from trainer.labels.audit import AuditDesk
    from trainer.labels.jobqueue import JobQueues, QueuedJob, WorkerState

    def desk_of(*workers):  # (worker id, host)
        book = AuditBook(1.0, seed=0)
        states = {wid: WorkerState(wid, book=book.worker(wid)) for wid, _ in workers}
        for wid, host in workers:
            book.worker(wid).host = host
        ids = iter(range(10**6))
        return AuditDesk(book, states, JobQueues(PoolOptions(audit_fraction=1.0), states), lambda: f"{next(ids)}")

    batch = cube_workload(1)
    job = batch.job(0, DEEPSIMHO_V1, "j0")
    label = QueuedJob.of("0", job, 0.0)
    desk = desk_of(("a1", "a"), ("a2", "a"), ("b1", "b"))
    a1, a2, b1 = (desk.workers[w] for w in ("a1", "a2", "b1"))
    desk.label_returned(a1, label, result(0.002))
    (audit,) = desk.queues.audit
    assert audit.role == "audit" and audit.exclude == {"a1"} and audit.avoid_host == "a"
    q = desk.queues
    assert q.audits_for(a1, 4) == [] and q.audits_for(a2, 4) == [] and q.audits_for(b1, 4) == [audit]
    # no other host: any other worker; a quarantined one is never a candidate
    desk = desk_of(("a1", "a"), ("a2", "a"), ("a3", "a"))
    desk.book.worker("a2").quarantined = True
    desk.label_returned(desk.workers["a1"], label, result(0.002))
    (audit,) = desk.queues.audit
    assert audit.avoid_host == "" and [w for w in ("a1", "a3") if desk.queues.audits_for(desk.workers[w], 4)] == ["a3"]
    # alone: the audit is skipped, counted
    desk = desk_of(("solo", "a"))
    desk.label_returned(desk.workers["solo"], label, result(0.002))
    assert not desk.queues.audit and desk.book.counts["skipped"] == 1


def test_a_referee_shares_a_build_with_neither_party():
    """Two workers of one build (host, CPU, simulator) disagree with a third of another: the referee is a
    fourth worker of a build neither shares, never the first party's twin; with no such worker, any other."""
    from trainer.labels.audit import AuditCase, AuditDesk
    from trainer.labels.jobqueue import REFEREE, JobQueues, WorkerState

    def desk_of(*workers):  # (worker id, host, cpu)
        book = AuditBook(1.0, seed=0)
        states = {wid: WorkerState(wid, book=book.worker(wid)) for wid, *_ in workers}
        for wid, host, cpu in workers:
            book.worker(wid).host, book.worker(wid).cpu_model, book.worker(wid).simulator = host, cpu, "mujoco 4.0.1"
        ids = iter(range(10**6))
        return AuditDesk(book, states, JobQueues(PoolOptions(audit_fraction=1.0), states), lambda: f"{next(ids)}")

    job = cube_workload(1).job(0, DEEPSIMHO_V1, "j0")
    case = AuditCase(job, "bad1", result(0.002), 0, "good", result(0.05), 1)
    desk = desk_of(("bad1", "h", "X"), ("bad2", "h", "X"), ("good", "g", "Y"), ("other", "o", "Z"))
    assert desk._queue_check(case, REFEREE, {"bad1", "good"}, False)
    (ref,) = desk.queues.audit
    q, w = desk.queues, desk.workers
    assert ref.role == REFEREE and q.audits_for(w["bad2"], 4) == [] and q.audits_for(w["other"], 4) == [ref]
    # no worker of a third build: the twin may referee (better than no referee), the parties never
    desk = desk_of(("bad1", "h", "X"), ("bad2", "h", "X"), ("good", "g", "Y"))
    assert desk._queue_check(case, REFEREE, {"bad1", "good"}, False)
    (ref,) = desk.queues.audit
    assert desk.queues.audits_for(desk.workers["bad2"], 4) == [ref]
    assert desk.queues.audits_for(desk.workers["bad1"], 4) == [] == desk.queues.audits_for(desk.workers["good"], 4)


def test_the_audit_says_when_it_cannot_act_once_per_reason(caplog):
    """Fewer than three workers: no referee; every worker on one host: no audit on another host."""
    from trainer.labels.audit import AuditDesk
    from trainer.labels.jobqueue import JobQueues, WorkerState

    def desk_of(hosts, fraction=0.01):
        book = AuditBook(fraction, seed=0)
        states = {f"w{i}": WorkerState(f"w{i}", book=book.worker(f"w{i}")) for i in range(len(hosts))}
        for i, h in enumerate(hosts):
            book.worker(f"w{i}").host = h
        return AuditDesk(book, states, JobQueues(PoolOptions(), states), lambda: "0")

    assert "no referee" in desk_of(["a", "b"]).limits()
    assert "every worker is on host a" in desk_of(["a", "a", "a"]).limits()
    assert desk_of(["a", "a", "b"]).limits() is None
    assert desk_of(["", "", ""]).limits() is None  # hosts not known yet: nothing to say
    assert desk_of(["a"], fraction=0.0).limits() is None  # no audit, no limit
    two = desk_of(["a", "b"])
    two.book.worker("w1").quarantined = True
    assert "1 worker not quarantined" in two.limits()
    with caplog.at_level("WARNING", logger="trainer.labels.audit"):
        for _ in range(3):
            two.warn_limits()
    assert sum("no referee" in r.getMessage() for r in caplog.records) == 1


def test_a_quarantined_workers_labels_go_ahead_of_the_queued_work():
    from trainer.labels.audit import AuditDesk
    from trainer.labels.jobqueue import JobQueues, QueuedJob, WorkerState

    book = AuditBook(0.0, seed=0)
    states = {w: WorkerState(w, book=book.worker(w)) for w in ("bad", "good")}
    queues = JobQueues(PoolOptions(), states)
    ids = iter(range(10**6))
    desk = AuditDesk(book, states, queues, lambda: f"q{next(ids)}")
    batch = cube_workload(4)
    jobs = [batch.job(i, DEEPSIMHO_V1, f"j{i}") for i in range(4)]
    for j in jobs[:3]:  # labels the bad worker returned
        desk.label_returned(states["bad"], QueuedJob.of("x", j, 0.0), result(0.002))
    queues.cpu.append(QueuedJob.of("later", jobs[3], 0.0))  # the caller's work, queued
    desk.quarantine("bad")
    assert [q.role for q in queues.cpu] == ["relabel"] * 3 + ["job"]
    assert [q.job.job_id for q in queues.cpu][:3] == ["j0", "j1", "j2"] and desk.work == 3
    assert all(q.exclude == {"bad"} for q in list(queues.cpu)[:3])


def test_the_wait_before_writing_says_what_it_waits_for():
    """Routine audits in flight are not called a quarantined worker's repairs (the line a newcomer read with
    nobody quarantined); repairs are named as repairs."""
    from trainer.labels.audit import AuditDesk
    from trainer.labels.jobqueue import AUDIT, REFEREE, RELABEL

    desk = AuditDesk(AuditBook(0.01), {}, None, lambda: 0)
    assert desk.describe_work() == "nothing"
    desk.work_by_role.update({AUDIT: 1})
    assert desk.describe_work() == "1 audit of a returned label"
    desk.work_by_role.update({AUDIT: 1, RELABEL: 3, REFEREE: 1})
    words = desk.describe_work()
    assert words.startswith("3 labels of quarantined workers being simulated again") and "2 audits" in words
    assert "referee" in words


def test_a_workers_record_outlives_the_client_in_the_label_cache(tmp_path):
    """A worker that passed its probation keeps its record in the label cache: a client opened on the file
    later trusts it at the sampled fraction at once; a charge resets the record, and so the probation."""
    from trainer.labels.cache import LabelCache

    cache = LabelCache(tmp_path / "labels.sqlite")
    book = AuditBook(0.0001, probation=30, seed=0)
    book.record_listeners.append(cache.keep_audit_record)
    for k in range(30):
        book.passed("w", k)
    book.passed("v", 0)
    again = AuditBook(0.0001, probation=30, seed=0)  # a new client on the same file
    for r in LabelCache(tmp_path / "labels.sqlite").audit_records():
        again.adopt_record(r)
    again.record_label("w", 0, "job")
    again.record_label("v", 0, "job")
    assert not again.sample("w") and again.sample("v")  # w's record stands for its probation, v's does not
    book.charge("w")  # a failed audit: the kept record starts again
    third = AuditBook(0.0001, probation=30, seed=0)
    for r in LabelCache(tmp_path / "labels.sqlite").audit_records():
        third.adopt_record(r)
    third.record_label("w", 0, "job")
    assert third.sample("w") and third.workers["w"].evidence > 3.0


def test_a_workers_record_travels_on_the_mesh_and_a_charge_anywhere_resets_it():
    """Audit records on the mesh (trainer/labels/quarantine.py, AuditRecordBoard): a client that starts
    beside one that audited a worker 30 times (no label cache shared) puts it on no probation; a charge in
    the first client starts the record and the probation again in the second, and a client that starts
    after the charge gets the charged record from the others' answers. A malformed record is ignored."""
    import json

    import zenoh

    endpoint, namespace = free_loopback_endpoint(), unique_namespace()
    opts = dict(namespace=namespace, audit_probation=30, audit_fraction=0.0001, audit_seed=0)
    a = SimPool(PoolOptions(listen=[endpoint], **opts))
    b = c = None
    try:
        with a._cond:
            for k in range(30):
                a.audit.passed("w", k)  # what the audit does as w's answers agree
        a._publish_audit_records()
        b = SimPool(PoolOptions(connect=[endpoint], **opts))  # asks the mesh at its start
        rec = b.audit.workers["w"]
        assert rec.agreed_since_charge == 30 and rec.last_charge_unix == 0.0
        b.audit.record_label("w", 0, "job")
        assert not b.audit.sample("w")  # its record stands for the probation
        b.audit.record_label("v", 0, "job")
        assert b.audit.sample("v")  # a worker without a record is on probation

        a.session.put(a.keys.audit_record("w"), json.dumps({"agreed_since_charge": "lots"}),
                      encoding=zenoh.Encoding.APPLICATION_JSON)  # not a record: ignored
        with a._cond:
            a.audit.charge("w")
        a._publish_audit_records()
        wait_until(lambda: b.audit.workers["w"].last_charge_unix > 0, 10.0, "the charged record in b")
        assert b.audit.workers["w"].agreed_since_charge == 0 and b.audit.workers["w"].evidence > 3.0
        b.audit.record_label("w", 1, "job")
        assert b.audit.sample("w")  # on probation again
        c = SimPool(PoolOptions(connect=[endpoint], **opts))
        assert c.audit.workers["w"].last_charge_unix == a.audit.workers["w"].last_charge_unix
        assert c.audit.workers["w"].agreed_since_charge == 0
    finally:
        for p in (c, b, a):
            if p is not None:
                p.close()


@pytest.fixture
def lone_pool():
    """``make(**options)``: a pool on its own loopback mesh; ``stand_in(pool, wid, host)``: a worker state it
    believes in (stats read, never answering). The stand-ins are dropped before the pools close."""
    from trainer.labels.jobqueue import WorkerState

    pools = []

    def make(**over):
        pools.append(SimPool(PoolOptions(namespace=unique_namespace(), listen=[free_loopback_endpoint()], **over)))
        return pools[-1]

    def stand_in(pool, wid, host=""):
        with pool._cond:
            w = WorkerState(wid, book=pool.audit.worker(wid))
            w.book.host = host
            pool._workers[wid] = w

    yield make, stand_in
    for pool in pools:
        with pool._cond:
            pool._workers.clear()
        pool.close()


def test_the_wait_for_repairs_gives_up_at_close_wait_s_and_says_what_is_left(caplog, lone_pool):
    """With the audit's work unfinished and a worker that could run it, a command's wait before writing
    lasts ``close_wait_s`` and no longer, returns False and names the work left on the log."""
    import logging
    import time

    from trainer.labels.jobqueue import RELABEL

    make, stand_in = lone_pool
    pool = make(close_wait_s=0.4)
    stand_in(pool, "w-1")  # a worker is there, but it never answers
    with pool._cond:
        pool.desk.work, pool.desk.work_by_role[RELABEL] = 2, 2
    caplog.set_level(logging.INFO, logger="trainer.labels.pool")
    t0 = time.monotonic()
    assert pool.wait_repairs(why="before writing") is False
    waited = time.monotonic() - t0
    assert 0.4 <= waited < 3.0
    lines = [r.getMessage() for r in caplog.records]
    assert any("up to 0.4 s" in m and "2 labels of quarantined workers" in m for m in lines), lines
    assert any("could not finish" in m for m in lines), lines
    assert pool.wait_repairs(timeout_s=0.0) is False  # no wait at all when told so


def test_what_the_audit_cannot_do_is_in_the_stats_and_in_a_commands_summary(lone_pool):
    """Two workers on two hosts: no referee. The pool's stats carry it (``audit.cannot_act``, as ``trainer
    status`` shows it) and a command's summary says it in its ``audit: cannot act:`` line."""
    from trainer.labels.repairs import audit_lines

    make, stand_in = lone_pool
    pool = make()
    stand_in(pool, "w-1", "a")
    stand_in(pool, "w-2", "b")
    audit = pool.stats()["audit"]
    assert "no referee" in audit["cannot_act"]
    assert [ln for ln in audit_lines(audit) if ln.startswith("audit: cannot act: ")] == [
        f"audit: cannot act: {audit['cannot_act']}"]
    stand_in(pool, "w-3", "c")
    assert pool.stats()["audit"]["cannot_act"] is None and audit_lines(pool.stats()["audit"]) == []
