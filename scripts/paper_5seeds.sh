#!/usr/bin/env bash
# Run (or resume) the paper-5seeds study in the order its issue sets: ce, sac, ctd4 on every task, then
# td3, then the recommended agent (ce_plus), then kl on seeds 1-2, then (for the paper's time claims
# about them) the Wasserstein and Hellinger losses on Pendulum, seeds 1-5. Finished runs are skipped, so the
# same command resumes from the committed directory on any machine.
# Usage: scripts/paper_5seeds.sh [OUT] (default docs/studies/paper-5seeds); WORKERS=N (default 2).
set -euo pipefail
out=${1:-docs/studies/paper-5seeds}
all=(--envs Pendulum-v1 LunarLanderContinuous-v3 MountainCarContinuous-v0 BipedalWalker-v3)
common=(--preset paper --set compile=true --set threads=1 --workers "${WORKERS:-2}" --out "$out")
qbins study "${common[@]}" "${all[@]}" --seeds 1-5 --agents ce sac ctd4
qbins study "${common[@]}" "${all[@]}" --seeds 1-5 --agents td3
qbins study "${common[@]}" "${all[@]}" --seeds 1-5 --agents ce_plus
qbins study "${common[@]}" "${all[@]}" --seeds 1-2 --agents kl
qbins study "${common[@]}" --study losses --envs Pendulum-v1 --seeds 1-5 --agents ce
