#!/bin/bash
# Issue 10's medium-replay datasets, remade on BOTH cores (no taskset): the original SAC runs of
# Hopper, HalfCheetah and Walker2d ran with two cores, and XLA's CPU numerics follow the number
# of cores the process may use, so a one-core re-run does not reproduce them.
set -e
cd /work/main
export PYTHONPATH=/work/runs-code2/src
for t in hopper halfcheetah walker2d; do
  f=data/$t-medium-replay-v5.hdf5
  [ -f $f ] || .venv/bin/mcep data make $t-medium-replay-v5 --out $f --no-progress
done
echo "mr-remake: done"
