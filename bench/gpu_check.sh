#!/usr/bin/env bash
# The GPU figures of issues 13 and 14 in one prepared run (about 5-8 minutes on an H100-class GPU), for a lent
# device (the `device` tool: `run` with `command: bash bench/gpu_check.sh`). Prints the machine line, then:
#   1. rollout latency, 8 frames at 64x64: eager vs compiled decode step (default mode and reduce-overhead =
#      CUDA graphs), batch 1 and 4 samples (target <= 30 ms per 8-frame rollout);
#   2. token-by-token vs parallel decoding (2 / 4 passes) when the checkpoint was trained with it;
#   3. rodyn synthesize throughput, batched (imagined frames / s).
# Needs the repository's venv (make setup) with a CUDA build of torch 2.13 installed over the CPU one.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
CKPT=${CKPT:-models/default/world_model}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
$PY -c 'import torch; print("torch", torch.__version__, "cuda", torch.cuda.is_available())'
timeout 240 $PY bench/rollout.py --checkpoint "$CKPT" --device cuda --compiled both --repeats 20 --skip-variants
timeout 240 $PY bench/rollout.py --checkpoint "$CKPT" --device cuda --compiled on --compile-mode reduce-overhead \
  --repeats 20 --skip-variants
if $PY -c "import sys, json; sys.exit(0 if json.load(open('$CKPT.json'))['config']['model'].get('parallel_decoding') else 1)"; then
  timeout 180 $PY bench/rollout.py --checkpoint "$CKPT" --device cuda --passes 2,4 --repeats 20 --skip-variants
fi
timeout 120 $PY bench/synthesize.py --checkpoint "$CKPT" --device cuda --batch 8 32 128
timeout 120 $PY bench/synthesize.py --checkpoint "$CKPT" --device cuda --batch 8 32 128 --decode-passes 1
