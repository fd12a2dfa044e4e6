"""The MuJoCo Warp backend (simworker/warp_backend.py) on Warp's CPU device, against deepsimho-v1.

Everything that needs MuJoCo Warp is skipped where it is not installed (CI installs no ``warp`` extra);
what a worker without it answers is checked everywhere. Small batches: Warp's CPU device runs the GPU
kernels one thread at a time (the first run also compiles them, about half a minute on 2 cores, then
they come from Warp's kernel cache).

Tolerances, from benchmarks/warp_check.py on the CPU device (200 configurations: 99% same stable side,
the two others within 0.3 mm of the 1 cm threshold; |dSD| median 0.05 mm, p95 0.6 mm; at most 0.6 mm on
rows deepsimho-v1 calls stable, 40% of SD on rows that slip, 0.2 um on free falls): float32 and MJWarp's
own collision code move an object that the hand holds by a fraction of a millimetre, and an object that
slips by a share of its slip.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import G, batch_of, cube_object, free_fall_m, job, pads
from protocol import (DEEPSIMHO_V1, DEEPSIMHO_V1_FAST, DEEPSIMHO_V1_WARP, SimJob, SimProfile, get_profile, packb,
                      profile_names, results_from_wire, unpackb)
from protocol.profile import ENGINE_MUJOCO_WARP
from simworker.engine import SIMULATOR, Simulator
from simworker.service import JobService
from simworker.stats import WorkerStats

ROOT = Path(__file__).resolve().parents[1]
HAVE_WARP = all(importlib.util.find_spec(m) is not None for m in ("warp", "mujoco_warp"))
needs_warp = pytest.mark.skipif(not HAVE_WARP, reason="MuJoCo Warp is not installed (pip install 'deepsimho[warp]')")
pytestmark = pytest.mark.timeout(600)

THR = DEEPSIMHO_V1.stable_threshold_m
HELD_TOL_M = 1e-3  # rows deepsimho-v1 calls stable
SLIP_TOL = 0.5  # rows that slip: a share of their SD (plus HELD_TOL_M)
FREE_FALL_TOL_M = 1e-5  # float32 over 100 steps
CLEAR_MARGIN_M = 1e-3  # a row whose deepsimho-v1 SD is this far from the threshold must land on its side


@pytest.fixture(scope="module")
def wsim():
    from simworker.warp_backend import WarpSimulator

    return WarpSimulator(device="cpu")


def cpu_sim(*batches) -> Simulator:
    return add(Simulator(), *batches)


def add(sim, *batches):
    for b in batches:
        sim.add_object(b.object)
        sim.add_hand_topology(b.topology)
    return sim


def squeeze_batch():
    """Pads squeezing the cube (held), one pad pulled away, the hand far away (free fall), rest pose first."""
    v0, f, lab = pads(0.001)
    rows = [v0.copy(), v0.copy(), v0 + [0.0, 0.0, 0.2], pads(0.0025)[0]]
    rows[1][lab == 1] += [0.03, 0.0, 0.0]
    trans = np.array([[0.01, -0.02, 0.4], [0.0, 0.0, 0.5], [0.02, 0.01, 0.45], [-0.01, 0.0, 0.42]])
    rows = [r + t for r, t in zip(rows, trans)]
    return batch_of(rows, f, lab, cube_object(), trans=trans, rest=rows[0])


def compare(warp, ref, trans, free_fall=False) -> float:
    """Every documented field, against deepsimho-v1's result of the same configuration; |dSD|."""
    assert warp.status == ref.status == "ok", (warp.error, ref.error)
    assert warp.profile == DEEPSIMHO_V1_WARP.name and warp.profile_hash == DEEPSIMHO_V1_WARP.hash
    assert warp.simulator.startswith("mujoco-warp ") and "cpu" in warp.simulator
    assert warp.contact == ref.contact
    assert warp.penetration_m == ref.penetration_m  # the same libigl measure of the same input
    assert warp.trajectory.shape == ref.trajectory.shape == (DEEPSIMHO_V1.n_trajectory_samples, 3)
    assert np.isfinite(warp.trajectory).all()
    np.testing.assert_array_equal(warp.trajectory[-1], warp.final_trans)
    assert warp.displacement_m == np.linalg.norm(warp.final_trans - trans)
    assert warp.stable == (warp.displacement_m < THR)
    np.testing.assert_allclose(warp.final_rot @ warp.final_rot.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(warp.final_rot) == pytest.approx(1.0)
    d = abs(warp.displacement_m - ref.displacement_m)
    if free_fall:
        assert d < FREE_FALL_TOL_M
    elif ref.stable:
        assert d < HELD_TOL_M, (warp.displacement_m, ref.displacement_m)
    else:
        assert d < HELD_TOL_M + SLIP_TOL * ref.displacement_m, (warp.displacement_m, ref.displacement_m)
    if abs(ref.displacement_m - THR) > CLEAR_MARGIN_M:
        assert warp.stable == ref.stable, (warp.displacement_m, ref.displacement_m)
    return d


# ----------------------------------------------------------------------------- without MuJoCo Warp too


def test_the_warp_profile_is_its_own_and_the_others_keep_their_hashes():
    assert "deepsimho-v1-warp" in profile_names()
    p = get_profile("deepsimho-v1-warp")
    assert p is DEEPSIMHO_V1_WARP and p.engine == ENGINE_MUJOCO_WARP and p.hand_geometry == "rigid"
    assert len({DEEPSIMHO_V1.hash, DEEPSIMHO_V1_FAST.hash, p.hash}) == 3
    # Fields other than the engine and the name are deepsimho-v1-fast's.
    a, b = p.to_dict(), DEEPSIMHO_V1_FAST.to_dict()
    assert {k for k in a if a[k] != b.get(k)} == {"name", "engine"}
    # The engine is left out of the CPU profiles' JSON, so their hashes are the ones recorded before it.
    assert "engine" not in json.loads(DEEPSIMHO_V1.to_json()) and "engine" in json.loads(p.to_json())
    assert (DEEPSIMHO_V1.hash, DEEPSIMHO_V1_FAST.hash) == ("61d3672cfd7eaa28", "404080c1e04cdbad")
    assert SimProfile.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match="rigid"):
        SimProfile(name="x", version=1, engine=ENGINE_MUJOCO_WARP)
    with pytest.raises(ValueError, match="engine"):
        SimProfile(name="x", version=1, engine="bullet")


def run_without_warp(*argv):
    """``simworker ARGV`` in a process where MuJoCo Warp cannot be imported, installed or not."""
    code = ("import sys; sys.modules['warp'] = sys.modules['mujoco_warp'] = None\n"
            "from simworker.cli import main; sys.exit(main(sys.argv[1:]))")
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_serve_with_the_warp_backend_but_without_the_extra_says_so_in_one_line(tmp_path):
    p = run_without_warp("serve", "--backend", "warp", "--connect", "tcp/127.0.0.1:1")
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "pip install 'deepsimho[warp]'" in p.stderr, p.stderr
    assert p.stderr.startswith("simworker: error: the warp backend needs MuJoCo Warp")
    from simworker.configs import save_configs

    save_configs(tmp_path / "c.npz", squeeze_batch())
    p = run_without_warp("simulate", str(tmp_path / "c.npz"), "--out", str(tmp_path / "r.npz"),
                         "--profile", "deepsimho-v1-warp")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "deepsimho[warp]" in p.stderr, p.stderr
    assert not (tmp_path / "r.npz").exists()
    p = run_without_warp("serve", "--backend", "warp", "--procs", "2")
    assert p.returncode == 2 and "--procs" in p.stderr


def test_a_cpu_worker_answers_a_warp_profile_job_with_an_error_naming_the_backend():
    b = squeeze_batch()
    served = {b.topology.hash: packb(b.topology.to_wire()), b.object.hash: packb(b.object.to_wire())}
    service = JobService(Simulator(), served.get, WorkerStats("t", SIMULATOR))
    jobs = [b.job(0, DEEPSIMHO_V1_WARP, "w"), b.job(0, DEEPSIMHO_V1, "c")]
    ok, reply = service.handle(packb({"v": 1, "kind": "jobs", "jobs": [j.to_wire() for j in jobs]}))
    assert ok
    w, c = results_from_wire(unpackb(reply))
    assert w.status == "error" and "--backend warp" in w.error and w.profile == "deepsimho-v1-warp"
    assert c.status == "ok" and c.stable
    # the CPU simulator itself refuses the profile too (a caller that bypasses the service)
    sim = Simulator()
    sim.add_hand_topology(b.topology)
    sim.add_object(b.object)
    r = sim.simulate(b.job(0, DEEPSIMHO_V1_WARP, "direct"))
    assert r.status == "error" and "mujoco-warp engine" in r.error and "--backend warp" in r.error


# ----------------------------------------------------------------------------- on Warp's CPU device


@needs_warp
def test_labels_of_the_benchmark_workload_agree_with_deepsimho_v1(wsim):
    """Ten rows of benchmarks/sim_throughput.py's workload (two of each kind), one batch of worlds."""
    pytest.importorskip("manifold3d")
    sys.path.insert(0, str(ROOT))
    from examples.make_example import make_configs

    b, kinds = make_configs(10, 0, 0.03)
    add(wsim, b)
    warp = wsim.simulate_batch(b.jobs(DEEPSIMHO_V1_WARP))
    ref = [cpu_sim(b).simulate(j) for j in b.jobs(DEEPSIMHO_V1)]
    d = [compare(w, r, t, free_fall=k == "floating") for w, r, t, k in zip(warp, ref, b.obj_trans, kinds)]
    assert np.median(d) < 0.5e-3
    assert [w.job_id for w in warp] == [j.job_id for j in b.jobs(DEEPSIMHO_V1_WARP)]
    assert all("rigid_fit_residual_m" in w.timing_s and w.timing_s["step"] > 0 for w in warp)


@needs_warp
def test_squeezes_slips_and_free_falls_agree_with_deepsimho_v1(wsim):
    b = squeeze_batch()
    add(wsim, b)
    warp = wsim.simulate_batch(b.jobs(DEEPSIMHO_V1_WARP))
    ref = [cpu_sim(b).simulate(j) for j in b.jobs(DEEPSIMHO_V1)]
    for i, (w, r) in enumerate(zip(warp, ref)):
        compare(w, r, b.obj_trans[i], free_fall=i == 2)
    assert warp[0].stable and warp[3].stable and warp[0].contact
    fall = warp[2]
    assert not fall.contact and fall.penetration_m == 0.0
    steps = np.arange(1, 11) * DEEPSIMHO_V1.trajectory_every_steps
    want = b.obj_trans[2] + np.outer([free_fall_m(k, DEEPSIMHO_V1.timestep_s) for k in steps], [0, 1, 0])
    np.testing.assert_allclose(fall.trajectory, want, atol=FREE_FALL_TOL_M)
    assert fall.displacement_m == pytest.approx(DEEPSIMHO_V1_WARP.sd_cap_m, abs=FREE_FALL_TOL_M)


@needs_warp
def test_each_world_has_its_own_gravity_and_a_row_does_not_depend_on_its_batch(wsim):
    b = squeeze_batch()
    add(wsim, b)
    jobs = b.jobs(DEEPSIMHO_V1_WARP)
    sideways = SimJob.of("sideways", hand_verts=b.hand_verts[2], hand=b.topology, obj=b.object,
                         obj_rot=b.obj_rot[2], obj_trans=b.obj_trans[2], profile=DEEPSIMHO_V1_WARP,
                         gravity_mps2=np.array([0.0, 0.0, -G]))  # away from the hand, 20 cm along +z
    together = wsim.simulate_batch(jobs + [sideways])
    alone = [wsim.simulate(j) for j in jobs + [sideways]]
    for t, a in zip(together, alone):  # deterministic mode: a row's label does not depend on its batch
        assert t.status == a.status == "ok"
        np.testing.assert_array_equal(t.trajectory, a.trajectory)
        assert t.displacement_m == a.displacement_m and t.contact == a.contact
    moved = together[-1].final_trans - b.obj_trans[2]
    np.testing.assert_allclose(moved, [0.0, 0.0, -DEEPSIMHO_V1.sd_cap_m], atol=FREE_FALL_TOL_M)
    np.testing.assert_allclose(together[2].final_trans - b.obj_trans[2], [0.0, DEEPSIMHO_V1.sd_cap_m, 0.0],
                               atol=FREE_FALL_TOL_M)


@needs_warp
def test_a_batch_of_two_objects_and_bad_rows_gets_one_result_per_job_in_order(wsim):
    a = squeeze_batch()
    v, f, lab = pads(0.001, half_size=0.025)
    # Another object (the cube's mesh 1 mm along y, in its own frame) and another hand topology.
    big = batch_of([v + [0, 0, 0.4]], f, lab, cube_object(centre=(0.0, 0.001, 0.0)), trans=[[0, 0, 0.4]],
                   rest=v + [0, 0, 0.4])
    assert big.topology.hash != a.topology.hash and big.object.hash != a.object.hash
    add(wsim, a, big)
    nan = SimJob.of("nan", hand_verts=a.hand_verts[0], hand=a.topology, obj=a.object, obj_rot=a.obj_rot[0],
                    obj_trans=np.array([np.nan, 0, 0]), profile=DEEPSIMHO_V1_WARP)
    unknown = job(a.hand_verts[0], a.topology, cube_object(half=0.03), profile=DEEPSIMHO_V1_WARP, job_id="unknown")
    wrong_hash = SimJob.of("hash", hand_verts=a.hand_verts[0], hand=a.topology, obj=a.object,
                           obj_rot=a.obj_rot[0], obj_trans=a.obj_trans[0], profile=DEEPSIMHO_V1_WARP)
    wrong_hash.profile_hash = "0" * 16
    grad = SimJob.of("grad", hand_verts=a.hand_verts[0], hand=a.topology, obj=a.object, obj_rot=a.obj_rot[0],
                     obj_trans=a.obj_trans[0], profile=DEEPSIMHO_V1_WARP, gradient=True)
    cpu_job = a.job(0, DEEPSIMHO_V1, "cpu")
    jobs = [a.job(0, DEEPSIMHO_V1_WARP, "a0"), big.job(0, DEEPSIMHO_V1_WARP, "big"), nan, unknown, wrong_hash,
            grad, cpu_job, a.job(3, DEEPSIMHO_V1_WARP, "a3")]
    rs = wsim.simulate_batch(jobs)
    assert [r.job_id for r in rs] == [j.job_id for j in jobs]
    assert [r.status for r in rs] == ["ok", "ok", "invalid", "error", "error", "error", "ok", "ok"]
    assert "obj_trans" in rs[2].error
    assert "unknown asset" in rs[3].error and cube_object(half=0.03).hash in rs[3].error
    assert "hash mismatch" in rs[4].error and "gradient" in rs[5].error
    # Another profile's job runs on the CPU, exactly as on a CPU worker.
    want = cpu_sim(a).simulate(cpu_job)
    assert rs[6].simulator == SIMULATOR and rs[6].displacement_m == want.displacement_m
    np.testing.assert_array_equal(rs[6].trajectory, want.trajectory)
    # Rows of each object are what they are in a batch of their own.
    for r, j in [(rs[0], jobs[0]), (rs[1], jobs[1]), (rs[7], jobs[7])]:
        np.testing.assert_array_equal(r.trajectory, wsim.simulate(j).trajectory)
    compare(rs[1], cpu_sim(big).simulate(big.job(0, DEEPSIMHO_V1, "big")), big.obj_trans[0])


@needs_warp
def test_the_missing_asset_error_and_the_service_hands_the_whole_batch_over(wsim):
    from simworker.warp_backend import WarpSimulator

    b = squeeze_batch()
    fresh = WarpSimulator(device="cpu")
    r = fresh.simulate(b.job(0, DEEPSIMHO_V1_WARP, "x"))  # no asset added
    assert r.status == "error" and r.error.startswith("unknown asset(s): ")
    assert b.topology.hash in r.error and b.object.hash in r.error

    served = {b.topology.hash: packb(b.topology.to_wire()), b.object.hash: packb(b.object.to_wire())}
    calls = []
    original = fresh.simulate_batch

    def spy(jobs):
        calls.append(len(jobs))
        return original(jobs)

    fresh.simulate_batch = spy
    service = JobService(fresh, served.get, WorkerStats("t", fresh.simulator, backend="warp", max_batch=256))
    jobs = [j.to_wire() for j in b.jobs(DEEPSIMHO_V1_WARP)]
    ok, reply = service.handle(packb({"v": 1, "kind": "jobs", "jobs": jobs + [{"job_id": "broken"}]}))
    assert ok and calls == [len(jobs)]
    rs = results_from_wire(unpackb(reply))
    assert [r.status for r in rs] == ["ok"] * len(jobs) + ["error"]
    snap = service.stats.snapshot()
    assert snap["backend"] == "warp" and snap["max_batch"] == 256 and snap["jobs"] == len(jobs) + 1


@needs_warp
def test_simworker_serve_backend_warp_labels_a_pool_s_jobs(tmp_path):
    """``simworker serve --backend warp --device cpu`` behind a real pool client, over Zenoh."""
    from trainer.labels.pool import PoolOptions, SimPool
    from zenoh_helpers import WorkerProcess, free_loopback_endpoint, unique_namespace, wait_until

    b = squeeze_batch()
    endpoint, ns = free_loopback_endpoint(), unique_namespace()
    with SimPool(PoolOptions(namespace=ns, listen=[endpoint], batch_size=8, query_timeout_s=300.0,
                             no_worker_timeout_s=300.0)) as pool:
        pool.add_assets(b.topology, b.object)
        worker = WorkerProcess(endpoint, ns, tmp_path, "--backend", "warp", "--device", "cpu")
        try:
            pool.wait_for_workers(1, 120)
            got = pool.map(b.jobs(DEEPSIMHO_V1_WARP))
            log = wait_until(lambda: "warp backend: mujoco-warp" in worker.log() and worker.log(), 30, "the log")
        finally:
            assert worker.stop() == 0
    ref = [cpu_sim(b).simulate(j) for j in b.jobs(DEEPSIMHO_V1)]
    for i, (g, r) in enumerate(zip(got, ref)):
        compare(g, r, b.obj_trans[i], free_fall=i == 2)
    assert "worlds per batch" in log


@needs_warp
def test_simworker_simulate_runs_a_warp_profile_on_the_warp_device(tmp_path):
    from simworker.configs import save_configs
    from simworker.results import load_results

    b = squeeze_batch()
    save_configs(tmp_path / "c.npz", b)
    p = subprocess.run([sys.executable, "-m", "simworker", "simulate", str(tmp_path / "c.npz"), "--out",
                        str(tmp_path / "r.npz"), "--profile", "deepsimho-v1-warp", "--device", "cpu"],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "profile deepsimho-v1-warp" in p.stdout
    r = load_results(tmp_path / "r.npz")
    assert str(r["profile"]) == "deepsimho-v1-warp" and str(r["simulator"]).startswith("mujoco-warp ")
    assert list(r["stable"]) == [True, bool(r["displacement"][1] < THR), False, True]
    assert set(r["status"]) == {"ok"}
