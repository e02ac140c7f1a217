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


def bind(algo, spec):
    """``algo`` with its networks built for ``spec`` (its init, traced only): an algorithm acts
    only after its own init, also on parameters that another instance's init made."""
    import jax

    jax.eval_shape(lambda key: algo.init(key, spec), jax.random.PRNGKey(0))
    return algo


def mlp_forward(layers: dict, x: np.ndarray, activation=lambda h: np.maximum(h, 0.0)):
    """Forward of mcep.nets.MLP params {'Dense_0': {kernel, bias}, ...} in float64 numpy."""
    names = sorted(layers, key=lambda k: int(k.split("_")[1]))
    h = np.asarray(x, np.float64)
    for i, name in enumerate(names):
        h = h @ np.asarray(layers[name]["kernel"], np.float64) + np.asarray(layers[name]["bias"])
        if i + 1 < len(names):
            h = activation(h)
    return h


def write_random_d4rl(path, env_id: str = "Hopper-v5", n: int = 3000, seed: int = 0):
    """A small uniform-random D4RL-layout file (terminals and timeouts as Gymnasium gives them)."""
    import gymnasium as gym

    from mcep.data import write_d4rl

    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {
        k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts")
    }
    obs, _ = env.reset(seed=seed)
    episode = 0
    while len(cols["observations"]) < n:
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        nxt, reward, term, trunc, _ = env.step(action)
        for k, v in zip(cols, (obs, action, reward, term, trunc), strict=True):
            cols[k].append(v)
        obs = nxt
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
    env.close()
    arrays = {
        k: np.asarray(v, np.float32 if k != "terminals" and k != "timeouts" else bool)
        for k, v in cols.items()
    }
    write_d4rl(path, arrays, {"env_id": env_id})
    return path


def train_config(algo: str, dataset, **settings):
    """A :class:`mcep.config.TrainConfig` from flat settings, as a sweep file or config.json
    spells them (run options and the algorithm's own fields)."""
    from mcep.config import from_json

    return from_json({"algo": algo, "dataset": str(dataset), **settings})


def assert_recorded(
    run_dir, cfg, env_id: str = "Hopper-v5", act_dim: int = 3, max_action: float = 1.0
) -> None:
    """The run's config.json is ``cfg`` resolved, with the divergence bound the data gave and
    the environment's action bound (Hopper-v5's: 1)."""
    import dataclasses

    from mcep.config import resolve
    from mcep.rundir import load_run_config

    recorded = load_run_config(run_dir)
    assert recorded.run.q_bound > 0  # the divergence bound, resolved from the data
    expected = resolve(cfg, env_id, act_dim)
    run = dataclasses.replace(
        expected.run, q_bound=recorded.run.q_bound, max_action=cfg.run.max_action or max_action
    )
    assert recorded == dataclasses.replace(expected, run=run)
