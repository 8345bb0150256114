#!/usr/bin/env bash
# facetrack batch as a Slurm job array: task I of the array does shard I of the manifest
# (facetrack reads SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT and SLURM_ARRAY_TASK_MIN;
# keep --array contiguous, without a step). Every task writes into the same OUT, on a
# file system all nodes share; resubmitting the same array skips the finished videos.
#
#   sbatch deploy/slurm-batch.sh MANIFEST OUT
#
#SBATCH --job-name=facetrack-batch
#SBATCH --array=0-3
#SBATCH --cpus-per-task=2
#SBATCH --mem=2G
#SBATCH --time=04:00:00
#SBATCH --output=facetrack-batch-%A_%a.log
set -euo pipefail
manifest=${1:?usage: sbatch deploy/slurm-batch.sh MANIFEST OUT}
out=${2:?usage: sbatch deploy/slurm-batch.sh MANIFEST OUT}
exec facetrack batch "$manifest" --out "$out" --jobs "${SLURM_CPUS_PER_TASK:-1}"
