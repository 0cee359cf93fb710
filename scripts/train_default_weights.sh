#!/usr/bin/env bash
# Train the embedded default model from scratch, on the CPU, one intra-op thread. RECIPE selects
# what it learns from:
#
#   photos (default)  the recipe of the shipped dran_lightning/weights/dran_synthetic.ckpt, runs
#                   in outputs/photos/outputs/training/, about 55 CPU minutes:
#     1. localization training: encoder blocks 0-3 + head + decoder + damping, through the
#        unrolled LM plus a dense hypercolumn matching loss (configs/synthetic_localization.yaml,
#        LOCALIZATION_STEPS, default 2000), on the photo-textured world with camera effects
#        (dran_lightning/world/photos.py, appearance.photographic), PHOTO_FRACTION (default
#        0.5) of the surfaces photo-textured;
#     2. retrieval training of conv5 + GeM on the frozen blocks (configs/synthetic_retrieval.yaml),
#        on the same world (RETRIEVAL_WORLD=procedural: on the procedural world);
#     3. stage 1's trainables continue on the procedural world, CONTINUATION_STEPS (default
#        1000; 0: none) steps of configs/synthetic_continuation.yaml from the float16 export of
#        stages 1-2 (outputs/photos/dran_photos_stages12.ckpt): the procedural streets' recall
#        that the photo-textured world loses, back (the config says what it measured);
#     4. with MAP_STEPS set: the localization branch continues on real photographs with SfM
#        supervision, MAP_STEPS steps of configs/finetune_colmap.yaml on the Sacre-Coeur map (as
#        stage 4 of RECIPE=real below), from stage 3 (from stages 1-2 without it);
#     then the float16 export (python -m dran_lightning.commands.export), its description naming
#     the recipe and every stage's run recorded (--stage), with the localizer options of
#     LOCALIZER_OPTIONS (every recipe's export records them). The configs explain why the order
#     differs from the paper (no ImageNet/SfM-120k encoder here). Only the defaults write the
#     weights file; a recipe with other values writes outputs/photos/dran_photos.ckpt.
#   procedural      stages 1-2 on the procedural world (1000 stage-1 steps), runs in
#                   outputs/procedural/, about 25 CPU minutes, written to
#                   outputs/procedural/dran_procedural.ckpt.
#   real            the procedural stages 1-2 (exported to outputs/real/dran_procedural.ckpt),
#                   then the localization branch (head, decoder, damping) continues on real
#                   appearance, in outputs/real/, written to outputs/real/dran_real.ckpt:
#     3. the photo-textured world with real-camera effects (configs/photos_localization.yaml,
#        PHOTO_STEPS, default 400);
#     4. real photographs with SfM supervision: a map of the 10 Sacre-Coeur photos of
#        ../shared/data (`dran map`, built once into MAP, default RUN_DIR/maps/sacre_coeur,
#        and kept: pycolmap's multi-threaded SfM gives a slightly different map each build, so a
#        rebuild changes the result; the checkpoint records the map's size) through
#        configs/finetune_colmap.yaml (datamodules/colmap.py, MAP_STEPS, default 300);
#     5. the float16 export with all four stages recorded.
#     The encoder (blocks 0-3 from stage 1, conv5 + GeM from stage 2) stays frozen in stages
#     3 and 4, so the retrieval descriptors keep their meaning and no retrieval stage follows.
#
# OUTPUT overrides the checkpoint written, RUN_DIR the directory under which the stages write their
# runs (two recipes at once need two), PHOTO_ROOT the folder of staged image sets whose photographs
# texture the world (default ../shared/data beside the repository; docs/usage.md, Data), all
# relative to the current directory. SEED, when set,
# replaces seed_everything (the initialisation and the sampling; the scenes keep data.seed) in
# stages 1 and 2, to tell a recipe's effect from its seed's; LOCALIZATION_STEPS replaces stage 1's
# max_steps (the config's 1000; the photos recipe's 2000). DESCRIBE=1 prints the description the
# export would record, the checkpoint it would write and its localizer options, and trains
# nothing. Usage:
#   bash scripts/train_default_weights.sh
#   RECIPE=photos PHOTO_FRACTION=0.75 SEED=1 bash scripts/train_default_weights.sh
#   MAP_STEPS=300 bash scripts/train_default_weights.sh
#   RECIPE=real PHOTO_STEPS=400 MAP_STEPS=300 bash scripts/train_default_weights.sh
set -euo pipefail
# relative paths: from the caller's directory
if [ -n "${OUTPUT:-}" ]; then OUTPUT=$(realpath -m "$OUTPUT"); fi
if [ -n "${RUN_DIR:-}" ]; then RUN_DIR=$(realpath -m "$RUN_DIR"); fi
if [ -n "${PHOTO_ROOT:-}" ]; then PHOTO_ROOT=$(realpath -m "$PHOTO_ROOT"); fi
cd "$(dirname "$0")/.."
ROOT=$PWD
# passed to the datamodules explicitly: the library has no default photo folder
PHOTO_ROOT=${PHOTO_ROOT:-$(realpath -m "$ROOT/../shared/data")}
PYTHON=${PYTHON:-$ROOT/.venv/bin/python}
# One intra-op thread: on a small shared CPU more threads are slower (spin contention).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
RECIPE=${RECIPE:-photos}
# Recorded with the weights, used in place of the localizer's defaults: the damping learned
# through 5 LM iterations stalls localization's many (docs/results.md §1-2).
LOCALIZER_OPTIONS="{lm_damping: 0.0, lm_iters: 50}"
PROCEDURAL=(synthetic_localization synthetic_retrieval)
# the description of the shipped dran_lightning/weights/dran_synthetic.ckpt: the photos recipe's
# defaults write that file
SHIPPED="scripts/train_default_weights.sh RECIPE=photos (configs/synthetic_*.yaml, textures: photos, camera_effects: true, photo_fraction: 0.5), stage 1 2000 steps, stage 3 configs/synthetic_continuation.yaml 1000 steps"
case "$RECIPE" in
  procedural)
    RUN_DIR=${RUN_DIR:-$ROOT/outputs/procedural}
    WORLD=()
    RETRIEVAL=()
    DESCRIPTION="scripts/train_default_weights.sh RECIPE=procedural (configs/synthetic_*.yaml)"
    ;;
  photos)
    RUN_DIR=${RUN_DIR:-$ROOT/outputs/photos}
    PHOTO_FRACTION=${PHOTO_FRACTION:-0.5}
    LOCALIZATION_STEPS=${LOCALIZATION_STEPS:-2000}
    WORLD=(--data.init_args.textures photos --data.init_args.camera_effects true
      --data.init_args.photo_fraction "$PHOTO_FRACTION" --data.init_args.photo_root "$PHOTO_ROOT")
    DESCRIPTION="scripts/train_default_weights.sh RECIPE=photos (configs/synthetic_*.yaml, textures: photos, camera_effects: true, photo_fraction: $PHOTO_FRACTION)"
    case "${RETRIEVAL_WORLD:-photos}" in
      photos) RETRIEVAL=("${WORLD[@]}") ;;
      procedural)
        RETRIEVAL=()
        DESCRIPTION="$DESCRIPTION, retrieval stage on the procedural world"
        ;;
      *)
        echo "RETRIEVAL_WORLD must be photos or procedural, got '$RETRIEVAL_WORLD'" >&2
        exit 2
        ;;
    esac
    ;;
  real)
    RUN_DIR=${RUN_DIR:-$ROOT/outputs/real}
    WORLD=()
    RETRIEVAL=()
    PHOTO_STEPS=${PHOTO_STEPS:-400}
    MAP_STEPS=${MAP_STEPS:-300}
    DESCRIPTION="scripts/train_default_weights.sh RECIPE=real (configs/synthetic_*.yaml; configs/photos_localization.yaml $PHOTO_STEPS steps; configs/finetune_colmap.yaml on a map of ../shared/data/sacre_coeur, $MAP_STEPS steps)"
    ;;
  *)
    echo "RECIPE must be procedural, photos or real, got '$RECIPE'" >&2
    exit 2
    ;;
esac
SEEDING=()
if [ -n "${SEED:-}" ]; then
  SEEDING=(--seed_everything "$SEED")
  DESCRIPTION="$DESCRIPTION, seed_everything $SEED"
fi
STEPS=()
if [ -n "${LOCALIZATION_STEPS:-}" ]; then
  STEPS=(--trainer.max_steps "$LOCALIZATION_STEPS")
  DESCRIPTION="$DESCRIPTION, stage 1 $LOCALIZATION_STEPS steps"
fi
MAP=${MAP:-$RUN_DIR/maps/sacre_coeur}
CONTINUATION_STEPS=${CONTINUATION_STEPS:-1000}
if [ "$RECIPE" = photos ] && [ "$CONTINUATION_STEPS" != 0 ]; then
  DESCRIPTION="$DESCRIPTION, stage 3 configs/synthetic_continuation.yaml $CONTINUATION_STEPS steps"
fi
if [ "$RECIPE" = photos ] && [ -n "${MAP_STEPS:-}" ]; then
  DESCRIPTION="$DESCRIPTION, then configs/finetune_colmap.yaml on a map of ../shared/data/sacre_coeur, $MAP_STEPS steps"
fi
if [ "$DESCRIPTION" = "$SHIPPED" ]; then
  OUTPUT=${OUTPUT:-$ROOT/dran_lightning/weights/dran_synthetic.ckpt}
fi
OUTPUT=${OUTPUT:-$RUN_DIR/dran_$RECIPE.ckpt}
if [ -n "${DESCRIBE:-}" ]; then
  printf '%s\n%s\n%s\n' "$DESCRIPTION" "$OUTPUT" "$LOCALIZER_OPTIONS"
  exit 0
fi
mkdir -p "$RUN_DIR"
cd "$RUN_DIR"  # the configs write their runs to outputs/training/ under the working directory
OUT=outputs/training
fit() { "$PYTHON" -m dran_lightning.cli fit --config "$ROOT/configs/$1.yaml" "${@:2}"; }
IMAGES=$ROOT/../shared/data/sacre_coeur/images
map_stage() {  # the finetune_colmap stage on the Sacre-Coeur map, from checkpoint $1
  if [ ! -f "$MAP/images.bin" ]; then
    "$PYTHON" -m dran_lightning.cli map --images "$IMAGES" --output "$MAP"
  fi
  fit finetune_colmap --trainer.max_steps "$MAP_STEPS" --trainer.enable_progress_bar false \
    --data.init_args.sfm "$MAP" --data.init_args.images "$IMAGES" --model.init_args.init_from "$1"
  STAGES+=(finetune_colmap)
}

fit synthetic_localization "${WORLD[@]}" "${SEEDING[@]}" "${STEPS[@]}"
fit synthetic_retrieval "${RETRIEVAL[@]}" "${SEEDING[@]}" \
  --model.init_args.init_from "$OUT/synthetic_localization/checkpoints/last.ckpt"
STAGES=("${PROCEDURAL[@]}")
if [ "$RECIPE" = real ]; then
  "$PYTHON" -m dran_lightning.commands.export --half \
    --description "scripts/train_default_weights.sh RECIPE=real, stages 1-2" \
    "$OUT/synthetic_retrieval/checkpoints/last.ckpt" dran_procedural.ckpt
  fit photos_localization --trainer.max_steps "$PHOTO_STEPS" \
    --data.init_args.photo_root "$PHOTO_ROOT" --model.init_args.init_from dran_procedural.ckpt
  STAGES+=(photos_localization)
  map_stage "$OUT/photos_localization/checkpoints/last.ckpt"
elif [ "$RECIPE" = photos ] && { [ "$CONTINUATION_STEPS" != 0 ] || [ -n "${MAP_STEPS:-}" ]; }; then
  "$PYTHON" -m dran_lightning.commands.export --half \
    --description "scripts/train_default_weights.sh RECIPE=photos, stages 1-2" \
    "$OUT/synthetic_retrieval/checkpoints/last.ckpt" dran_photos_stages12.ckpt
  FROM=dran_photos_stages12.ckpt
  if [ "$CONTINUATION_STEPS" != 0 ]; then
    fit synthetic_continuation --trainer.max_steps "$CONTINUATION_STEPS" \
      --model.init_args.init_from dran_photos_stages12.ckpt
    STAGES+=(synthetic_continuation)
    FROM=$OUT/synthetic_continuation/checkpoints/last.ckpt
  fi
  if [ -n "${MAP_STEPS:-}" ]; then map_stage "$FROM"; fi
fi
RECORDS=()
for stage in "${STAGES[@]}"; do RECORDS+=(--stage "$OUT/$stage/checkpoints/last.ckpt"); done
"$PYTHON" -m dran_lightning.commands.export --half --description "$DESCRIPTION" "${RECORDS[@]}" \
  --localizer-options "$LOCALIZER_OPTIONS" "$OUT/${STAGES[-1]}/checkpoints/last.ckpt" "$OUTPUT"
echo "wrote $OUTPUT ($RECIPE recipe)"
