#!/usr/bin/env bash
# The DeepMind Control study (docs/studies/dmc-recipe/plan.toml): the recipe and its matched control
# interleaved by seed, then qbins's sac; 100k env steps, the MuJoCo preset's evaluation protocol and
# warm-up (5,000 random steps). Each invocation's finished runs are committed as they land; a rerun
# skips them. Usage: scripts/dmc_recipe.sh [QBINS_ROOT]  (needs pip install -e ".[dmc]")
set -euo pipefail
root=${1:-$(git -C "$(dirname "$0")" rev-parse --show-toplevel)}
out=$root/docs/studies/dmc-recipe
envs=(dm_control/cheetah-run-v0 dm_control/walker-walk-v0 dm_control/hopper-hop-v0)
common=(--preset mujoco --set warmup_steps=5000 --set compile=true --set threads=1 --workers 2 --out "$out")
for s in 1 2 3; do
  qbins study --study recipe "${common[@]}" --envs "${envs[@]}" --seeds $s --labels sac_ce_scaled_obs_gamma sac_ln_scaled_obs_gamma
  "$root/scripts/commit_study.sh" "$out" "Study dmc-recipe: seed $s of the recipe and its matched control"
done
qbins study "${common[@]}" --envs "${envs[@]}" --agents sac --seeds 1-3
"$root/scripts/commit_study.sh" "$out" "Study dmc-recipe: sac, seeds 1-3"
