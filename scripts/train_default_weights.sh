#!/usr/bin/env bash
# Train the embedded default model dran_lightning/weights/dran_synthetic.ckpt from scratch on the
# procedural world, on the CPU (about 20 minutes on 2 cores):
#   1. retrieval training of the width-0.25 encoder + GeM (configs/synthetic_retrieval.yaml);
#   2. localization training from it, through the unrolled LM (configs/synthetic_localization.yaml);
#   3. export of the result as a float16 DRAN checkpoint (python -m dran_lightning.lit.export).
# Runs and TensorBoard logs go to outputs/training/ (set in the configs).
# Usage: bash scripts/train_default_weights.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
# One intra-op thread: on a small shared CPU more threads are slower (spin contention).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
OUT=outputs/training

"$PYTHON" -m dran_lightning.cli fit --config configs/synthetic_retrieval.yaml
"$PYTHON" -m dran_lightning.cli fit --config configs/synthetic_localization.yaml \
  --model.init_args.init_from "$OUT/synthetic_retrieval/checkpoints/last.ckpt"
"$PYTHON" -m dran_lightning.lit.export --half \
  --source "scripts/train_default_weights.sh (configs/synthetic_*.yaml)" \
  "$OUT/synthetic_localization/checkpoints/last.ckpt" dran_lightning/weights/dran_synthetic.ckpt
echo "wrote dran_lightning/weights/dran_synthetic.ckpt"
