#!/usr/bin/env bash
# Train the embedded default model dran_lightning/weights/dran_synthetic.ckpt from scratch on the
# procedural world, on the CPU (about 25 minutes on 2 cores: 15 + 10):
#   1. localization training: encoder blocks 0-3 + head + decoder + damping, through the
#      unrolled LM plus a dense hypercolumn matching loss (configs/synthetic_localization.yaml);
#   2. retrieval training of conv5 + GeM on the frozen blocks (configs/synthetic_retrieval.yaml);
#   3. export as a float16 DRAN checkpoint (python -m dran_lightning.commands.export).
# The configs explain why the order differs from the paper (no ImageNet/SfM-120k encoder here).
# Runs and TensorBoard logs go to outputs/training/ (set in the configs).
# Usage: bash scripts/train_default_weights.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
# One intra-op thread: on a small shared CPU more threads are slower (spin contention).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
OUT=outputs/training

"$PYTHON" -m dran_lightning.cli fit --config configs/synthetic_localization.yaml
"$PYTHON" -m dran_lightning.cli fit --config configs/synthetic_retrieval.yaml \
  --model.init_args.init_from "$OUT/synthetic_localization/checkpoints/last.ckpt"
"$PYTHON" -m dran_lightning.commands.export --half \
  --description "scripts/train_default_weights.sh (configs/synthetic_*.yaml)" \
  "$OUT/synthetic_retrieval/checkpoints/last.ckpt" dran_lightning/weights/dran_synthetic.ckpt
echo "wrote dran_lightning/weights/dran_synthetic.ckpt"
