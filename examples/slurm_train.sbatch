#!/bin/bash
# SLURM: RangeFormer on SemanticKITTI, one task per GPU host (README, "Several processes").
#
#   sbatch examples/slurm_train.sbatch
#
# Every task runs the same command; jax.distributed.initialize() (asked for by
# --config.mesh.distributed=True) reads process 0's address, the task count and this
# task's index from the variables srun sets (SLURM_JOB_ID, SLURM_STEP_NODELIST,
# SLURM_NTASKS, SLURM_PROCID, ...): no coordinator argument. Each task sees its host's
# GPUs; the global batch (optim.batch_size, the paper's 32) is split over all of them.
# The workdir is a folder every host sees (a network file system: every process writes its
# part of each checkpoint) or a bucket (gs://, s3://: pip install -e ".[bucket]"; each
# process stages the checkpoints on its own disk and process 0 uploads them); the dataset
# may be a local copy, a shared folder or a bucket.
#SBATCH --job-name=rangeformer-kitti
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=24:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail
WORKDIR=${WORKDIR:-/shared/runs/kitti}
DATA=${DATA:-/shared/data/semantickitti}
# A job that is requeued or resubmitted resumes from the workdir's last complete checkpoint.
srun python launch.py --config=configs/kitti.py --workdir="$WORKDIR" \
    --config.data.root="$DATA" --config.mesh.distributed=True
