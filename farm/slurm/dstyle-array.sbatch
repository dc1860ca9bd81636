#!/bin/bash
# dstyle-vk on Slurm: one array task per manifest entry (docs: README "Render farms").
#
#   n=$(dstyle-vk batch --count manifest.json)
#   sbatch --array=0-$((n - 1)) farm/slurm/dstyle-array.sbatch manifest.json
#
# Each task runs `dstyle-vk batch MANIFEST --task $SLURM_ARRAY_TASK_ID`, which has
# `run --resume auto` semantics: a finished entry exits 0 at once, a checkpointed one
# resumes. 120 s before the time limit Slurm sends SIGTERM to this script (B: the batch
# shell), which passes it on; dstyle-vk finishes the iteration in flight, checkpoints and
# exits 143, and the task is requeued to continue in a new allocation. A device fault
# (exit 4: device lost, GPU hang) is requeued too, at most DSTYLE_MAX_RETRIES times.
#SBATCH --job-name=dstyle-vk
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=4
#SBATCH --time=04:00:00
#SBATCH --signal=B:TERM@120
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=dstyle-%A_%a.log
set -u
MANIFEST=${1:?usage: sbatch --array=0-N dstyle-array.sbatch MANIFEST}
DSTYLE=${DSTYLE_VK:-dstyle-vk}
MAX_RETRIES=${DSTYLE_MAX_RETRIES:-3}

"$DSTYLE" batch "$MANIFEST" --task "${SLURM_ARRAY_TASK_ID:?not an array task}" &
child=$!
trap 'kill -TERM "$child" 2>/dev/null' TERM
# `wait` returns early when the trap runs: wait until the child has really exited.
while :; do
    wait "$child"
    code=$?
    kill -0 "$child" 2>/dev/null || break
done
case $code in
    143 | 129)
        # Checkpointed before the time limit (or a hang-up): continue in a new allocation.
        scontrol requeue "$SLURM_JOB_ID"
        ;;
    4)
        if [ "${SLURM_RESTART_COUNT:-0}" -lt "$MAX_RETRIES" ]; then
            scontrol requeue "$SLURM_JOB_ID"
        fi
        ;;
esac
exit "$code"
