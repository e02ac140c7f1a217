"""Small shared pieces for the tests: synthetic data and plain-numpy network forwards."""

from __future__ import annotations

import numpy as np


def synthetic_arrays(n: int = 512, obs_dim: int = 3, act_dim: int = 2, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    rew = rng.standard_normal(n).astype(np.float32)
    nxt = rng.standard_normal((n, obs_dim)).astype(np.float32)
    done = (rng.uniform(size=n) < 0.05).astype(np.float32)
    return obs, act, rew, nxt, done


def mlp_forward(layers: dict, x: np.ndarray, activation=lambda h: np.maximum(h, 0.0)):
    """Forward of mcep.nets.MLP params {'Dense_0': {kernel, bias}, ...} in float64 numpy."""
    names = sorted(layers, key=lambda k: int(k.split("_")[1]))
    h = np.asarray(x, np.float64)
    for i, name in enumerate(names):
        h = h @ np.asarray(layers[name]["kernel"], np.float64) + np.asarray(layers[name]["bias"])
        if i + 1 < len(names):
            h = activation(h)
    return h
