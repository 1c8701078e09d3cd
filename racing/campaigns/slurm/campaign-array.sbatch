#!/usr/bin/env bash
# A SLURM job array of campaign shards: array task k (of N, numbered from 0) trains every N-th
# run of the manifest starting at the (k+1)-th, `campaign run --shard k+1/N`.
#
# Submit from the checkout (relative paths are relative to it); the array size is yours, from 0:
#   cargo build --release -p ucnc-racing-cli --bin campaign
#   sbatch --array=0-7 racing/campaigns/slurm/campaign-array.sbatch
#   CAMPAIGN_MANIFEST=my.toml sbatch --array=0-3 --cpus-per-task=4 racing/campaigns/slurm/campaign-array.sbatch
# When every task has ended (`squeue --me` is empty; resubmitting trains only what is left),
# rebuild the tables from the results folders, by hand or as a job that waits for the array:
#   target/release/campaign report --manifest racing/campaigns/paper.toml
#   sbatch --dependency=afterany:<array job id> --wrap "target/release/campaign report --manifest racing/campaigns/paper.toml"
# Without a shared file system, copy each node's results/<study>/<run>/ folders (disjoint) back
# first. racing-cli/tests/campaign_scheduler.rs runs this script on a one-node cluster and checks
# that the report is the one of a campaign trained in one process.
#SBATCH --job-name=campaign
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --output=campaign-%A_%a.out
set -euo pipefail

manifest=${CAMPAIGN_MANIFEST:-examples/campaigns/paper.toml}
campaign=${CAMPAIGN_BIN:-target/release/campaign}
# one training thread per allocated CPU (campaign's default is every core of the node)
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}

: "${SLURM_ARRAY_TASK_ID:?submit as a job array: sbatch --array=0-7 $0}"
shard=$((SLURM_ARRAY_TASK_ID + 1))/$SLURM_ARRAY_TASK_COUNT
echo "shard $shard of $manifest on $(hostname), $RAYON_NUM_THREADS threads"
exec "$campaign" run --manifest "$manifest" --shard "$shard"
