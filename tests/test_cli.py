"""`simworker simulate` and `simworker export-scene` as a user runs them."""

import hashlib
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from helpers import cube_object, pads, run_main
from simworker.configs import ConfigBatch, load_configs, save_configs
from simworker.results import atomic_write, load_results
from protocol import HandTopology, get_profile


def run_cli(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "simworker", *map(str, args)], capture_output=True, text=True, timeout=300)
    if check:
        assert p.returncode == 0, p.stderr
    return p


def refused(capsys, *args):
    """A ``simworker ARGS`` that must stop with a usage error, run in this process (helpers.run_main)."""
    from simworker.cli import main

    return run_main(capsys, main, *args)


def sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def mixed_batch() -> ConfigBatch:
    """Stable squeezes, one-sided touches and free falls, at several poses."""
    rows, rots, trans = [], [], []
    rng = np.random.default_rng(0)
    v0, f, lab = pads(0.001)
    for i in range(8):
        v = v0.copy()
        if i % 4 == 1:
            v[lab == 1] += [0.03, 0.0, 0.0]  # one pad pulled away
        if i % 4 == 2:
            v += [0.0, 0.0, 0.2]  # hand far away
        if i % 4 == 3:
            v, _, _ = pads(0.0025)
        t = rng.normal(size=3) * 0.05
        rows.append(v + t)
        rots.append(np.eye(3))
        trans.append(t)
    return ConfigBatch(HandTopology(f, lab), cube_object(), np.array(rows), np.array(rots), np.array(trans))


@pytest.fixture
def configs(tmp_path):
    path = tmp_path / "configs.npz"
    save_configs(path, mixed_batch())
    return path


def test_simulate_writes_the_documented_results(configs, tmp_path):
    out = tmp_path / "results.npz"
    p = run_cli("simulate", configs, "--out", out)
    assert "8 configurations" in p.stdout
    r = load_results(out)
    n = 8
    assert r["displacement"].shape == (n,) and r["stable"].dtype == bool and r["contact"].dtype == bool
    assert r["final_trans"].shape == (n, 3) and r["final_rot"].shape == (n, 3, 3)
    assert r["trajectory"].shape == (n, 10, 3) and r["penetration"].shape == (n,)
    assert list(r["status"]) == ["ok"] * n and list(r["error"]) == [""] * n
    assert str(r["profile"]) == "deepsimho-v1" and str(r["simulator"]) == f"mujoco {mujoco.__version__}"
    np.testing.assert_array_equal(r["stable"], r["displacement"] < 0.01)
    assert list(r["stable"]) == [True, False, False, True] * 2
    assert list(r["contact"]) == [True, True, False, True] * 2


def test_results_are_bit_identical_across_runs_and_procs(configs, tmp_path):
    outs = []
    for name, procs in [("a", 1), ("b", 1), ("c", 2)]:
        out = tmp_path / f"{name}.npz"
        run_cli("simulate", configs, "--out", out, "--procs", procs, "--quiet")
        outs.append(sha(out))
    assert outs[0] == outs[1] == outs[2]


def test_fast_profile_runs_and_names_itself(configs, tmp_path):
    out = tmp_path / "fast.npz"
    run_cli("simulate", configs, "--out", out, "--profile", "deepsimho-v1-fast", "--quiet")
    exact = tmp_path / "exact.npz"
    run_cli("simulate", configs, "--out", exact, "--quiet")
    r, e = load_results(out), load_results(exact)
    assert str(r["profile"]) == "deepsimho-v1-fast"
    np.testing.assert_array_equal(r["stable"], e["stable"])
    np.testing.assert_allclose(r["displacement"], e["displacement"], atol=1e-3)


def test_bad_rows_are_invalid_and_the_rest_unaffected(configs, tmp_path):
    good = load_configs(configs)
    bad = load_configs(configs)
    bad.hand_verts[2, 5, 1] = np.nan
    bad.obj_trans[4, 0] = np.inf
    bad.obj_rot[5] = np.diag([1.0, 1.0, -1.0])  # a reflection, not a rotation
    _, _, lab = pads(0.001)
    bad.hand_verts[6, lab == 1] = bad.hand_verts[6, lab == 1] * [1.0, 1.0, 0.0]  # part 1 squashed flat
    save_configs(tmp_path / "bad.npz", bad)
    run_cli("simulate", tmp_path / "bad.npz", "--out", tmp_path / "bad_res.npz", "--procs", 2)
    run_cli("simulate", configs, "--out", tmp_path / "good_res.npz", "--quiet")
    b, g = load_results(tmp_path / "bad_res.npz"), load_results(tmp_path / "good_res.npz")
    bad_rows = {2: "hand_verts: 1 NaN/Inf", 4: "obj_trans: 1 NaN/Inf", 5: "obj_rot: not a rotation",
                6: "hand part 1 is degenerate"}
    for i in range(len(good)):
        if i in bad_rows:
            assert b["status"][i] == "invalid"
            assert b["error"][i].startswith(bad_rows[i]), b["error"][i]
            assert np.isnan(b["displacement"][i]) and not b["stable"][i]
        else:
            assert b["status"][i] == "ok"
            for k in ("displacement", "final_trans", "final_rot", "trajectory", "penetration", "contact"):
                np.testing.assert_array_equal(b[k][i], g[k][i])


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


def _arrays():
    b = mixed_batch()
    return dict(hand_verts=b.hand_verts, hand_faces=b.topology.faces, hand_parts=b.topology.parts,
                obj_verts=b.object.verts, obj_faces=b.object.faces, obj_rot=b.obj_rot, obj_trans=b.obj_trans)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: a.pop("obj_faces"), "missing array 'obj_faces'"),
        (lambda a: a.pop("hand_parts"), "missing array 'hand_parts' (or 'hand_weights')"),
        (lambda a: a.update(hand_verts=a["hand_verts"][..., :2]), "hand_verts: expected shape (N, N, 3)"),
        (lambda a: a.update(obj_rot=a["obj_rot"][:3]), "obj_rot: expected shape (8, 3, 3), got (3, 3, 3)"),
        (lambda a: a.update(hand_faces=a["hand_faces"].astype(np.float64)), "hand_faces: expected integer dtype"),
        (lambda a: a.update(hand_parts=a["hand_parts"][:-1]), "hand_parts: expected shape"),
        (lambda a: a.update(hand_faces=a["hand_faces"] + 1000), "hand_faces: face indices must lie in"),
        (lambda a: a.update(obj_faces=a["obj_faces"][:-1]), "not watertight"),
        (lambda a: a.update(obj_verts=a["obj_verts"] * np.nan), "vertices contain NaN"),
        (lambda a: a.update(hand_verts=a["hand_verts"][:0]), "no configurations"),
        (lambda a: a.update(obj_trans=np.array([{"a": 1}] * 8, dtype=object)), "cannot be read without pickle"),
    ],
)
def test_unusable_file_exits_2_with_one_line_and_writes_nothing(tmp_path, change, message, capsys):
    arrays = _arrays()
    change(arrays)
    cfg = _write(tmp_path / "c.npz", **arrays)
    out = tmp_path / "r.npz"
    out.write_bytes(b"previous results")
    p = refused(capsys, "simulate", cfg, "--out", out)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("simworker: error: ") and message in lines[0], p.stderr
    assert out.read_bytes() == b"previous results"
    # nothing written beside them either: no results, no temporary file left behind (any order of listing)
    assert {x.name for x in tmp_path.iterdir()} == {"c.npz", "r.npz"}


def test_not_an_npz_and_a_missing_file_exit_2(tmp_path, capsys):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    for path, msg in [(junk, "not a readable .npz"), (tmp_path / "none.npz", "no such file")]:
        p = refused(capsys, "simulate", path, "--out", tmp_path / "r.npz")
        assert p.returncode == 2 and msg in p.stderr
    assert not (tmp_path / "r.npz").exists()


def test_unknown_profile_exits_2(configs, tmp_path, capsys):
    p = refused(capsys, "simulate", configs, "--out", tmp_path / "r.npz", "--profile", "nope")
    assert p.returncode == 2 and "unknown simulation profile 'nope'" in p.stderr


def test_a_file_written_atomically_is_the_old_one_or_the_new_one_never_a_part(tmp_path):
    """atomic_write, the one way the project writes a file another process reads or resumes from: two writers
    at once each have their own temporary file and the last rename wins; a block that raises leaves the
    old file and no temporary one."""
    path = tmp_path / "state.json"
    with atomic_write(path, "w") as a, atomic_write(path, "w") as b:
        a.write("first")
        b.write("second")
        assert not path.exists() and len(list(tmp_path.iterdir())) == 2  # neither is visible before its rename
    assert path.read_text() == "first" and list(tmp_path.iterdir()) == [path]  # a renamed last
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # the mode open() gives, readable where it should be
    with pytest.raises(RuntimeError, match="mid-write"):
        with atomic_write(path, "w") as f:
            f.write("half")
            raise RuntimeError("stopped mid-write")
    assert path.read_text() == "first" and list(tmp_path.iterdir()) == [path]


def test_hand_weights_give_parts_by_argmax(tmp_path):
    arrays = _arrays()
    parts = arrays.pop("hand_parts")
    weights = np.full((len(parts), 3), 0.1)
    weights[np.arange(len(parts)), parts] = 0.8
    cfg = _write(tmp_path / "w.npz", **arrays, hand_weights=weights)
    run_cli("simulate", cfg, "--out", tmp_path / "w_res.npz", "--quiet")
    run_cli("simulate", _write(tmp_path / "p.npz", **_arrays()), "--out", tmp_path / "p_res.npz", "--quiet")
    w, p = load_results(tmp_path / "w_res.npz"), load_results(tmp_path / "p_res.npz")
    np.testing.assert_array_equal(w["displacement"], p["displacement"])


def test_export_scene_opens_in_mujoco_and_reproduces_the_run(configs, tmp_path):
    run_cli("simulate", configs, "--out", tmp_path / "r.npz", "--quiet")
    r = load_results(tmp_path / "r.npz")
    for index in (0, 1):
        out = tmp_path / f"scene{index}"
        p = run_cli("export-scene", configs, "--index", index, "--out", out)
        assert "scene.xml" in p.stdout
        model = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))  # as the viewer loads it
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "initial"))
        start = data.qpos[:3].copy()
        np.testing.assert_array_equal(start, load_configs(configs).obj_trans[index])
        for _ in range(100):
            mujoco.mj_step(model, data)
        assert np.linalg.norm(data.qpos[:3] - start) == pytest.approx(r["displacement"][index], abs=1e-9)


def test_export_scene_refuses_a_bad_index(configs, tmp_path, capsys):
    p = refused(capsys, "export-scene", configs, "--index", 99, "--out", tmp_path / "s")
    assert p.returncode == 2 and "out of range" in p.stderr


@pytest.mark.parametrize("start_method", ["spawn", "forkserver"])
def test_results_do_not_depend_on_how_workers_start(start_method):
    from protocol import DEEPSIMHO_V1
    from simworker.batch import simulate_configs

    batch = mixed_batch()
    one = simulate_configs(batch, DEEPSIMHO_V1, procs=1)
    two = simulate_configs(batch, DEEPSIMHO_V1, procs=2, start_method=start_method, chunk_size=3)
    assert [r.job_id for r in two] == [str(i) for i in range(len(batch))]
    for a, b in zip(one, two):
        assert a.displacement_m == b.displacement_m and a.penetration_m == b.penetration_m
        np.testing.assert_array_equal(a.trajectory, b.trajectory)


def test_decompose_fills_the_cache_that_simulate_then_reads(tmp_path):
    import trimesh

    a = trimesh.creation.box(extents=[0.06, 0.02, 0.02])
    b = trimesh.creation.box(extents=[0.02, 0.06, 0.02])
    b.apply_translation([0.02, 0.02, 0])
    l_shape = a.union(b, engine="manifold")
    mesh = tmp_path / "l_shape.obj"
    l_shape.export(mesh)
    cache = tmp_path / "cache"
    p = run_cli("decompose", mesh, "--cache-dir", cache)
    assert "(coacd," in p.stdout and "convex pieces" in p.stdout
    assert len(list((cache / "coacd").glob("*.npz"))) == 1
    p = run_cli("decompose", mesh, "--cache-dir", cache)
    assert "(cache," in p.stdout
    # A CONFIGS file with exactly that mesh simulates from the cache, without running CoACD.
    loaded = trimesh.load(mesh, force="mesh", process=False)
    from protocol import ObjectMesh

    v, f, lab = pads(0.0)
    batch = ConfigBatch(HandTopology(f, lab), ObjectMesh(loaded.vertices, loaded.faces), np.array([v + [0, 0, 1.0]]),
                        np.eye(3)[None], np.zeros((1, 3)))
    save_configs(tmp_path / "c.npz", batch)
    p = run_cli("simulate", tmp_path / "c.npz", "--out", tmp_path / "r.npz", "--cache-dir", cache)
    assert "decomposed the object" not in p.stderr
    p = run_cli("decompose", tmp_path / "c.npz", "--cache-dir", cache)
    assert "(cache," in p.stdout
    p = run_cli("decompose", tmp_path / "missing.obj", check=False)
    assert p.returncode == 2 and "not a readable mesh" in p.stderr


# The labels of mixed_batch(), recorded with mujoco 4.0.1 (pinned). MuJoCo's floating point is not
# bit-identical across CPUs (its SIMD paths differ: these values and the content hash recorded on
# another machine differed in the last bits), so the values are compared to 0.1 um; the exact bytes
# are compared between two runs on this machine, and the labels that are decisions exactly.
GOLDEN_LABELS = {
    "deepsimho-v1": ([0.000235659375, 0.0245969384, 0.19796, 0.000235659375, 0.000235659375, 0.024596939, 0.19796,
                      0.000235659375], [1, 0, 0, 1, 1, 0, 0, 1], [1, 1, 0, 1, 1, 1, 0, 1]),
    "deepsimho-v1-fast": ([0.000235659375, 0.0245969395, 0.19796, 0.000235659375, 0.000235659375, 0.0245969395,
                           0.19796, 0.000235659375], [1, 0, 0, 1, 1, 0, 0, 1], [1, 1, 0, 1, 1, 1, 0, 1]),
}


def content_hash(r: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(r):
        a = np.ascontiguousarray(r[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]


@pytest.mark.parametrize("profile", sorted(GOLDEN_LABELS))
def test_the_labels_of_a_fixed_input_do_not_change(configs, tmp_path, profile):
    runs = []
    for k in range(2):
        out = tmp_path / f"results{k}.npz"
        run_cli("simulate", configs, "--out", out, "--profile", profile, "--quiet")
        runs.append(load_results(out))
    assert content_hash(runs[0]) == content_hash(runs[1])  # the same bytes, run after run
    r = runs[0]
    sd, stable, contact = GOLDEN_LABELS[profile]
    assert list(r["status"]) == ["ok"] * 8
    assert r["stable"].astype(int).tolist() == stable and r["contact"].astype(int).tolist() == contact
    np.testing.assert_allclose(r["displacement"], sd, rtol=0, atol=1e-7)
    assert np.all(r["penetration"] == 0.0)
    assert str(r["profile"]) == profile and str(r["profile_hash"]) == get_profile(profile).hash
