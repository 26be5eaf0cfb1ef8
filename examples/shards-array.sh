#!/usr/bin/env bash
# The shards of examples/shards-loop.sh as a cluster array job: one shard per array task.
# Submit from the folder that holds examples/ and the data (a file system all nodes see):
#
#   sbatch --array=1-8 examples/shards-array.sh render DATA            # render + encode DATA/train_synth
#   sbatch --array=1-8 examples/shards-array.sh infer DATA RUN         # poses for DATA/test, one shard per task
#   examples/shards-array.sh merge DATA RUN                            # after the last infer task: merge + score
#
# (The last step can wait for the array: sbatch --dependency=afterok:JOBID --wrap "examples/shards-array.sh merge DATA RUN")
# Any array size works; SHARDS is the number of tasks. A failed or preempted task is rerun as it
# is (sbatch --array=5 ...): what it finished before is kept. Other schedulers: set TASK and SHARDS
# yourself, e.g. PBS: TASK=$PBS_ARRAY_INDEX, SGE: TASK=$SGE_TASK_ID, LSF: TASK=$LSB_JOBINDEX.
# The settings of shards-loop.sh (TRAIN_IMAGES, IMAGES_PER_SCENE, RENDER_ARGS, DETECTIONS, RESULTS)
# apply; they must be the same for every task of one array.
#
#SBATCH --job-name=cslpose-shard
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=02:00:00
#SBATCH --output=cslpose-shard-%A_%a.log
set -Eeuo pipefail

EXAMPLES=${EXAMPLES:-$PWD/examples}   # sbatch runs a copy of this file, so find shards-loop.sh from the submit folder
if [[ ${1:-} == merge ]]; then
    exec "$EXAMPLES/shards-loop.sh" "$@"
fi
TASK=${TASK:-${SLURM_ARRAY_TASK_ID:-}}
SHARDS=${SHARDS:-${SLURM_ARRAY_TASK_COUNT:-}}
if [[ -z $TASK || -z $SHARDS ]]; then
    echo "shards-array.sh: not an array task: submit with sbatch --array=1-N, or set TASK and SHARDS" >&2
    exit 2
fi
echo "task $TASK of $SHARDS on $(hostname): $*"
ONLY_SHARD=$TASK SHARDS=$SHARDS PARALLEL=1 exec "$EXAMPLES/shards-loop.sh" "$@"
