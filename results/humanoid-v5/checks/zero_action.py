"""The return of a Humanoid-v5 that does nothing (all-zero actions): what a policy that has
learnt nothing useful scores, for reading the state checks beside this file.

    .venv/bin/python results/humanoid-v5/checks/zero_action.py \
        > results/humanoid-v5/checks/zero-action.json

Ten episodes, reset seeds 0-9, default Humanoid-v5 options.
"""

import json

import gymnasium as gym
import numpy as np

env = gym.make("Humanoid-v5")
returns, lengths = [], []
for seed in range(10):
    env.reset(seed=seed)
    total, steps, done = 0.0, 0, False
    while not done:
        _, reward, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape))
        total, steps, done = total + float(reward), steps + 1, terminated or truncated
    returns.append(total)
    lengths.append(steps)
print(
    json.dumps(
        {
            "env": "Humanoid-v5",
            "policy": "all-zero actions",
            "episodes": len(returns),
            "return_mean": round(float(np.mean(returns)), 2),
            "return_min": round(float(np.min(returns)), 2),
            "return_max": round(float(np.max(returns)), 2),
            "length_mean": float(np.mean(lengths)),
        },
        indent=2,
    )
)
