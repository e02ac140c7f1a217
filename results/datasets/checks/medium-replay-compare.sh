#!/bin/bash
# After medium-replay-remake.sh: each remade file's arrays_sha256 against its committed card.
cd /work/main
.venv/bin/python -c "
import h5py, json
for t in ['hopper', 'halfcheetah', 'walker2d']:
    a = h5py.File(f'data/{t}-medium-replay-v5.hdf5', 'r').attrs['arrays_sha256']
    b = json.load(open(f'results/datasets/{t}-medium-replay-v5.json'))['arrays_sha256']
    print(f'{t}-medium-replay-v5 remake identical to card:', a == b, a)"
