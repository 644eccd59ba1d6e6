#!/usr/bin/env bash
# The GPU path in one short script (about 10 minutes on one GPU): run it on a machine with CUDA, from
# the repository root, with qbins installed (pip install -e ".[test]" with a CUDA build of torch 2.13).
# It never runs in CI (the project must never need a GPU). What it checks and prints:
#   1. the CUDA tests of the suite (they skip without CUDA): per-seed device RNG streams in populations;
#   2. every agent trains on --device cuda (1,500 steps each on Pendulum-v1, eager): learn_steps_per_s;
#   3. a population of 30 ce seeds on one GPU (3,000 steps, compiled): env steps/s of all seeds together,
#      beside one seed alone (the anchor for GPU throughput is LeanRL's published SAC on an H100).
# Results go to ${OUT:-runs/gpu_check} (summaries) and gpu_check.txt there (the printed table).
set -euo pipefail
out=${OUT:-runs/gpu_check}
mkdir -p "$out"
log="$out/gpu_check.txt"
: > "$log"
say() { echo "$*" | tee -a "$log"; }
python -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print('device:', torch.cuda.get_device_name(0))" | tee -a "$log"
say "== 1. CUDA tests"
python -m pytest -q -p no:cacheprovider -n 0 tests/test_trust.py -k cuda 2>&1 | tail -3 | tee -a "$log"
say "== 2. every agent on --device cuda (Pendulum-v1, 1,500 steps, 500 warm-up, eager)"
for agent in $(python -c "from qbins.registry import AGENTS; print(' '.join(AGENTS))"); do
  qbins train --agent "$agent" --env Pendulum-v1 --steps 1500 --device cuda --no-compile --no-eval --force \
    --set warmup_steps=500 --out "$out/agents/$agent" > "$out/agents-$agent.log" 2>&1 || { say "$agent: FAILED (see $out/agents-$agent.log)"; continue; }
  python - "$out/agents/$agent/summary.json" "$agent" <<'EOF' | tee -a "$log"
import json, sys
d = json.load(open(sys.argv[1]))
print(f"{sys.argv[2]:10s} learn_steps_per_s {d['learn_steps_per_s']:8.1f}  updates {d['update_steps']}")
EOF
done
say "== 3. one seed vs a population of 30 (ce, Pendulum-v1, 3,000 steps, compiled)"
python - "$out" <<'EOF' | tee -a "$log"
import sys, time
import qbins
out = sys.argv[1]
kw = dict(steps=3000, warmup_steps=1000, eval_every=0, test_episodes=0, q_episodes=0, device="cuda", compile=True)
for seeds in ([1], list(range(1, 31))):
    t0 = time.perf_counter()
    runs = qbins.train_population("ce", "Pendulum-v1", seeds=seeds, out=f"{out}/pop{len(seeds)}", progress=False, overwrite=True, **kw)
    s = runs[0].summary
    print(f"population {len(seeds):2d}: {len(seeds) * s['learn_steps_per_s']:8.1f} env steps/s of all seeds "
          f"({s['learn_steps_per_s']:.1f} per seed), compile {s['compile_time_s']:.1f} s, wall {time.perf_counter() - t0:.0f} s")
EOF
say "written: $log"
