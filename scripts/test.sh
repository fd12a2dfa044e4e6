#!/usr/bin/env bash
# Set up ./.venv with everything (worker, trainer, test tools) and run the whole test suite, in
# $DEEPSIMHO_TEST_PROCS processes (default 2: most tests keep one core busy, so two share a 2-core machine;
# 0 runs them in this process). Arguments go to pytest, e.g. `scripts/test.sh tests/test_pool.py -x`.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh trainer,dev
exec "${DEEPSIMHO_VENV:-.venv}/bin/python" -m pytest -q -n "${DEEPSIMHO_TEST_PROCS:-2}" "$@"
