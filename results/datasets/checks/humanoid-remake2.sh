#!/bin/bash
# Issue 15: remake humanoid-medium-expert-v5 and humanoid-medium-replay-v5 (which re-runs the
# Humanoid SAC run to its medium snapshot, on the one XLA thread recorded with the committed
# policy) from a fresh clone's committed policies; compare with the committed cards.
# Pinned to one core beside the long runs: taskset -c 0 bash humanoid-remake2.sh
cd /tmp/vh2/c
export PYTHONPATH=/tmp/vh2/c/src
export MCEP_CACHE_DIR=/tmp/vh2/cache  # a fresh cache: the SAC re-run starts from nothing
for n in medium-expert medium-replay; do
  /usr/bin/time -f "humanoid-$n-v5: %e s wall, %M KB peak" \
    /work/main/.venv/bin/mcep data make humanoid-$n-v5 --out /tmp/vh2/humanoid-$n-v5.hdf5 --no-progress
  /work/main/.venv/bin/python -c "
import h5py, json
a = h5py.File('/tmp/vh2/humanoid-$n-v5.hdf5').attrs['arrays_sha256']
b = json.load(open('results/datasets/humanoid-$n-v5.json'))['arrays_sha256']
print('humanoid-$n-v5 remake identical to card:', a == b, a, b)"
done
