#!/bin/bash
# Does XLA's thread count, not the core count, decide the Humanoid SAC numbers? The original run
# was pinned to one core (pool 1). Re-run it to step 20000 on both cores with PJRT_NPROC=1
# (expect the original's snapshots), and with the default (2; expect a difference).
cd /work/main
for n in 1 2; do
  rm -rf /tmp/hx/run$n
  PJRT_NPROC=$n .venv/bin/mcep data collect Humanoid-v5 --out /tmp/hx/run$n --steps 20000 --no-progress > /tmp/hx/run$n.log 2>&1
  .venv/bin/python -c "
import numpy as np, sys
a = np.load('/tmp/hx/run$n/policies/step_000020000.npz'); b = np.load('runs/collect/humanoid/policies/step_000020000.npz')
print('PJRT_NPROC=$n on', len(__import__('os').sched_getaffinity(0)), 'cores: step-20000 actor equals the original (one core):', all(np.array_equal(a[k], b[k]) for k in b.files))"
done
