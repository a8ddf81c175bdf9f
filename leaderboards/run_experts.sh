#!/usr/bin/env bash
# Reproduces the leaderboard's expert rows: the scripted expert of every env id that has one
# (dexenvs.experts.SCRIPTS), 100 frozen evaluation seeds each, then rebuilds the leaderboard.
#   bash leaderboards/run_experts.sh [WORKERS]
set -euo pipefail
workers=${1:-2}
ids=$(python - <<'PY'
import gymnasium as gym
import dexenvs
from dexenvs.experts import NO_EXPERT

out = []
for env_id in dexenvs.ENV_IDS:
    env = gym.make(env_id)
    if type(env.unwrapped.task).__name__ not in NO_EXPERT:
        out.append(env_id)
    env.close()
print(" ".join(out))
PY
)
for id in $ids; do
  dexenvs eval --trainer expert --env "$id" --episodes 100 --workers "$workers"
done
dexenvs leaderboard build
