#!/usr/bin/env bash
# Set up ./.venv with everything (worker, trainer, test tools) and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh trainer,dev
exec "${DEEPSIMHO_VENV:-.venv}/bin/python" -m pytest -q "$@"
