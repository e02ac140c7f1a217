"""Env steps/s of ``mcep.rollout.evaluate_policies`` vs a plain sequential gymnasium loop.

Hopper-v5, a uniform-random numpy policy, P=2 policies x E=10 episodes per call. Both sides
run the same episodes (seeds ``seed + j``) the same number of times, in the same process.
Prints one JSON line. ``cold`` includes building the P*E environments (first call, empty env
pool); ``warm`` reuses the pooled environments, as repeated evaluations during training do.
The sequential loop reuses one environment built outside the timed region.

    .venv/bin/python benchmarks/rollout_speed.py [--env Hopper-v5] [--reps 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import gymnasium as gym
import numpy as np

from mcep.envs import make_env
from mcep.rollout import clear_env_cache, rollout_policies


def random_policy(space, rng):
    low, high = space.low, space.high

    def act(obs):
        return rng.uniform(low, high, size=obs.shape[:-1] + low.shape).astype(np.float32)

    return act


def run_rollout(env_id, P, E, seed, space):
    rng = np.random.default_rng(seed)
    t = time.perf_counter()
    res = rollout_policies(env_id, random_policy(space, rng), P, E, seed)
    return int(res.lengths.sum()), time.perf_counter() - t


def run_sequential(env, P, E, seed):
    """One (already built) env, P*E episodes one after another, one policy call per step."""
    rng = np.random.default_rng(seed)
    t = time.perf_counter()
    low, high = env.action_space.low, env.action_space.high
    steps = 0
    for _ in range(P):
        for j in range(E):
            obs, _ = env.reset(seed=seed + j)
            done = False
            while not done:
                a = rng.uniform(low, high).astype(np.float32)
                a = np.clip(a, low, high)
                obs, r, term, trunc, _ = env.step(a)
                steps += 1
                done = term or trunc
    return steps, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="Hopper-v5")
    ap.add_argument("--policies", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--reps", type=int, default=5, help="timed repetitions (median reported)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    env_id, P, E = args.env, args.policies, args.episodes
    space = make_env(env_id).action_space

    clear_env_cache()
    cold_steps, cold_s = run_rollout(env_id, P, E, args.seed, space)
    env = make_env(env_id)
    run_sequential(env, P, E, args.seed)  # warm-up
    warm, seq = [], []
    total = {"rollout": 0, "sequential": 0}
    for r in range(args.reps):
        s = args.seed + 1000 * (r + 1)
        steps, dt = run_rollout(env_id, P, E, s, space)
        warm.append(steps / dt)
        total["rollout"] += steps
        steps, dt = run_sequential(env, P, E, s)
        seq.append(steps / dt)
        total["sequential"] += steps
    env.close()
    clear_env_cache()

    out = {
        "benchmark": "rollout_speed",
        "env": env_id,
        "policy": "uniform-random numpy",
        "num_policies": P,
        "episodes": E,
        "reps": args.reps,
        "evaluate_policies_steps_per_s": round(statistics.median(warm), 1),
        "evaluate_policies_cold_steps_per_s": round(cold_steps / cold_s, 1),
        "sequential_steps_per_s": round(statistics.median(seq), 1),
        "speedup": round(statistics.median(warm) / statistics.median(seq), 3),
        "mean_episode_length": round(total["rollout"] / (args.reps * P * E), 1),
        "gymnasium": gym.__version__,
        "python": platform.python_version(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
