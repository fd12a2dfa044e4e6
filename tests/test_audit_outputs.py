"""The audit's repairs reach every output, and a quarantine outlives the client that found it: a router
(``simworker router``), two honest workers and one that answers every ok job on the wrong stable side
(tests/wrong_worker.py --invert), real processes over Zenoh on 127.0.0.1; the labels compared with the
simulator's offline answers (``simulate_configs``: the same code, in this process)."""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pytest

from protocol import DEEPSIMHO_V1, STATUS_ERROR, STATUS_OK, Keys, SimResult
from simworker.batch import simulate_configs
from simworker.configs import save_configs
from trainer.labels.cache import LabelCache
from trainer.labels.pool import PoolOptions, SimPool
from trainer.labels.repairs import Corrections, is_unrepaired, settle
from trainer.labels.service import LabelService

from zenoh_helpers import RouterProcess, WorkerProcess, cube_workload, free_loopback_endpoint, unique_namespace

LIAR = (str(Path(__file__).with_name("wrong_worker.py")), "--invert")


def offline_stable(batch) -> np.ndarray:
    return np.array([bool(r.stable) for r in simulate_configs(batch, DEEPSIMHO_V1)])


def trainer(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "trainer", *args], capture_output=True, text=True, timeout=timeout)


def worker_stats(session, namespace: str, worker_id: str) -> dict:
    """A worker's stats, as it answers them."""
    for reply in session.get(Keys(namespace).worker_stats(worker_id), timeout=10.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError(f"no stats from {worker_id}")


def worker_jobs(session, namespace: str, worker_id: str) -> int:
    """The jobs a worker says it ran (its stats)."""
    return int(worker_stats(session, namespace, worker_id)["jobs"])


def settled_jobs(session, namespace: str, worker_id: str, timeout_s: float = 60.0) -> int:
    """The jobs a worker ran once it has nothing queued and its count holds across two reads: a batch a
    closed client left in flight ends (and is counted) before this returns."""
    import time

    deadline, last = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline:
        d = worker_stats(session, namespace, worker_id)
        now = (int(d["jobs"]), int(d.get("queue_depth", 0)))
        if now[1] == 0 and now == last:
            return now[0]
        last = now
        time.sleep(0.25)
    raise AssertionError(f"{worker_id}'s job count did not settle in {timeout_s} s")


@pytest.fixture
def mesh(tmp_path):
    """A router, two honest workers (one process) and the liar, all seen by a client; yields (endpoint,
    namespace, the liar's process, its worker id)."""
    endpoint, namespace = free_loopback_endpoint(), unique_namespace()
    router = RouterProcess(endpoint, tmp_path)
    started = [WorkerProcess(endpoint, namespace, tmp_path, procs=2)]
    try:
        with SimPool(PoolOptions(namespace=namespace, connect=[endpoint], audit_fraction=0.0)) as probe:
            probe.wait_for_workers(2, 60)
            honest = set(probe.workers)
            started.append(WorkerProcess(endpoint, namespace, tmp_path, program=LIAR))
            probe.wait_for_workers(3, 60)
            (liar_id,) = set(probe.workers) - honest
        yield endpoint, namespace, started[1], liar_id
    finally:
        for w in started:
            w.stop()
        router.stop()


def label_cmd(endpoint, namespace, configs, out, *extra):
    return trainer("label", str(configs), "--out", str(out), "--connect", endpoint, "--namespace", namespace,
                   "--audit-fraction", "1.0", "--batch-size", "2", "--quiet", *extra)


def stats_session(endpoint):
    from simworker.transport import open_session

    return open_session("client", [endpoint], ())


def test_trainer_label_writes_only_honest_rows_and_a_quarantine_outlives_the_client(mesh, tmp_path):
    endpoint, namespace, liar, liar_id = mesh
    cache = tmp_path / "labels.sqlite"
    batches = {name: cube_workload(n, seed=s) for name, n, s in (("a", 48, 11), ("b", 30, 12), ("c", 30, 13))}
    for name, b in batches.items():
        save_configs(tmp_path / f"{name}.npz", b)

    def check_output(name):
        with np.load(tmp_path / f"{name}-out.npz") as d:
            assert (d["status"] == STATUS_OK).all()
            assert (d["stable"] == offline_stable(batches[name])).all()  # every row on offline's side

    p = label_cmd(endpoint, namespace, tmp_path / "a.npz", tmp_path / "a-out.npz", "--label-cache", str(cache))
    assert p.returncode == 0, p.stderr[-3000:]
    check_output("a")
    c = LabelCache(cache)
    records = c.quarantine_records()
    assert [r["worker_id"] for r in records] == [liar_id] and records[0]["pid"] == liar.pid, records
    assert len(c) == 48 and c.rows_of(liar_id) == 0  # its rows in the file replaced by honest ones
    c.close()
    session = stats_session(endpoint)
    try:
        ran = settled_jobs(session, namespace, liar_id)  # batches the first client left in flight counted
        assert ran > 0  # it did answer, and was caught

        # A second run on the same label cache file trusts it with nothing, from its start.
        p = label_cmd(endpoint, namespace, tmp_path / "b.npz", tmp_path / "b-out.npz", "--label-cache", str(cache))
        assert p.returncode == 0, p.stderr[-3000:]
        check_output("b")
        assert worker_jobs(session, namespace, liar_id) == ran

        # A client without the file learns it from the mesh: a service on the file holds the record.
        with LabelService(connect=[endpoint], namespace=namespace, label_cache=cache, audit_fraction=0.0) as held:
            p = label_cmd(endpoint, namespace, tmp_path / "c.npz", tmp_path / "c-out.npz")
            assert p.returncode == 0, p.stderr[-3000:]
            check_output("c")
            assert worker_jobs(session, namespace, liar_id) == ran

            p = trainer("quarantine", "list", "--connect", endpoint, "--namespace", namespace)
            assert p.returncode == 0 and f"QUARANTINED {liar_id}" in p.stdout and f"pid {liar.pid}" in p.stdout, p
            p = trainer("status", "--connect", endpoint, "--namespace", namespace)
            assert p.returncode == 0 and "1 workers quarantined on the mesh" in p.stdout and liar_id in p.stdout, p

            # The operator lifts it: on the mesh (the live service) and in the file.
            p = trainer("quarantine", "lift", liar_id, "--connect", endpoint, "--namespace", namespace,
                        "--label-cache", str(cache))
            assert p.returncode == 0, p.stderr
            assert held.pool.quarantined() == set()
            p = trainer("quarantine", "lift", liar_id, "--label-cache", str(cache))
            assert p.returncode == 2 and "is not quarantined" in p.stderr
        assert LabelCache(cache).quarantine_records() == []
    finally:
        session.close()


def test_the_python_api_reports_the_rows_it_replaced(mesh):
    endpoint, namespace, _, liar_id = mesh
    batch = cube_workload(48, seed=14)
    fixes = []
    with LabelService(connect=[endpoint], namespace=namespace, audit_fraction=1.0, batch_size=2) as service:
        service.on_relabel(lambda call, row, r: fixes.append((call, row)))
        service.pool.wait_for_workers(3, 60)
        labels = service.label(batch.hand_verts, batch.topology.faces, batch.topology.parts, batch.object.verts,
                               batch.object.faces, batch.obj_rot, batch.obj_trans)
        settled = service.settle(labels)
        assert service.pool.quarantined() == {liar_id}
    assert (settled.stable == offline_stable(batch)).all() and (settled.status == STATUS_OK).all()
    changed = set(settled.relabelled.tolist())
    assert changed and set(labels.relabelled.tolist()) <= changed
    assert {row for call, row in fixes if call == labels.call} <= changed
    assert len(settled.unrepaired) == 0


# ------------------------------------------------------------------------------- settle, without transport


def _result(job_id, worker, sd):
    return SimResult(job_id=job_id, status=STATUS_OK, displacement_m=sd, stable=sd < 0.02, worker_id=worker)


def test_settle_takes_corrections_resimulates_a_quarantined_workers_rows_and_marks_what_it_cannot():
    from protocol import SimJob

    jobs = [SimJob.of(f"j{i}", hand_verts=np.zeros((3, 3)) + i, hand="h" * 64, obj="o" * 64, obj_rot=np.eye(3),
                      obj_trans=np.zeros(3), profile=DEEPSIMHO_V1) for i in range(5)]
    first = [_result("j0", "good", 0.001), _result("j1", "liar", 0.5), _result("j2", "liar", 0.5),
             _result("j3", "good", 0.003), _result("j4", "liar", 0.5)]
    fixes = Corrections()
    fixes.add(jobs[1], _result("j1", "good", 0.002))  # the audit's relabel of a row the liar answered
    resubmitted = []

    def resubmit(js):
        resubmitted.extend(j.job_id for j in js)
        out = []
        for j in js:
            f = Future()
            f.set_exception(RuntimeError("no worker")) if j.job_id == "j2" else f.set_result(_result(j.job_id, "b", 0))
            out.append(f)
        return out

    s = settle(jobs, first, fixes, lambda: {"liar"}, resubmit)
    assert s.relabelled == [1] and s.resimulated == [4] and s.unrepaired == [2] and s.quarantined == ["liar"]
    assert s.results[1].displacement_m == 0.002 and s.results[0] is first[0] and s.results[3] is first[3]
    assert s.results[4].worker_id == "b" and s.results[4].displacement_m == 0  # simulated again, by another
    assert is_unrepaired(s.results[2]) and s.results[2].status == STATUS_ERROR and "liar" in s.results[2].error
    assert resubmitted.count("j2") == 3  # tried again each round
    other = SimJob.of("j1", hand_verts=np.full((3, 3), 7.0), hand="h" * 64, obj="o" * 64, obj_rot=np.eye(3),
                      obj_trans=np.zeros(3), profile=DEEPSIMHO_V1)
    assert fixes.get(other) is None  # the same id, another job: not its correction


# ------------------------------------------------------------------------------- every command's output


def _predictions(tmp_path, n=12):
    """``n`` noisy synthetic grasps as a PREDICTIONS file (as tests/test_refine_search.py makes them)."""
    import copy

    import torch

    from trainer.data.synth import SynthGenerator
    from trainer.deepsim import bank as bk
    from trainer.deepsim.noise import Noise
    from trainer.hand import load_hand
    from trainer.data.grasp_sets import grasp_arrays

    objects = ["061_foam_brick", "005_tomato_soup_can"]
    hand = load_hand("procedural")
    g = grasp_arrays(SynthGenerator(copy.deepcopy(hand), objects, 5, image_size=64), range(n), sorted(objects))
    cfg, *_ = bk.chunk_configs(hand, g, bk.BankSpec(noisy=1, noisy_wide=0, perturbed=0), Noise(), 5, 0)
    gt, noisy = cfg.select(slice(0, n)), cfg.select(slice(n, None))
    with torch.no_grad():
        out, gt_out = hand(noisy.rot, noisy.betas, noisy.trans), hand(gt.rot, gt.betas, gt.trans)
    pred = dict(hand_verts=out.verts.double().numpy(), joints3d=out.joints.double().numpy(),
                hand_faces=hand.faces.numpy(), hand_parts=hand.parts.numpy(),
                obj_name=np.array(sorted(objects))[noisy.obj_index.numpy()], obj_rot=noisy.obj_rot.double().numpy(),
                obj_trans=noisy.obj_trans.double().numpy(), gt_joints3d=gt_out.joints.double().numpy(),
                gt_obj_rot=gt.obj_rot.double().numpy(), gt_obj_trans=gt.obj_trans.double().numpy(),
                data_kind=np.array("synthetic"), hand_rest_verts=hand.topology().rest_verts)
    path = tmp_path / "pred.npz"
    np.savez(path, **pred)
    return path


def _offline(pred_path, profile_name: str, keys=("hand_verts", "obj_rot", "obj_trans")):
    """The offline stable flags and SDs of a PREDICTIONS file's rows under ``profile_name``."""
    from protocol import get_profile
    from simworker.configs import ConfigBatch
    from trainer.evaluation.predictions import load_predictions, object_table, topology

    pred = load_predictions(pred_path)
    table, topo, prof = object_table(pred, None), topology(pred), get_profile(profile_name)
    out = []
    for i in range(len(pred["obj_name"])):
        b = ConfigBatch(topo, table.model_of(str(pred["obj_name"][i])).as_asset(), pred[keys[0]][i:i + 1],
                        pred[keys[1]][i:i + 1], pred[keys[2]][i:i + 1])
        out += simulate_configs(b, prof)
    return np.array([bool(r.stable) for r in out]), np.array([r.displacement_m for r in out])


def test_evaluate_refine_and_synth_write_only_honest_labels(mesh, tmp_path):
    endpoint, namespace, _, liar_id = mesh
    via = ["--connect", endpoint, "--namespace", namespace, "--audit-fraction", "1.0"]
    pred = _predictions(tmp_path)

    # trainer refine: the scored SDs it writes (before and after) are the simulator's, as offline
    out = tmp_path / "refined.npz"
    p = trainer("refine", str(pred), "--out", str(out), "--budget", "12", "--rounds", "2", "--elite", "2",
                "--profile", "deepsimho-v1-fast", "--score-profile", "deepsimho-v1-fast", *via)
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"quarantined: {liar_id}" in p.stderr  # the liar answered and was caught in this run
    with np.load(out) as d:
        stable_after, sd_after = d["refine_stable_after"], d["refine_sd_after_m"]
        stable_before = d["refine_stable_before"]
        assert not d["refine_audit_unrepaired"].any()
    np.testing.assert_array_equal(stable_before, _offline(pred, "deepsimho-v1-fast")[0])
    offline_after = _offline(out, "deepsimho-v1-fast")
    np.testing.assert_array_equal(stable_after, offline_after[0])
    np.testing.assert_allclose(sd_after, offline_after[1], rtol=1e-9, atol=1e-12)

    # trainer evaluate: its SR and its mean SD are offline's (a flipped row moves the mean SD even where
    # flips in both directions leave the SR as it was); the liar answered this client too, and was caught
    p = trainer("evaluate", "--predictions", str(pred), "--json", str(tmp_path / "m.json"), *via)
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"quarantined: {liar_id}" in p.stderr
    m = next(iter(json.loads((tmp_path / "m.json").read_text()).values()))
    stable_v1, sd_v1 = _offline(pred, "deepsimho-v1")
    assert m["SR_pct"] == pytest.approx(100 * stable_v1.mean())
    assert m["SD_cm"] == pytest.approx(100 * sd_v1.mean(), rel=1e-9)

    # trainer synth: every sample's label is offline's
    p = trainer("synth", "--out", str(tmp_path / "synth"), "--num", "12", "--image-size", "32", *via)
    assert p.returncode == 0, p.stderr[-3000:]
    assert f"quarantined: {liar_id}" in p.stderr
    from trainer.hand import load_hand
    from trainer.objects import load_object

    topo = load_hand("procedural").topology()
    files = sorted((tmp_path / "synth" / "samples").glob("*.npz"))
    assert len(files) == 12  # every sample checked, not a loop over nothing
    for f in files:
        with np.load(f) as d:
            from simworker.configs import ConfigBatch

            b = ConfigBatch(topo, load_object(str(d["obj_name"])).as_asset(), d["hand_verts"][None].astype(np.float64),
                            d["obj_rot"][None].astype(np.float64), d["obj_trans"][None].astype(np.float64))
            (r,) = simulate_configs(b, DEEPSIMHO_V1)
            assert str(d["status"]) == STATUS_OK and bool(d["gt_stable"]) == bool(r.stable), f


def test_with_proven_logins_a_quarantine_holds_for_the_login_and_its_restarts():
    from trainer.labels.audit import AuditBook, AuditDesk
    from trainer.labels.jobqueue import JobQueues

    for logins in (True, False):
        book = AuditBook(0.5, logins=logins)
        desk = AuditDesk(book, {}, JobQueues(PoolOptions(), {}), lambda: "0")
        for wid in ("worker-a.h-1-aa", "worker-a.h-2-bb", "worker-b.h-1-cc"):
            book.worker(wid)
        desk.quarantine("worker-a.h-1-aa")
        quarantined = {w for w, a in book.workers.items() if a.quarantined}
        restarted = book.worker("worker-a.h-3-dd").quarantined  # the liar again, under a new id
        if logins:
            assert quarantined == {"worker-a.h-1-aa", "worker-a.h-2-bb"} and restarted
            assert desk.new_quarantines == ["worker-a.h-1-aa"]  # the one found is published; the login holds
            assert desk.lift("worker-a.h-2-bb")
            assert not any(a.quarantined for a in book.workers.values())
            assert not book.worker("worker-a.h-4-ee").quarantined
        else:  # a plain mesh: an id proves nothing, only that id is quarantined
            assert quarantined == {"worker-a.h-1-aa"} and not restarted


def test_the_training_loop_uses_settled_labels():
    """Algorithm 1's batch (trainer/training/algorithm.py Pending) takes its labels through the labeller's settle."""
    from trainer.training.algorithm import Pending

    jobs = ["j0", "j1"]
    told = []

    class Labeller:
        def settle(self, js, results, wait_s):
            told.append((js, [r.job_id for r in results], wait_s))
            from trainer.labels.repairs import Settled

            return Settled([results[0], _result("j1", "honest", 0.001)], relabelled=[1])

    futures = []
    for r in (_result("j0", "a", 0.001), _result("j1", "liar", 0.5)):
        f = Future()
        f.set_result(r)
        futures.append(f)
    p = Pending(0, "joint", None, *[None] * 5, futures=futures, labels=Labeller(), jobs=jobs)
    got = p.wait({"waited_s": 0.0})
    assert told == [(jobs, ["j0", "j1"], 0.0)] and got[1].worker_id == "honest" and got[1].displacement_m == 0.001
