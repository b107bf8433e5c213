#!/usr/bin/env bash
# The paper preset's training step on one GPU (512 x 256, batch 4: configs/paper_kitti.toml), with and
# without bf16 autocast and channels_last: one JSON line per variant from bench/train_step.py (ms per step,
# peak GPU memory), after one line naming the card. Each variant is its own process, so each peak is its own.
#
#   bash bench/gpu_step.sh                                   # on a machine with CUDA; nothing to install
#   DEVICE=cpu HEIGHT=64 WIDTH=192 BATCH=1 STEPS=1 WARMUP=0 bash bench/gpu_step.sh   # a dry run on the CPU
#
# Needs torch, numpy and opencv-python-headless; the repository itself goes on PYTHONPATH (no install).
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
HEIGHT=${HEIGHT:-256}; WIDTH=${WIDTH:-512}; BATCH=${BATCH:-4}; STEPS=${STEPS:-20}; WARMUP=${WARMUP:-5}
"$PY" - "$DEVICE" <<'PYEOF'
import json, platform, sys, torch
device = sys.argv[1]
card = torch.cuda.get_device_name(0) if device == "cuda" and torch.cuda.is_available() else platform.processor() or "cpu"
mem = round(torch.cuda.get_device_properties(0).total_memory / 2**20) if device == "cuda" and torch.cuda.is_available() else None
print(json.dumps({"bench": "gpu_step", "device": device, "card": card, "memory_mib": mem, "torch": torch.__version__,
                  "cuda": torch.version.cuda}), flush=True)
PYEOF
for bf16 in "" "--bf16"; do
  for channels_last in false true; do
    "$PY" bench/train_step.py --config configs/paper_kitti.toml --height "$HEIGHT" --width "$WIDTH" --batch "$BATCH" \
      --device "$DEVICE" --steps "$STEPS" --warmup "$WARMUP" --set "runtime.channels_last=$channels_last" $bf16
  done
done
