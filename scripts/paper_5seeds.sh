#!/usr/bin/env bash
# Run (or resume) the paper-5seeds study in the order its issue sets: ce, sac, ctd4 on every task, then
# td3, then the recommended agent (ce_plus), then kl on seeds 1-2. Then, for the paper's time claims
# about the Wasserstein and Hellinger losses, a study of its own (ce and its two loss variants on
# Pendulum, seeds 1-5, all timed on the machine that runs it): a time is compared only between runs
# timed on one CPU, and the main study's ce may have been timed on another. Finished runs are skipped,
# so the same command resumes from the committed directories on any machine.
# Usage: scripts/paper_5seeds.sh [OUT [LOSSES_OUT]] (default docs/studies/paper-5seeds and
# docs/studies/paper-losses); WORKERS=N (default 2). The time claims are judged on a timing study made apart,
# with nothing else running (qbins study --study timing --out docs/studies/timing); the report then reads it:
#   qbins report OUT --also docs/studies/timing --out docs/reproduction --markdown docs/reproduction.md
set -euo pipefail
out=${1:-docs/studies/paper-5seeds}
losses=${2:-docs/studies/paper-losses}
all=(--envs Pendulum-v1 LunarLanderContinuous-v3 MountainCarContinuous-v0 BipedalWalker-v3)
speed=(--preset paper --set compile=true --set threads=1 --workers "${WORKERS:-2}")
common=("${speed[@]}" --out "$out")
qbins study "${common[@]}" "${all[@]}" --seeds 1-5 --agents ce sac ctd4
qbins study "${common[@]}" "${all[@]}" --seeds 1-5 --agents td3
qbins study "${common[@]}" "${all[@]}" --seeds 1-5 --agents ce_plus
qbins study "${common[@]}" "${all[@]}" --seeds 1-2 --agents kl
qbins study "${speed[@]}" --out "$losses" --study losses --envs Pendulum-v1 --seeds 1-5 --agents ce
