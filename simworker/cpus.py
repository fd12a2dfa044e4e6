"""How many CPUs this process may use (``simworker serve --procs 0``): the CPUs it may run on (its
affinity, e.g. ``docker run --cpuset-cpus``) and its cgroup's CPU quota (``docker run --cpus``,
a Kubernetes CPU limit), whichever is smaller; at least 1.

A quota of 1.5 CPUs gives 2 processes: the quota is a share of time, and a second process uses the half
CPU left over instead of leaving it idle.
"""

from __future__ import annotations

import os
from pathlib import Path

CGROUP_ROOT = Path("/sys/fs/cgroup")  # inside a container: the container's own cgroup


def _ceil_div(quota: int, period: int) -> int | None:
    return -(-quota // period) if quota > 0 and period > 0 else None


def cgroup_cpu_limit(root: str | Path | None = None) -> int | None:
    """The cgroup CPU quota under ``root`` rounded up to whole CPUs, or None where there is none.

    cgroup v2: ``root/cpu.max`` holds "QUOTA PERIOD" ("max PERIOD": no quota). cgroup v1:
    ``cpu.cfs_quota_us`` (-1: no quota) and ``cpu.cfs_period_us`` in ``root/cpu``, ``root/cpu,cpuacct``
    or ``root``. Missing or unreadable files mean no quota."""
    root = Path(CGROUP_ROOT if root is None else root)
    try:
        fields = (root / "cpu.max").read_text().split()
    except OSError:
        fields = None
    if fields is not None:
        if not fields or fields[0] == "max":
            return None
        try:
            return _ceil_div(int(fields[0]), int(fields[1]) if len(fields) > 1 else 100_000)
        except ValueError:
            return None
    for d in (root / "cpu", root / "cpu,cpuacct", root):
        try:
            quota = int((d / "cpu.cfs_quota_us").read_text())
            period = int((d / "cpu.cfs_period_us").read_text())
        except (OSError, ValueError):
            continue
        return _ceil_div(quota, period)
    return None


def affinity_cpus() -> int:
    """The CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def available_cpus(root: str | Path | None = None) -> int:
    """min(affinity, the cgroup quota in whole CPUs), at least 1: one worker process per CPU."""
    n = affinity_cpus()
    limit = cgroup_cpu_limit(root)
    if limit is not None:
        n = min(n, limit)
    return max(1, n)
