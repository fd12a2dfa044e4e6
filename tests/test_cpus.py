"""`simworker serve --procs 0`: one process per CPU the worker may use, its affinity within the cgroup's CPU
quota (cgroup v1 and v2 files written here, as a container sees them under /sys/fs/cgroup)."""

import os

import pytest

from simworker import cpus


@pytest.fixture
def eight_cpus(monkeypatch):
    """An affinity of 8 CPUs, above every quota below."""
    monkeypatch.setattr(cpus, "affinity_cpus", lambda: 8)


def test_a_cgroup_v2_quota_is_rounded_up_to_whole_cpus(tmp_path, eight_cpus):
    (tmp_path / "cpu.max").write_text("150000 100000\n")  # docker run --cpus 1.5
    assert cpus.cgroup_cpu_limit(tmp_path) == 2
    assert cpus.available_cpus(tmp_path) == 2
    (tmp_path / "cpu.max").write_text("50000 100000\n")  # half a CPU: still one process
    assert cpus.available_cpus(tmp_path) == 1
    (tmp_path / "cpu.max").write_text("400000 100000\n")
    assert cpus.available_cpus(tmp_path) == 4


def test_no_v2_quota_leaves_the_affinity(tmp_path, eight_cpus):
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert cpus.cgroup_cpu_limit(tmp_path) is None
    assert cpus.available_cpus(tmp_path) == 8


def test_a_quota_above_the_affinity_leaves_the_affinity(tmp_path, eight_cpus):
    (tmp_path / "cpu.max").write_text("1600000 100000\n")
    assert cpus.cgroup_cpu_limit(tmp_path) == 16 and cpus.available_cpus(tmp_path) == 8


@pytest.mark.parametrize("folder", ["cpu", "cpu,cpuacct", "."])
def test_a_cgroup_v1_quota(tmp_path, eight_cpus, folder):
    d = tmp_path / folder
    d.mkdir(exist_ok=True)
    (d / "cpu.cfs_quota_us").write_text("250000\n")
    (d / "cpu.cfs_period_us").write_text("100000\n")
    assert cpus.cgroup_cpu_limit(tmp_path) == 3 and cpus.available_cpus(tmp_path) == 3
    (d / "cpu.cfs_quota_us").write_text("-1\n")  # no quota
    assert cpus.cgroup_cpu_limit(tmp_path) is None and cpus.available_cpus(tmp_path) == 8


def test_missing_or_unreadable_files_leave_the_affinity(tmp_path, eight_cpus):
    assert cpus.cgroup_cpu_limit(tmp_path / "nothing-here") is None
    assert cpus.available_cpus(tmp_path / "nothing-here") == 8
    (tmp_path / "cpu.max").write_text("garbage\n")
    assert cpus.available_cpus(tmp_path) == 8


def test_the_affinity_is_this_process_s():
    if hasattr(os, "sched_getaffinity"):
        assert cpus.affinity_cpus() == len(os.sched_getaffinity(0))
    assert cpus.available_cpus() >= 1  # this machine's own cgroup, whatever it says


def test_serve_procs_0_asks_for_the_available_cpus(tmp_path, monkeypatch, eight_cpus):
    import simworker.serve
    from simworker.cli import build_parser

    (tmp_path / "cpu.max").write_text("300000 100000\n")
    monkeypatch.setattr(cpus, "CGROUP_ROOT", tmp_path)
    seen = []
    monkeypatch.setattr(simworker.serve, "serve_main", lambda opts: seen.append(opts.procs) or 0)
    for procs, want in (("0", 3), ("5", 5)):
        args = build_parser().parse_args(["serve", "--procs", procs])
        assert args.func(args) == 0
        assert seen[-1] == want
