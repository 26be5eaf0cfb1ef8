#!/usr/bin/env bash
# One split cut into shards (--shard K/N), run shard after shard (or PARALLEL at a time) on one
# machine. The same shards run as a cluster array job in examples/shards-array.sh.
#
#   examples/shards-loop.sh render DATA        # DATA/models -> DATA/train_synth, rendered and encoded in shards
#   examples/shards-loop.sh infer DATA RUN     # poses for DATA/test in shards, merged into one BOP file
#   examples/shards-loop.sh merge DATA RUN     # merge the shards' results and score them (infer ends with it)
#
# A shard is every N-th scene (render-gt, encode) or every N-th image (infer); the shards together
# give exactly the files of one unsharded run. Rerun the same command after an interruption or an
# error: finished images, maps and shards are kept and skipped.
#
# Settings (environment variables):
#   SHARDS=4            N (merge: default the N of the shard files found)
#   PARALLEL=1          shards running at once (each with one worker process); logs go to DATA/logs/ then
#   ONLY_SHARD=""       run this shard K only and do not merge (what each array task does)
#   TRAIN_IMAGES=2000   IMAGES_PER_SCENE=100   the training split (scenes are the unit of a render shard)
#   RENDER_ARGS=""      extra render-gt options (e.g. "--K 1075,1073,320,240 --size 640x480")
#   DETECTIONS=""       detections JSON of DATA/test (default: DATA/test_detections.json, made from the GT
#                       boxes with a 5 % jitter when it does not exist)
#   RESULTS=DATA/results   where the results go
# shellcheck disable=SC2086  # RENDER_ARGS is a list of options, split on purpose
set -Eeuo pipefail
trap 'echo "shards-loop.sh: stopped: \"$BASH_COMMAND\" failed (exit $?). Fix it and rerun: finished work is kept." >&2' ERR

usage() { echo "usage: $0 render DATA | infer DATA RUN | merge DATA RUN   (see the comments at the top)" >&2; exit 2; }
[[ $# -ge 2 ]] || usage
STAGE=$1
DATA=$2
RUN=${3:-}
[[ $STAGE == render || -n $RUN ]] || usage
SHARDS_GIVEN=${SHARDS:-}
SHARDS=${SHARDS:-4}
PARALLEL=${PARALLEL:-1}
ONLY_SHARD=${ONLY_SHARD:-}
TRAIN_IMAGES=${TRAIN_IMAGES:-2000}
IMAGES_PER_SCENE=${IMAGES_PER_SCENE:-100}
RENDER_ARGS=${RENDER_ARGS:-}
DETECTIONS=${DETECTIONS:-$DATA/test_detections.json}
RESULTS=${RESULTS:-$DATA/results}
NAME=$(basename "$DATA")   # the DATASET part of the results file names
MERGED=$RESULTS/csl_$NAME-test.csv

[[ -d $DATA ]] || { echo "shards-loop.sh: $DATA: not a folder" >&2; exit 1; }

render_shard() {  # render_shard K: the K-th scenes of the training split, images and star/dash maps
    cslpose render-gt "$DATA/models" --out "$DATA" -n "$TRAIN_IMAGES" --images-per-scene "$IMAGES_PER_SCENE" \
        --shard "$1/$SHARDS" -j 1 $RENDER_ARGS
    cslpose encode "$DATA" --split train_synth --shard "$1/$SHARDS" -j 1
}
infer_shard() {  # infer_shard K: poses for the K-th images of the test split
    local csv=$RESULTS/shards/csl_$NAME-test_shard${1}of$SHARDS.csv
    if [[ -f $csv ]]; then echo "shard $1/$SHARDS: $csv exists, skipped"; return 0; fi
    cslpose infer --dataset "$DATA" --split test --detections "$DETECTIONS" --model "$RUN" \
        --out "$RESULTS/shards" --shard "$1/$SHARDS"
}
run_shards() {  # run_shards FUNC: FUNC K for each shard (only ONLY_SHARD when set), PARALLEL at a time
    local todo pids=() logs=() k i
    if [[ -n $ONLY_SHARD ]]; then todo=$ONLY_SHARD; else todo=$(seq 1 "$SHARDS"); fi
    for k in $todo; do
        if (( PARALLEL <= 1 )); then
            echo "== $1 $k/$SHARDS"
            "$1" "$k"
            continue
        fi
        mkdir -p "$DATA/logs"
        logs+=("$DATA/logs/$1-$k-of-$SHARDS.log")
        echo "== $1 $k/$SHARDS (log: ${logs[-1]})"
        "$1" "$k" > "${logs[-1]}" 2>&1 &
        pids+=($!)
        if (( ${#pids[@]} >= PARALLEL )); then wait_first; fi
    done
    while (( ${#pids[@]} )); do wait_first; done
}
wait_first() {  # wait for the oldest running shard; on failure show the end of its log
    if ! wait "${pids[0]}"; then
        echo "shards-loop.sh: shard failed, end of ${logs[0]}:" >&2
        tail -n 5 "${logs[0]}" >&2
        return 1
    fi
    pids=("${pids[@]:1}")
    logs=("${logs[@]:1}")
}
merge() {  # one BOP results file from the shards' files (first header only), then the scores
    if [[ -z $SHARDS_GIVEN ]]; then  # the N of the shard files there are
        local first
        first=$(ls "$RESULTS"/shards/csl_"$NAME"-test_shard*of*.csv 2>/dev/null | head -n 1 || true)
        if [[ $first =~ of([0-9]+)\.csv$ ]]; then SHARDS=${BASH_REMATCH[1]}; fi
    fi
    local shards=("$RESULTS"/shards/csl_"$NAME"-test_shard*of"$SHARDS".csv)
    if [[ ${#shards[@]} -ne $SHARDS || ! -f ${shards[0]} ]]; then
        echo "shards-loop.sh: found ${#shards[@]} of $SHARDS shard results in $RESULTS/shards: run the missing shards first" >&2
        return 1
    fi
    local scores=${MERGED%.csv}_scores_bop19.json newest
    newest=$(ls -t "${shards[@]}" | head -n 1)
    if [[ -f $scores && $scores -nt $newest ]]; then
        echo "merge: $scores is newer than every shard, skipped"
        return 0
    fi
    awk 'FNR > 1 || NR == 1' "${shards[@]}" > "$MERGED.tmp"
    mv "$MERGED.tmp" "$MERGED"
    echo "merged ${#shards[@]} shards -> $MERGED"
    cslpose eval "$MERGED" --dataset "$DATA" --split test
}

case $STAGE in
    render)
        run_shards render_shard ;;
    infer)
        if [[ ! -f $DETECTIONS ]]; then
            cslpose gt-detections "$DATA" --split test --jitter 0.05 --out "$DETECTIONS"
        fi
        run_shards infer_shard
        if [[ -z $ONLY_SHARD ]]; then merge; fi ;;
    merge)
        merge ;;
    *)
        usage ;;
esac
