#!/usr/bin/env bash
# The held-out MuJoCo runs (docs/mujoco.md, "The held-out tasks"), in the order they were planned: a
# stop after any invocation leaves matched pairs, and a rerun skips every finished run. Each
# invocation's finished runs are committed as they land (scripts/commit_study.sh).
# Usage: scripts/held_out.sh [QBINS_ROOT]  (QBINS_ROOT: the repository the studies are written to and
# committed in; default: this script's; run qbins itself from a frozen worktree's environment.)
set -euo pipefail
root=${1:-$(git -C "$(dirname "$0")" rev-parse --show-toplevel)}
recipe=$root/docs/studies/mujoco-recipe
grid=$root/docs/studies/mujoco-100k
common=(--preset mujoco --set compile=true --set threads=1 --workers 2)
C=sac_ce_scaled_obs_gamma   # sac_ce_recipe's config under the study's label
M=sac_ln_scaled_obs_gamma   # its matched MSE control
N=sac_ce_scaled_obs_gamma_mse
S=sac_ln_scaled_obs_gamma_neutral
commit() { "$root/scripts/commit_study.sh" "$1" "$2"; }
# 1. Humanoid-v4: the recipe and its control, interleaved by seed; then qbins's sac (its own study)
for s in 1 2 3 4 5; do
  qbins study --study recipe "${common[@]}" --envs Humanoid-v4 --seeds $s --labels $C $M --out "$recipe"
  commit "$recipe" "Study mujoco-recipe: Humanoid-v4 seed $s of the recipe and its matched control"
done
qbins study "${common[@]}" --envs Humanoid-v4 --agents sac --seeds 1-5 --out "$grid"
commit "$grid" "Study mujoco-100k: sac on Humanoid-v4, seeds 1-5"
# 2. why on Ant-v4: the same network with MSE, the control with a neutral start
for s in 1 2 3 4 5; do
  qbins study --study recipe "${common[@]}" --envs Ant-v4 --seeds $s --labels $N $S --out "$recipe"
  commit "$recipe" "Study mujoco-recipe: Ant-v4 seed $s of the loss and start ablations"
done
# 3. seeds 9-10 on Hopper-v4 and Walker2d-v4: the recipe, its control, the same network with MSE
for s in 9 10; do
  qbins study --study recipe "${common[@]}" --envs Hopper-v4 Walker2d-v4 --seeds $s --labels $C $M $N --out "$recipe"
  commit "$recipe" "Study mujoco-recipe: seed $s on Hopper-v4 and Walker2d-v4 (recipe, control, same network with MSE)"
done
