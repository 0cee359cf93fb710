#!/usr/bin/env bash
# What a plain `pip install dran-lightning` gets, run from outside the repository: the wheel of
# this tree, installed without extras in a fresh virtual environment (after the pinned torch, as
# the Makefile does, so that pip pulls no CUDA build), then
#   - `dran fit --trainer.fast_dev_run true` of each packaged training config that runs on data
#     the package makes (the procedural world, and a COLMAP map exported from it);
#   - one logged training step of synthetic_localization.yaml: its TensorBoard pictures are drawn;
#   - `dran fit --print_config` of those that need a dataset (MegaDepth, Extended CMU Seasons);
#   - a script that localizes a small procedural street with Localizer.from_checkpoint() (the
#     embedded weights) and checks the result.
# Usage: scripts/wheel_smoke.sh [WORKDIR]   (default: a temporary folder, removed at the end)
# Environment: PYTHON (python3), TORCH (torch==2.13.0; empty: keep pip's choice of torch).
set -euo pipefail
REPO="$(cd "$(dirname "$0")/.." && pwd)"
PYTHON="${PYTHON:-python3}"
TORCH="${TORCH-torch==2.13.0}"
if [[ $# -gt 0 ]]; then
    WORK="$(mkdir -p "$1" && cd "$1" && pwd)"
else
    WORK="$(mktemp -d)"
    trap 'rm -rf "$WORK"' EXIT
fi
case "$WORK/" in "$REPO"/*)
    echo "wheel_smoke: $WORK is inside the repository; give a folder outside it" >&2
    exit 2
    ;;
esac
start=$SECONDS
step() { echo "wheel_smoke [$((SECONDS - start)) s]: $*"; }

step "wheel of $REPO"
mkdir -p "$WORK/src" "$WORK/dist" "$WORK/run"
# the files a clone has (tracked and new ones, without what .gitignore names), so that the build
# leaves nothing in the repository
git -C "$REPO" ls-files -z --cached --others --exclude-standard |
    tar -C "$REPO" --null --ignore-failed-read -T - -cf - | tar -xf - -C "$WORK/src"
"$PYTHON" -m pip wheel -q --no-deps -w "$WORK/dist" "$WORK/src"
wheel=("$WORK"/dist/dran_lightning-*.whl)

step "fresh environment: ${TORCH:-torch} and ${wheel[0]##*/}, no extras"
"$PYTHON" -m venv "$WORK/venv"
BIN="$WORK/venv/bin"
if [[ -n "$TORCH" ]]; then
    "$BIN/pip" install -q "$TORCH"
fi
"$BIN/pip" install -q "${wheel[0]}"

cd "$WORK/run"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
"$BIN/python" - <<'EOF'
import sys
from pathlib import Path

import dran_lightning

where = Path(dran_lightning.__file__).resolve()
if "site-packages" not in where.parts:
    sys.exit(f"wheel_smoke: dran_lightning imported from {where}, not the installed wheel")
EOF
FAST=(--trainer.fast_dev_run true --trainer.enable_progress_bar false
    --data.init_args.num_workers 0)
step "dran fit synthetic_localization.yaml (fast_dev_run)"
"$BIN/dran" fit --config synthetic_localization.yaml "${FAST[@]}"
step "dran fit synthetic_localization.yaml, one step with its TensorBoard logger and pictures"
"$BIN/dran" fit --config synthetic_localization.yaml --trainer.max_steps 1 \
    --trainer.limit_val_batches 0 --data.init_args.num_workers 0 \
    --trainer.logger.init_args.save_dir tensorboard
"$BIN/python" - <<'EOF'
import sys
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

(events,) = Path("tensorboard").rglob("events.out.tfevents.*")
log = EventAccumulator(str(events), size_guidance={"images": 0})
log.Reload()
pictures = {tag: log.Images(tag)[0] for tag in log.Tags()["images"]}
print("TensorBoard pictures:", ", ".join(f"{t} {p.width}x{p.height}" for t, p in pictures.items()))
if not {"train/matches", "train/lm_trace"} <= set(pictures):
    sys.exit(f"wheel_smoke: the callback logged {sorted(pictures)}, not the matches and LM trace")
EOF
step "dran fit synthetic_retrieval.yaml (fast_dev_run, from random weights)"
"$BIN/dran" fit --config synthetic_retrieval.yaml "${FAST[@]}" --model.init_args.init_from null
# without the [textures] extra (scikit-image's photographs) the scenes keep procedural textures
step "dran fit photos_localization.yaml (fast_dev_run, from random weights)"
"$BIN/dran" fit --config photos_localization.yaml "${FAST[@]}" --model.init_args.init_from null
step "dran fit synthetic_continuation.yaml (fast_dev_run, from random weights)"
"$BIN/dran" fit --config synthetic_continuation.yaml "${FAST[@]}" --model.init_args.init_from null

step "a procedural street (COLMAP map, images, queries) for finetune_colmap and the Localizer"
"$BIN/python" - <<'EOF'
from dran_lightning.world import export_scene

export_scene("street", seed=0, num_db=16, queries_per_condition=2, image_size=(320, 240))
EOF
weights="$("$BIN/python" -c \
    'import dran_lightning.io.checkpoint as c; print(c.DEFAULT_CHECKPOINT)')"
step "dran fit finetune_colmap.yaml (fast_dev_run, the embedded weights, the street's map)"
"$BIN/dran" fit --config finetune_colmap.yaml "${FAST[@]}" --model.init_args.init_from "$weights" \
    --data.init_args.sfm street/sfm --data.init_args.images street/images
for config in dran_megadepth.yaml dran_cmu.yaml; do
    step "dran fit $config --print_config (its dataset is not here)"
    "$BIN/dran" fit --config "$config" --print_config >/dev/null
done

step "Localizer.from_checkpoint(): the embedded weights localize the street's day queries"
"$BIN/python" - <<'EOF'
import sys

from dran_lightning.io.lists import read_poses, read_query_list
from dran_lightning.localization import Localizer, evaluate_poses

loc = Localizer.from_checkpoint()
loc.load_map("street/sfm", "street/images", "street/db.h5", progress=False)
day = [q for q in read_query_list("street/queries_with_intrinsics.txt") if "/day/" in q.name]
results = loc.localize_list(day, "street/images")
gt = read_poses("street/gt_poses.txt")
found = {r.name: r.colmap_pose() for r in results if r.q_from_world is not None}
# a check that the installed weights localize, not a benchmark (benchmarks/ measure accuracy):
# within (0.5 m, 5 deg); the embedded model puts one of these two 0.38 m / 2.1 deg off
evaluation = evaluate_poses({q.name: gt[q.name] for q in day}, found, [(0.5, 5.0)])
print(f"{len(loc.database)} keyframes; {loc.allocator}")
print(evaluation.format("the embedded weights on the street's day queries"))
if loc.allocator != "allocator: the C library's defaults":
    sys.exit("wheel_smoke: constructing the Localizer changed the allocator")
far = {name: e for name, e in evaluation.errors.items() if not (e[0] <= 0.5 and e[1] <= 5.0)}
if not day or far:
    sys.exit(f"wheel_smoke: day queries off by more than 0.5 m / 5 deg (m, deg): {far}")
EOF
step "done"
