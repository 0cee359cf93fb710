#!/usr/bin/env bash
# Train the embedded default model from scratch on the procedural world, on the CPU (about 25
# minutes on 2 cores: 15 + 10):
#   1. localization training: encoder blocks 0-3 + head + decoder + damping, through the
#      unrolled LM plus a dense hypercolumn matching loss (configs/synthetic_localization.yaml);
#   2. retrieval training of conv5 + GeM on the frozen blocks (configs/synthetic_retrieval.yaml);
#   3. export as a float16 DRAN checkpoint (python -m dran_lightning.commands.export), its
#      description naming the recipe.
# The configs explain why the order differs from the paper (no ImageNet/SfM-120k encoder here).
#
# RECIPE selects the world both stages train on:
#   procedural (default)  procedural textures: the recipe of the shipped
#                         dran_lightning/weights/dran_synthetic.ckpt (reproduced bit for bit),
#                         runs in outputs/training/, written to that checkpoint;
#   photos                surfaces textured with real photographs and real-camera effects in
#                         every view (datamodules/synthetic/photos.py, appearance.photographic),
#                         runs in outputs/photos/outputs/training/, written to
#                         outputs/photos/dran_photos.ckpt.
# OUTPUT overrides the checkpoint written. Usage:
#   bash scripts/train_default_weights.sh
#   RECIPE=photos bash scripts/train_default_weights.sh
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PYTHON=${PYTHON:-$ROOT/.venv/bin/python}
# One intra-op thread: on a small shared CPU more threads are slower (spin contention).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
RECIPE=${RECIPE:-procedural}
case "$RECIPE" in
  procedural)
    RUN_DIR=$ROOT
    WORLD=()
    OUTPUT=${OUTPUT:-$ROOT/dran_lightning/weights/dran_synthetic.ckpt}
    DESCRIPTION="scripts/train_default_weights.sh (configs/synthetic_*.yaml)"
    ;;
  photos)
    RUN_DIR=$ROOT/outputs/photos
    WORLD=(--data.init_args.textures photos --data.init_args.camera_effects true)
    OUTPUT=${OUTPUT:-$RUN_DIR/dran_photos.ckpt}
    DESCRIPTION="scripts/train_default_weights.sh RECIPE=photos (configs/synthetic_*.yaml, textures: photos, camera_effects: true)"
    ;;
  *)
    echo "RECIPE must be procedural or photos, got '$RECIPE'" >&2
    exit 2
    ;;
esac
mkdir -p "$RUN_DIR"
cd "$RUN_DIR"  # the configs write their runs to outputs/training/ under the working directory
OUT=outputs/training

"$PYTHON" -m dran_lightning.cli fit --config "$ROOT/configs/synthetic_localization.yaml" "${WORLD[@]}"
"$PYTHON" -m dran_lightning.cli fit --config "$ROOT/configs/synthetic_retrieval.yaml" "${WORLD[@]}" \
  --model.init_args.init_from "$OUT/synthetic_localization/checkpoints/last.ckpt"
"$PYTHON" -m dran_lightning.commands.export --half --description "$DESCRIPTION" \
  "$OUT/synthetic_retrieval/checkpoints/last.ckpt" "$OUTPUT"
echo "wrote $OUTPUT ($RECIPE recipe)"
