#!/usr/bin/env bash
# compile=auto break-even on this machine: ce on Pendulum, one thread, 3,000 learning steps after a 1,000-step warm-up,
# eager, compiled with an empty inductor cache (cold), compiled again (warm). Nothing else running.
cd "$(dirname "$0")/.."
out=/tmp/breakeven; rm -rf $out; mkdir -p $out
export TORCHINDUCTOR_CACHE_DIR=$out/inductor
for name in eager cold warm; do
  c=true; [ $name = eager ] && c=false
  qbins train --agent ce --env Pendulum-v1 --seed 1 --steps 4000 --no-eval --out $out/$name \
    --set warmup_steps=1000 --set threads=1 --set compile=$c > $out/$name.log 2>&1
  python -c "
import json; d=json.load(open('$out/$name/summary.json'))
print('$name', 'learn_steps_per_s=%.1f'%d['learn_steps_per_s'], 'compile_time_s=%.1f'%d['compile_time_s'], 'runnable_avg=%s'%d.get('runnable_avg'), d['cpu'], d['cpu_flags'])"
done
