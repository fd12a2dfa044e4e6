#!/usr/bin/env bash
# The device check, for a machine with a CUDA GPU (about 6 minutes on one GPU and 16 cores; budget 8):
#   0. the project from source on the machine's own Python and torch; the wheels it lacks installed from
#      .gpu_wheels/core (gathered here by scripts/gpu_wheels.py; nothing is fetched there);
#   1. a short Algorithm 1 run on CUDA (base, warm-up and joint stages) with 4 local workers, bf16 autocast;
#   2. that checkpoint resumed on the CPU for a few more joint steps, and evaluated on the CPU;
#   3. benchmarks/train_throughput.py on CUDA: images/s of the base stage, joint-stage steps/s, the
#      waited-for-labels fraction and the worker cores needed, synthetic-cpu and DexYCB-shaped;
#   4. benchmarks/warp_check.py on CUDA, when warp-lang is installed or its parts are all in
#      .gpu_wheels/warp_parts/ (joined and checked against .gpu_wheels/warp/warp-lang.sha256).
# Without CUDA the same steps run on the CPU at a toy size (the dry run: the script's every path but the
# GPU's), and step 4 is skipped. Figures go to $OUT (default out/gpu_check): gpu_check.log,
# throughput.json, the runs' metrics.jsonl. docs/environment.md says how the wheels travel.
#
#   benchmarks/gpu_check.sh                       # PYTHON=... to choose the interpreter
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PYTHON:-}" ]; then
  if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
PY=$PYTHON
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"  # the project from source, on whatever torch is there
OUT=${OUT:-out/gpu_check}
mkdir -p "$OUT"
exec > >(tee "$OUT/gpu_check.log") 2>&1
start=$(date +%s)

echo "== 0. environment"
if ! "$PY" -c "import mujoco, zenoh, igl, coacd, manifold3d, trimesh" 2>/dev/null; then
  [ -d .gpu_wheels/core ] || { echo "missing packages and no .gpu_wheels/core: run scripts/gpu_wheels.py here first"; exit 2; }
  "$PY" -m pip install --quiet --disable-pip-version-check --no-index --find-links .gpu_wheels/core \
    "mujoco==4.0.1" "eclipse-zenoh==1.10.2" "libigl==2.6.3" "coacd==1.0.14" "manifold3d==4.0.0" trimesh
fi
if ls .gpu_wheels/warp_parts/*.part* >/dev/null 2>&1 && ! "$PY" -c "import warp" 2>/dev/null; then
  whl=$(awk '{print $2}' .gpu_wheels/warp/warp-lang.sha256)
  cat .gpu_wheels/warp_parts/"$whl".part* > ".gpu_wheels/$whl"
  (cd .gpu_wheels && sha256sum -c warp/warp-lang.sha256)
  "$PY" -m pip install --quiet --disable-pip-version-check --no-index --find-links .gpu_wheels/core \
    --find-links .gpu_wheels "warp-lang==1.20.1" "mujoco-warp==4.0.0"
fi
DEVICE=$("$PY" -c "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')")
"$PY" - <<'EOF'
import mujoco, torch, zenoh
cuda = torch.cuda.is_available()
print("torch", torch.__version__, "CUDA", torch.version.cuda, torch.cuda.get_device_name(0) if cuda else "(no GPU)",
      "| mujoco", mujoco.__version__, "| zenoh", zenoh.__version__ if hasattr(zenoh, "__version__") else "?")
EOF
if [ "$DEVICE" = cuda ]; then
  IMG=224; NUM=160; W=4; AMP=true; STEPS=(train.base_steps=60 train.warmup_steps=20 train.joint_steps=30)
  MORE=(train.base_steps=60 train.warmup_steps=20 train.joint_steps=40); BATCH=32
  TP=(--data "$OUT/synth" --base-steps 8 --joint-steps 6)
else
  echo "no CUDA device: the CPU fallback at a toy size (every step but the GPU's; step 4 skipped)"
  IMG=64; NUM=24; W=2; AMP=false; STEPS=(train.base_steps=4 train.warmup_steps=2 train.joint_steps=3)
  MORE=(train.base_steps=4 train.warmup_steps=2 train.joint_steps=5); BATCH=4
  TP=(--data "$OUT/synth224" --num 24 --shapes synthetic-cpu --base-steps 2 --joint-steps 2)  # it measures at 224 px
fi
"$PY" -m trainer synth --out "$OUT/synth" --num "$NUM" --image-size "$IMG" --local-workers "$W" --quiet
common=(data.root="$OUT/synth" out_dir="$OUT/run" pool.local_workers="$W" pool.label_cache="$OUT/labels.sqlite"
        model.ik_steps=300 train.log_every=10 train.checkpoint_every=0 train.batch_size="$BATCH")
[ "$DEVICE" = cpu ] && common+=(model.image_size="$IMG" model.backbone=resnet18 data.max_test_samples=8)
echo "== 1. Algorithm 1 on $DEVICE"
"$PY" -m trainer train --config synthetic-cpu --no-resume "${common[@]}" train.device="$DEVICE" train.amp="$AMP" "${STEPS[@]}"
echo "== 2. resumed on the CPU (more joint steps), evaluated on the CPU"
"$PY" -m trainer train --config synthetic-cpu "${common[@]}" train.device=cpu train.amp="$AMP" "${MORE[@]}"
"$PY" -m trainer evaluate --checkpoint "$OUT/run/checkpoint.pt" --device cpu --local-workers "$W"
"$PY" - "$OUT/run/metrics.jsonl" "$DEVICE" <<'EOF'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print("devices in the log:", sorted({str(r.get("device")) for r in rows}), "rows:", len(rows))
last = [r for r in rows if str(r.get("device", "")).startswith(sys.argv[2]) and "labels_per_s" in r][-1]
print(f"on {sys.argv[2]}, last joint row:", {k: last.get(k) for k in ("step", "waited_fraction", "labels_per_s",
      "labels_per_s_unwaited", "worker_s_per_label", "workers_needed", "workers")})
EOF
echo "== 3. throughput on $DEVICE"
"$PY" benchmarks/train_throughput.py --device "$DEVICE" --local-workers "$W" --num-workers "$W" "${TP[@]}" \
  --json "$OUT/throughput.json"
if [ "$DEVICE" = cuda ]; then
  "$PY" benchmarks/train_throughput.py --data "$OUT/synth" --device cuda --amp --local-workers 4 --num-workers 4 \
    --base-steps 8 --joint-steps 2 --shapes dexycb --json "$OUT/throughput_amp.json"
  echo "== 4. the MuJoCo Warp labelling backend on CUDA (agreement with deepsimho-v1, labels/s)"
  if "$PY" -c "import mujoco_warp" 2>/dev/null; then
    "$PY" benchmarks/warp_check.py --device cuda:0
  else
    echo "mujoco-warp is not installed (its warp-lang parts did not all travel): step 4 skipped"
  fi
fi
echo "gpu_check done on $DEVICE in $(( $(date +%s) - start )) s"
