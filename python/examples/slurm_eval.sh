#!/usr/bin/env bash
# Sharded evaluation as a Slurm array job: task K of N evaluates videos K, K+N, ... and writes
# its predictions file; a dependent job merges the files and scores the whole dataset.
#
#   N=64 DATASET=/data/tapvid_kinetics OUT=/scratch/preds sbatch --array=0-63 python/examples/slurm_eval.sh
#   sbatch --dependency=afterok:<array job id> --wrap \
#     "pointst3r eval --dataset $DATASET --predictions $OUT/shard-*-of-64.npz --json $OUT/report.json"
#
# A task that died leaves no file (predictions are written atomically), so the merge names the
# missing videos; rerun those tasks with `sbatch --array=<K,...>`.
#SBATCH --job-name=pointst3r-eval
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=04:00:00
#SBATCH --output=pointst3r-eval-%A_%a.log
set -euo pipefail
: "${N:?set N, the number of shards (the array size)}"
: "${DATASET:?set DATASET}"
: "${OUT:?set OUT, a folder every node sees}"
K="${SLURM_ARRAY_TASK_ID:?run under sbatch --array=0-$((N - 1))}"
mkdir -p "$OUT"
exec pointst3r eval --dataset "$DATASET" --shard "$K/$N" \
  --threads "${SLURM_CPUS_PER_TASK:-2}" \
  --write-predictions "$OUT/shard-$K-of-$N.npz" --json "$OUT/shard-$K-of-$N.json"
