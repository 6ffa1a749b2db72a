#!/usr/bin/env bash
# Issue 12's sensed recipe (docs/results/sensed/README.md, session 8): the ppo_f1.sh recipe trained under
# scanner+acoustic sensing on the three-input law's leader estimate (--policy-input estimated), observation
# layout 2 without neighbour slots (--n-neighbours 0: the 19 floats of the leader information). Prints the
# recipe's wall time last.
#
#   agents/recipes/ppo_sensed.sh [SEED [OUT]]    # default: seed 0, runs/ppo_sensed_s$SEED; the policy is OUT/policy.npz
#
# Then: auvform evaluate --sensing scanner+acoustic --controllers lyapunov-3in,rl=OUT/policy.npz \
#           --scenarios F1,F4 --seeds 0-9 --limits realistic
set -euo pipefail
SEED=${1:-0}
OUT=${2:-runs/ppo_sensed_s$SEED}
PYTHON=${PYTHON:-python}
T0=$(date +%s.%N)
"$PYTHON" -m agents.train --obs-layout 2 --n-neighbours 0 --sensing scanner+acoustic --policy-input estimated \
    --total-timesteps 4000000 --seed "$SEED" --out "$OUT" --n-epochs 10 --reward-scale 0.01 --log-std-init -0.5 \
    --gamma 0.97 --action-repeat 5 --n-steps 128 --batch-size 2048 --eval-every 1000000 --abs-error-weight 3 \
    --error-obs-gain 5 --learning-rate-final 0
T1=$(date +%s.%N)
awk -v a="$T0" -v b="$T1" -v out="$OUT" 'BEGIN { printf "recipe ppo_sensed: %s/policy.npz; wall time %.0f s\n", out, b - a }'
