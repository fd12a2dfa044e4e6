"""The label cache's integrity: what it answers (same job, profile and simulator only; ok results only),
a writer killed mid-write, and two processes sharing one file."""

import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from helpers import fake_job, fake_result
from protocol import STATUS_DIVERGED, STATUS_OK
from simworker.engine import SIMULATOR
from trainer.labels.cache import TABLE, LabelCache, job_key

ROOT = Path(__file__).resolve().parents[1]


def run_script(body: str, *args) -> subprocess.Popen:
    code = "from helpers import fake_job, fake_result\n" + textwrap.dedent(body)
    env = {"PYTHONPATH": f"{ROOT}:{ROOT / 'tests'}", "PATH": "/usr/bin:/bin"}
    return subprocess.Popen([sys.executable, "-c", code, *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_answers_only_the_same_job_profile_and_simulator(tmp_path):
    cache = LabelCache(tmp_path / "c.sqlite")
    assert cache.simulator == SIMULATOR
    jobs = [fake_job(i) for i in range(4)]
    assert cache.put(jobs[0], fake_result(jobs[0], 0, SIMULATOR))
    # not stored: an error (may be transient), a result of another simulator, a result of another profile hash
    assert not cache.put(jobs[1], fake_result(jobs[1], 1, SIMULATOR, status=STATUS_DIVERGED))
    assert not cache.put(jobs[2], fake_result(jobs[2], 2, "mujoco 9.9.9"))
    stale = fake_result(jobs[3], 3, SIMULATOR)
    stale.profile_hash = "cd" * 8
    assert not cache.put(jobs[3], stale)
    assert len(cache) == 1 and cache.refused == 1
    got = cache.get_many(jobs)
    assert got[0].displacement_m == 0.0 and got[0].status == STATUS_OK and got[1:] == [None, None, None]
    renamed = fake_job(0)
    renamed.job_id = "other-id"
    assert cache.get(renamed).job_id == "other-id"  # the key never includes the job id
    assert cache.get(fake_job(0, profile_hash="cd" * 8)) is None  # another profile version
    cache.close()
    # The same file opened for another simulator (a MuJoCo upgrade) answers nothing of the old one.
    upgraded = LabelCache(tmp_path / "c.sqlite", simulator="mujoco 9.9.9")
    assert upgraded.get(jobs[0]) is None and len(upgraded) == 0
    assert upgraded.counters() == {"hits": 2, "misses": 5}  # 1 hit of 4, then 1 of 1, 0 of 1, and this one
    upgraded.close()


def test_rows_of_the_first_schema_are_never_read(tmp_path):
    """The first schema had no simulator in its key: its rows may come from another MuJoCo version."""
    path = tmp_path / "old.sqlite"
    j = fake_job(0)
    db = sqlite3.connect(path)
    db.execute("CREATE TABLE labels (key TEXT PRIMARY KEY, profile_hash TEXT, result BLOB)")
    db.execute("INSERT INTO labels VALUES (?, ?, ?)", (job_key(j), j.profile_hash, b"\x00"))
    db.commit()
    db.close()
    cache = LabelCache(path)
    assert cache.get(j) is None and len(cache) == 0


WRITER = """
    import sys
    from trainer.labels.cache import LabelCache
    cache = LabelCache(sys.argv[1])
    for i in range(10**9):
        j = fake_job(i)
        cache.put(j, fake_result(j, i, cache.simulator))
"""


def test_a_writer_killed_mid_write_leaves_a_consistent_cache(tmp_path):
    path = tmp_path / "c.sqlite"
    writer = run_script(WRITER, path)
    try:
        deadline = time.monotonic() + 120
        n = 0
        while n < 300:  # wait until it has committed rows (and is writing more)
            assert writer.poll() is None, writer.stderr.read()
            assert time.monotonic() < deadline, "the writer committed nothing"
            time.sleep(0.05)
            if path.exists():
                try:
                    n = sqlite3.connect(path, timeout=5).execute(f"SELECT COUNT(*) FROM {TABLE}").fetchone()[0]
                except sqlite3.OperationalError:  # the table is not created yet
                    n = 0
        writer.send_signal(signal.SIGKILL)
    finally:
        writer.kill()
        writer.wait()
    assert writer.returncode == -signal.SIGKILL
    cache = LabelCache(path)
    assert cache._db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    n = len(cache)
    assert n >= 300
    # every committed row reads back whole, as the job it belongs to (rows are written in index order)
    got = cache.get_many([fake_job(i) for i in range(n)])
    assert [r.displacement_m for r in got] == [float(i) for i in range(n)]
    np.testing.assert_array_equal(got[-1].trajectory, np.full((5, 3), float(n - 1)))
    # and the cache takes new rows after the kill
    j = fake_job(10**6)
    assert cache.put(j, fake_result(j, 7, SIMULATOR)) and cache.get(j).displacement_m == 7.0


SHARER = """
    import sys
    from trainer.labels.cache import LabelCache
    path, first, n, shared = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    cache = LabelCache(path)
    # its own rows, then rows both processes write; after each put, read back everything written so far
    own = list(range(first, first + n)) + list(range(10**5, 10**5 + shared))
    for k, i in enumerate(own):
        j = fake_job(i)
        if cache.get(j) is None:
            cache.put(j, fake_result(j, i, cache.simulator))
        if k % 20 == 0:
            got = cache.get_many([fake_job(x) for x in own[:k + 1]])
            assert all(r is not None and r.displacement_m == x for r, x in zip(got, own[:k + 1])), "lost a row"
    print(cache.hits, cache.misses)
"""


def test_two_processes_share_one_cache_and_its_counters(tmp_path):
    path = tmp_path / "c.sqlite"
    LabelCache(path).close()  # create the file and its tables once
    procs = [run_script(SHARER, path, first, 150, 100) for first in (0, 1000)]
    outs = [p.communicate(timeout=240) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    hits, misses = (sum(int(o.split()[k]) for o, _ in outs) for k in (0, 1))
    cache = LabelCache(path)
    assert cache._db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert len(cache) == 2 * 150 + 100  # each row once
    got = cache.get_many([fake_job(i) for i in [*range(150), *range(1000, 1150), *range(10**5, 10**5 + 100)]])
    assert all(r is not None for r in got)
    # The shared counters add up both processes' lookups exactly (and this last one: 400 hits).
    assert cache.counters() == {"hits": hits + 400, "misses": misses}
    # every shared row was missed at most twice (once per process) and own rows once
    assert 2 * 150 + 100 <= misses <= 2 * 150 + 2 * 100
