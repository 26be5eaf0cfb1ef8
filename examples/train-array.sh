#!/usr/bin/env bash
# Per-object trainings as a cluster array job: array task i trains the i-th object (in id order) of
# DATA/models/models_info.json into RUNS/obj_ID, and a last step joins them into one run folder.
# Submit from a folder that all nodes see (the data, the config and RUNS on a shared file system):
#
#   sbatch --array=1-30 examples/train-array.sh train configs/cpu.yaml DATA RUNS   # one object per task
#   examples/train-array.sh merge RUNS OUT                                         # after the last task
#
# (The merge can wait for the array: sbatch --dependency=afterok:JOBID --wrap "examples/train-array.sh merge RUNS OUT")
# A failed or preempted task is resubmitted as it is (sbatch --array=7 ...): it resumes from its
# last checkpoint. TRAIN_ARGS adds `cslpose train` options to every task, e.g. TRAIN_ARGS="--minutes
# 30" (the same for all tasks: `cslpose merge` joins only runs of one config). Other schedulers:
# set TASK yourself, e.g. PBS: TASK=$PBS_ARRAY_INDEX, SGE: TASK=$SGE_TASK_ID, LSF: TASK=$LSB_JOBINDEX.
#
#SBATCH --job-name=cslpose-train
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=04:00:00
#SBATCH --output=cslpose-train-%A_%a.log
set -Eeuo pipefail

usage="usage: train-array.sh train CONFIG DATA RUNS | train-array.sh merge RUNS OUT"
case ${1:-} in
train)
    [[ $# -eq 4 ]] || { echo "$usage" >&2; exit 2; }
    config=$2 data=$3 runs=$4
    TASK=${TASK:-${SLURM_ARRAY_TASK_ID:-}}
    if [[ -z $TASK ]]; then
        echo "train-array.sh: not an array task: submit with sbatch --array=1-N, or set TASK" >&2
        exit 2
    fi
    info=$data/models/models_info.json
    obj=$(python3 -c 'import json, sys
ids = sorted(int(k) for k in json.load(open(sys.argv[1])))
i = int(sys.argv[2])
print(ids[i - 1] if 0 < i <= len(ids) else "")' "$info" "$TASK") || { echo "train-array.sh: cannot read $info" >&2; exit 2; }
    if [[ -z $obj ]]; then
        echo "train-array.sh: task $TASK: $info has fewer objects (array too large)" >&2
        exit 2
    fi
    out=$runs/obj_$(printf %06d "$obj")
    resume=()
    [[ -f $out/run.json ]] && resume=(--resume)   # a rerun continues where the task stopped
    echo "task $TASK on $(hostname): object $obj -> $out"
    # shellcheck disable=SC2086  # TRAIN_ARGS is a list of options
    exec cslpose train "$config" --dataset "$data" --objects "$obj" --out "$out" "${resume[@]}" ${TRAIN_ARGS:-}
    ;;
merge)
    [[ $# -eq 3 ]] || { echo "$usage" >&2; exit 2; }
    exec cslpose merge "$2"/obj_* --out "$3"
    ;;
*)
    echo "$usage" >&2
    exit 2
    ;;
esac
