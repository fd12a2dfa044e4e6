"""The ``simworker`` command's process entry point (``simworker`` and ``python -m simworker``).

One simulation runs per process, so multithreaded BLAS would only start threads that steal the cores
the other worker processes need (seen as 6% of CPU time in compile-heavy runs). OpenBLAS, MKL and
OpenMP read their thread counts once, when numpy loads, so the limit is set here, before anything
imports numpy. Worker processes started from here (``serve --procs N`` children, ``simulate --procs N``
children) inherit the environment. A user's value is kept. Nothing else in the package sets them:
importing ``simworker`` from another program (the trainer, a notebook) leaves its threads alone.
"""

import os

SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_thread_env(env: dict | None = None) -> dict:
    """``env`` (default: this process's environment) with one BLAS/OpenMP thread unless set already."""
    env = os.environ if env is None else env
    for var in SINGLE_THREAD_ENV:
        env.setdefault(var, "1")
    return env


def main() -> int:
    single_thread_env()
    from .cli import main as cli_main  # numpy loads here, after the limit

    return cli_main()
