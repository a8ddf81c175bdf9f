#!/usr/bin/env bash
# Reproduces the leaderboard's RL-baseline rows: train each (trainer, task) pair below for the
# same wall-clock budget on this machine's cores, evaluate the policy with the harness on the
# 100 frozen seeds, then rebuild the leaderboard.
#   bash leaderboards/run_baselines.sh [BUDGET_SECONDS [TRAINER:ENV ...]]
#   bash leaderboards/run_baselines.sh 480                      # the committed rows (8 min each)
#   bash leaderboards/run_baselines.sh 3600 sb3_ppo:CubeGrasp-v2  # one row, one hour
# Hyperparameters: baselines/configs/<trainer>.toml (the task's table); policies and training
# logs go to outputs/baselines/, results to leaderboards/results/.
set -euo pipefail
budget=${1:-480}
shift || true
rows=("$@")
if [ ${#rows[@]} -eq 0 ]; then
  rows=(sb3_ppo:CubeGrasp-v2 sb3_sac:CubeGrasp-v2
        sb3_ppo:WheelTurn-v1 sb3_sac:WheelTurn-v1
        sb3_ppo:CubeTwoFinger-v1 sb3_sac:CubeTwoFinger-v1
        sb3_ppo:CubeReorient-v1 sb3_sac:CubeReorient-v1 sb3_her:CubeReorient-v1
        sb3_ppo:PickPlace-v2 sb3_sac:PickPlace-v2)
fi
workers=$(python -c "import os; print(max(1, len(os.sched_getaffinity(0))))")
for row in "${rows[@]}"; do
  trainer=${row%%:*}
  env=${row#*:}
  out="outputs/baselines/${trainer}-${env}-${budget}s-$(date -u +%Y%m%dT%H%M%S)"
  dexenvs train --trainer "$trainer" --env "$env" --budget-seconds "$budget" --seed 0 --out "$out"
  dexenvs eval --policy "$out/policy" --episodes 100 --workers "$workers"
done
dexenvs leaderboard build
