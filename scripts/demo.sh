#!/usr/bin/env bash
# What the project does, from a fresh machine: set up .venv, simulate 200 synthetic grasps with 2 local
# MuJoCo workers, make predictions of the stable ones at the paper's error level, refine them with
# trainer refine and the default DeepSim surrogate, and print the paper's table before and after; the
# files and a sheet of pictures go to out/demo. About 3 minutes on 2 cores after the install.
# The whole training pipeline (synthetic images, training with DeepSim, evaluation): scripts/demo.sh --train
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh trainer
exec "${DEEPSIMHO_VENV:-.venv}/bin/trainer" demo --local-workers 2 --out out/demo --data out/demo/synth "$@"
