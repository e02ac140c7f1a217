#!/bin/bash
# Issue 15: remake humanoid-medium-expert-v5 from a fresh clone's committed policies (at
# 9492749, which joins the two 1M-row parts without holding them twice: the first try, in
# humanoid-remake2.sh, was killed for memory beside a training run); compare with its card.
# Pinned to one core beside the long runs: taskset -c 0 bash humanoid-remake3.sh
cd /tmp/vh3/c
export PYTHONPATH=/tmp/vh3/c/src
n=medium-expert
/usr/bin/time -f "humanoid-$n-v5: %e s wall, %M KB peak" \
  /work/main/.venv/bin/mcep data make humanoid-$n-v5 --out /tmp/vh3/humanoid-$n-v5.hdf5 --no-progress
/work/main/.venv/bin/python -c "
import h5py, json
a = h5py.File('/tmp/vh3/humanoid-$n-v5.hdf5').attrs['arrays_sha256']
b = json.load(open('results/datasets/humanoid-$n-v5.json'))['arrays_sha256']
print('humanoid-$n-v5 remake identical to card:', a == b, a, b)"
