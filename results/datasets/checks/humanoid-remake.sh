#!/bin/bash
# Issue 15: remake humanoid-expert-v5 and humanoid-medium-v5 from a fresh clone's committed policies; compare with the committed cards.
cd /tmp/vh/c
export PYTHONPATH=/tmp/vh/c/src
for n in expert medium; do
  /work/main/.venv/bin/mcep data make humanoid-$n-v5 --out /tmp/vh/humanoid-$n-v5.hdf5 --no-progress
  /work/main/.venv/bin/python -c "
import h5py, json
a = h5py.File('/tmp/vh/humanoid-$n-v5.hdf5').attrs['arrays_sha256']
b = json.load(open('results/datasets/humanoid-$n-v5.json'))['arrays_sha256']
print('humanoid-$n-v5 remake identical to card:', a == b, a, b)"
done
