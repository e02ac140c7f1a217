"""How far apart the scales of Humanoid-v5's observation features are in one dataset.

    .venv/bin/python results/humanoid-v5/checks/obs_scale.py data/humanoid-medium-v5.hdf5 \
        > results/humanoid-v5/checks/obs-scale.json

For each block of Humanoid-v5's default 348-dimensional observation (Gymnasium's layout), the
largest and the median per-feature standard deviation over the whole dataset and the largest
absolute value: the reason the comparison's IQL and CRR jobs standardise observations.
"""

import json
import sys

import h5py
import numpy as np

# Humanoid-v5, default options: qpos without x, y; qvel; cinert; cvel; qfrc_actuator; cfrc_ext
BLOCKS = {
    "qpos[2:]": 22,
    "qvel": 23,
    "cinert": 130,
    "cvel": 78,
    "qfrc_actuator": 17,
    "cfrc_ext": 78,
}

path = sys.argv[1]
with h5py.File(path, "r") as f:
    obs = f["observations"]
    n, dim = obs.shape
    assert dim == sum(BLOCKS.values()), f"{path}: {dim} observation features, expected 348"
    total = np.zeros(dim)
    square = np.zeros(dim)
    peak = np.zeros(dim)
    for start in range(0, n, 100_000):
        x = obs[start : start + 100_000].astype(np.float64)
        total += x.sum(0)
        square += (x**2).sum(0)
        peak = np.maximum(peak, np.abs(x).max(0))
std = np.sqrt(np.maximum(square / n - (total / n) ** 2, 0.0))
out, i = {"dataset": path, "transitions": int(n), "blocks": {}}, 0
for name, size in BLOCKS.items():
    s, p = std[i : i + size], peak[i : i + size]
    out["blocks"][name] = {
        "features": size,
        "std_max": round(float(s.max()), 4),
        "std_median": round(float(np.median(s)), 4),
        "abs_max": round(float(p.max()), 4),
    }
    i += size
print(json.dumps(out, indent=2))
