#!/usr/bin/env bash
# The main job on the embedded default, from a fresh machine: set up .venv, generate a small synthetic
# data set (procedural hand, YCB-like objects) labelled by 2 local MuJoCo workers, train the base
# network and DeepSim with Algorithm 1, evaluate, and print the paper's table. Leaves the JSON table and
# pictures in out/demo. About 17 minutes on 2 cores from scratch; DEEPSIMHO_DEMO_SCALE=0.2 for a quick look.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh trainer
exec "${DEEPSIMHO_VENV:-.venv}/bin/trainer" demo --local-workers 2 --out out/demo --data out/demo/synth "$@"
