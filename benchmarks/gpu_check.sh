#!/usr/bin/env bash
# The device check, for a machine with a CUDA GPU (about 6 minutes on one GPU and 16 cores; budget 8):
#   1. a short Algorithm 1 run on CUDA (base, warm-up and joint stages) with 4 local workers, bf16 autocast;
#   2. that checkpoint resumed on the CPU for a few more joint steps, and evaluated on the CPU;
#   3. benchmarks/train_throughput.py on CUDA: images/s of the base stage, joint-stage steps/s, the
#      waited-for-labels fraction and the worker cores needed, synthetic-cpu and DexYCB-shaped;
#   4. benchmarks/warp_check.py on CUDA (installs the warp extra if it is missing).
# Figures go to $OUT (default out/gpu_check): gpu_check.log, throughput.json, the runs' metrics.jsonl.
#
#   scripts/setup.sh trainer && benchmarks/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=${OUT:-out/gpu_check}
mkdir -p "$OUT"
exec > >(tee "$OUT/gpu_check.log") 2>&1
"$PY" - <<'EOF'
import torch
assert torch.cuda.is_available(), "no CUDA device: this check is for a GPU machine"
print("torch", torch.__version__, "CUDA", torch.version.cuda, torch.cuda.get_device_name(0))
EOF
start=$(date +%s)
"$PY" -m trainer synth --out "$OUT/synth" --num 160 --image-size 224 --local-workers 4 --quiet
common=(data.root="$OUT/synth" out_dir="$OUT/run" pool.local_workers=4 pool.label_cache="$OUT/labels.sqlite"
        model.ik_steps=300 train.log_every=10 train.checkpoint_every=0 train.batch_size=32)
echo "== 1. Algorithm 1 on CUDA"
"$PY" -m trainer train --config synthetic-cpu --no-resume "${common[@]}" train.device=cuda train.amp=true \
  train.base_steps=60 train.warmup_steps=20 train.joint_steps=30
echo "== 2. resumed on the CPU (10 more joint steps), evaluated on the CPU"
"$PY" -m trainer train --config synthetic-cpu "${common[@]}" train.device=cpu train.amp=true \
  train.base_steps=60 train.warmup_steps=20 train.joint_steps=40
"$PY" -m trainer evaluate --checkpoint "$OUT/run/checkpoint.pt" --device cpu --local-workers 4
"$PY" - "$OUT/run/metrics.jsonl" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print("devices in the log:", sorted({r.get("device") for r in rows}), "rows:", len(rows))
last = [r for r in rows if r.get("device", "").startswith("cuda") and "labels_per_s" in r][-1]
print("on CUDA, last joint row:", {k: last.get(k) for k in ("step", "waited_fraction", "labels_per_s",
      "labels_per_s_unwaited", "worker_s_per_label", "workers_needed", "workers")})
EOF
echo "== 3. throughput on CUDA"
"$PY" benchmarks/train_throughput.py --data "$OUT/synth" --device cuda --local-workers 4 --num-workers 4 \
  --base-steps 8 --joint-steps 6 --json "$OUT/throughput.json"
"$PY" benchmarks/train_throughput.py --data "$OUT/synth" --device cuda --amp --local-workers 4 --num-workers 4 \
  --base-steps 8 --joint-steps 2 --shapes dexycb --json "$OUT/throughput_amp.json"
echo "== 4. the MuJoCo Warp labelling backend on CUDA (agreement with deepsimho-v1, labels/s)"
if "$PY" -c "import mujoco_warp" 2>/dev/null || "$PY" -m pip install -q -e ".[warp]"; then
  "$PY" benchmarks/warp_check.py --device cuda:0
else
  echo "the warp extra could not be installed here: step 4 skipped"
fi
echo "gpu_check done in $(( $(date +%s) - start )) s"
