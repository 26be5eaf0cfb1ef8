#!/usr/bin/env bash
# The whole cslpose pipeline for a folder of CAD models, as docs/guide.md walks through it:
# import the meshes -> models_info.json (symmetries) -> training images -> star/dash maps -> train
# -> a test split -> detections -> poses from RGB and RGB-D -> BOP scores.
#
#   examples/pipeline.sh MESH_DIR WORK
#
# MESH_DIR holds the CAD files (*.stl *.obj *.ply *.off *.glb; obj_ids follow the sorted file
# names) or a BOP models folder (obj_XXXXXX.ply, kept with its ids and its models_info.json).
# Everything is written under WORK. Rerun the same command after an interruption or an error: the
# finished steps are skipped (delete WORK/.done/STEP to redo one; a killed training resumes).
#
# Settings (environment variables; the defaults are for a real run on a CPU):
#   UNITS=mm            unit of the CAD files (mm, cm, m, in)
#   CONFIG=configs/cpu.yaml   training preset (path relative to the current folder)
#   TRAIN_IMAGES=2000   TEST_IMAGES=50   synthetic images
#   RENDER_ARGS=""      extra render-gt options for both splits (e.g. "--K 1075,1073,320,240 --size 640x480")
#   TRAIN_ARGS=""       extra train options (e.g. "--set train.share_objects=true")
#   DETECTIONS=""       your detector's BOP detections JSON for the test split (default: GT boxes, 5 % jitter)
#   JOBS=0              worker processes for rendering and encoding (0 = one per core)
# shellcheck disable=SC2086  # RENDER_ARGS and TRAIN_ARGS are lists of options, split on purpose
set -Eeuo pipefail
trap 'echo "pipeline.sh: stopped: \"$BASH_COMMAND\" failed (exit $?). Fix it and rerun: finished steps are skipped." >&2' ERR

if [[ $# -ne 2 ]]; then
    echo "usage: $0 MESH_DIR WORK   (see the comments at the top of $0)" >&2
    exit 2
fi
MESH_DIR=$1
WORK=$2
UNITS=${UNITS:-mm}
CONFIG=${CONFIG:-configs/cpu.yaml}
TRAIN_IMAGES=${TRAIN_IMAGES:-2000}
TEST_IMAGES=${TEST_IMAGES:-50}
RENDER_ARGS=${RENDER_ARGS:-}
TRAIN_ARGS=${TRAIN_ARGS:-}
DETECTIONS=${DETECTIONS:-}
JOBS=${JOBS:-0}
DATA=$WORK/data
RUN=$WORK/run
NAME=$(basename "$DATA")   # the DATASET part of the results file names

step() {  # step NAME COMMAND...: run COMMAND unless an earlier run finished it
    local name=$1
    shift
    if [[ -e $WORK/.done/$name ]]; then
        echo "== $name: done before, skipped"
        return 0
    fi
    echo "== $name: $*"
    "$@"
    mkdir -p "$WORK/.done"
    touch "$WORK/.done/$name"
}

[[ -d $MESH_DIR ]] || { echo "pipeline.sh: $MESH_DIR: not a folder" >&2; exit 1; }
[[ -f $CONFIG ]] || { echo "pipeline.sh: $CONFIG: training preset not found (set CONFIG)" >&2; exit 1; }

import_models() {
    shopt -s nullglob nocaseglob
    local bop_models=("$MESH_DIR"/obj_[0-9][0-9][0-9][0-9][0-9][0-9].ply)
    local meshes=("$MESH_DIR"/*.{stl,obj,ply,off,glb,gltf})
    shopt -u nullglob nocaseglob
    mkdir -p "$DATA/models"
    if [[ ${#bop_models[@]} -gt 0 ]]; then
        cp "${bop_models[@]}" "$DATA/models/"
        if [[ -f $MESH_DIR/models_info.json ]]; then cp "$MESH_DIR/models_info.json" "$DATA/models/"; fi
    elif [[ ${#meshes[@]} -gt 0 ]]; then
        cslpose models import "${meshes[@]}" --units "$UNITS" --out "$DATA/models" --overwrite
    else
        echo "pipeline.sh: $MESH_DIR: no mesh files (*.stl *.obj *.ply *.off *.glb)" >&2
        return 1
    fi
}
models_info() {
    if [[ -f $DATA/models/models_info.json ]]; then
        cslpose models info "$DATA/models" --check
    else
        cslpose models info "$DATA/models"
    fi
}
train() {
    local resume=()
    if [[ -f $RUN/run.json ]]; then resume=(--resume); fi
    cslpose train "$CONFIG" --dataset "$DATA" --out "$RUN" "${resume[@]}" $TRAIN_ARGS
}
detections() {
    if [[ -n $DETECTIONS ]]; then cp "$DETECTIONS" "$DATA/test_detections.json"
    else cslpose gt-detections "$DATA" --split test --jitter 0.05 --out "$DATA/test_detections.json"; fi
}

step import     import_models
step info       models_info
step symmetry   cslpose symmetry "$DATA/models"
step render     cslpose render-gt "$DATA/models" --out "$DATA" -n "$TRAIN_IMAGES" -j "$JOBS" --overview 4 $RENDER_ARGS
step encode     cslpose encode "$DATA" --split train_synth -j "$JOBS" --show 6
step train      train
step test-split cslpose render-gt "$DATA/models" --out "$DATA" --split test -n "$TEST_IMAGES" --seed 1000 \
                    --objects-per-image 3-5 -j "$JOBS" $RENDER_ARGS
step detections detections
step infer-rgb  cslpose infer --dataset "$DATA" --split test --detections "$DATA/test_detections.json" \
                    --model "$RUN" --out "$WORK/results" --vis
step infer-rgbd cslpose infer --dataset "$DATA" --split test --detections "$DATA/test_detections.json" \
                    --model "$RUN" --out "$WORK/results" --use-depth --name csl-rgbd
step eval       cslpose eval "$WORK/results/csl_$NAME-test.csv" "$WORK/results/csl-rgbd_$NAME-test.csv" \
                    --dataset "$DATA" --split test --plot
echo "pipeline.sh: done. Scores: $WORK/results/*_scores_bop19.json, overlays: $WORK/results/vis/"
