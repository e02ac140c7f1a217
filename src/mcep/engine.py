"""The compiled engine: data on the device, ``jit(lax.scan(update))`` chunks of updates.

Shared by training (``mcep.train``), fitted Q evaluation (``mcep.choose``) and ``mcep bench``.
The dataset lives on the device once and batches are sampled inside the compiled loop. Each
seed's randomness is ``fold_in(seed_key, step)``, so a run resumed from a checkpoint continues
exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

REWARD_SCALED_FAMILIES = ("hopper", "halfcheetah", "walker2d")


@dataclass
class Prepared:
    arrays: tuple[np.ndarray, ...]  # observations, actions, rewards, next_observations, dones
    obs_mean: np.ndarray
    obs_std: np.ndarray
    reward_scale: float


def prepare_data(dataset, normalize_states: bool, scale_rewards: bool, family: str | None):
    """The training arrays of ``dataset`` and the statistics behind them: state standardisation
    (dataset mean, std + 1e-3) if asked, locomotion reward scaling 1000 / (max - min episode
    return) if asked and the env is one of REWARD_SCALED_FAMILIES."""
    obs = dataset.observations
    if normalize_states:
        mean = obs.mean(axis=0).astype(np.float32)
        std = (obs.std(axis=0) + 1e-3).astype(np.float32)
    else:
        mean = np.zeros(obs.shape[1], np.float32)
        std = np.ones(obs.shape[1], np.float32)
    scale = 1.0
    if scale_rewards and family in REWARD_SCALED_FAMILIES and dataset.num_episodes > 0:
        spread = float(dataset.episode_returns.max() - dataset.episode_returns.min())
        if spread > 0:
            scale = 1000.0 / spread
    return Prepared(transition_arrays(dataset, mean, std, scale), mean, std, scale)


def transition_arrays(dataset, mean, std, reward_scale: float = 1.0) -> tuple[np.ndarray, ...]:
    """(observations, actions, rewards, next_observations, dones) as float32, observations
    standardised with ``mean`` and ``std``, rewards multiplied by ``reward_scale``."""
    return (
        _standardized(dataset.observations, mean, std),
        dataset.actions.astype(np.float32),
        (dataset.rewards * reward_scale).astype(np.float32),
        _standardized(dataset.next_observations, mean, std),
        dataset.dones.astype(np.float32),
    )


def _standardized(x: np.ndarray, mean, std) -> np.ndarray:
    """float32 ``(x - mean) / std`` with one temporary, not three (the same numbers: the same
    two operations in the same dtype, the division done in place)."""
    out = np.subtract(x, mean)
    np.divide(out, std, out=out)
    return out.astype(np.float32, copy=False)


def fixed_length_chunk(step_fn, length: int):
    """f(states, consts, start, end) -> (states, per-step metrics (length, ...)), to be jitted.

    ``step_fn(states, consts, step) -> (states, metrics)`` is one update of everything (every
    seed, or every FQE critic). A chunk is always a scan of ``length`` steps; steps at or past
    ``end`` are skipped by a ``lax.cond``. Every chunk of a run, a short last one included, is
    therefore the same compiled program, which is what makes a resumed or extended run bitwise
    equal to an uninterrupted one (scans of different lengths are not bitwise equal on CPU).
    """
    import jax
    import jax.numpy as jnp

    def body(carry, step):
        states, consts, end = carry

        def run(states):
            return step_fn(states, consts, step)

        def skip(states):
            shapes = jax.eval_shape(run, states)[1]
            return states, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        states, metrics = jax.lax.cond(step < end, run, skip, states)
        return (states, consts, end), metrics

    def chunk(states, consts, start, end):
        steps = start + jnp.arange(length, dtype=jnp.int32)
        (states, *_), metrics = jax.lax.scan(body, (states, consts, end), steps)
        return states, metrics

    return chunk


def sample_batch(key, data: tuple, batch_size: int):
    """``batch_size`` rows drawn uniformly, with replacement, from the arrays of ``data``."""
    import jax

    from mcep.algos.base import Batch

    idx = jax.random.randint(key, (batch_size,), 0, data[0].shape[0])
    return Batch(*(x[idx] for x in data))


def make_chunk_fn(agent, batch_size: int, length: int):
    """jit(f)(states, seed_keys, start, end, data) -> (states, per-step metrics (length, seeds,
    ...)):
    ``agent.update`` on every seed (vmapped), each with its own batches and keys
    ``fold_in(seed_key, step)``."""
    import jax

    def one_seed(state, seed_key, step, data):
        k_sample, k_update = jax.random.split(jax.random.fold_in(seed_key, step))
        return agent.update(state, sample_batch(k_sample, data, batch_size), k_update, step)

    def step_fn(states, consts, step):
        seed_keys, data = consts
        return jax.vmap(one_seed, in_axes=(0, 0, None, None))(states, seed_keys, step, data)

    chunk = fixed_length_chunk(step_fn, length)

    def run(states, seed_keys, start, end, data):
        return chunk(states, (seed_keys, data), start, end)

    return jax.jit(run)


def schedule(start: int, steps: int, log_every: int, eval_every: int) -> list[int]:
    """Chunk boundaries after ``start``: multiples of gcd(log_every, eval_every), and ``steps``."""
    unit = math.gcd(log_every, eval_every)
    points = list(range((start // unit + 1) * unit, steps, unit))
    return [*points, steps] if steps > start else []
