"""Vectorised evaluation of many policies at once (the evaluation hot path during training).

``P`` policies x ``E`` episodes run as ``P * E`` environments stepped in lockstep. Each step
calls ``act`` once with *all* observations, shape ``(P, E, obs_dim)`` float32, and expects
actions ``(P, E, act_dim)``. Environments that have finished keep their last observation in
that array and their actions are ignored, so ``act`` always sees the same shape and a jitted
caller compiles once. Episode ``j`` of every policy is reset with seed ``seed + j``: all
policies face the same start states (common random numbers), and the result is a function of
the inputs only.

Each environment is built with :func:`mcep.envs.make_env` and stepped one by one, exactly as a
plain ``env.reset(seed=...)`` / ``env.step(np.clip(a, low, high))`` loop would (the returns are
bitwise those of such a loop). For speed the pass-through wrappers that ``gymnasium.make``
adds (``PassiveEnvChecker``, ``OrderEnforcing``, ``TimeLimit``) are stepped around, the time
limit is applied here, and MuJoCo environments are kept in a small per-process pool between
calls (a MuJoCo reset with a seed restores the full simulation state, so reuse changes nothing;
:func:`clear_env_cache` empties the pool).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

from mcep.envs.mujoco import make_env
from mcep.errors import UserError

__all__ = [
    "EvalResult",
    "clear_env_cache",
    "evaluate_policies",
    "rollout_policies",
]

_PASS_THROUGH = (OrderEnforcing, PassiveEnvChecker)
_MAX_POOLED_PER_KEY = 512


@dataclass(frozen=True)
class EvalResult:
    """Outcome of :func:`rollout_policies`; row ``p`` is policy ``p``, column ``j`` episode ``j``.

    ``returns``: undiscounted episode returns, float64 ``(P, E)``.
    ``lengths``: steps taken, int64 ``(P, E)`` (at most the time limit).
    ``terminated``: bool ``(P, E)``, True where the episode ended by a true termination
    (False where it hit the time limit).
    """

    returns: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray

    @property
    def mean_returns(self) -> np.ndarray:
        """Mean return per policy, shape ``(P,)``."""
        return self.returns.mean(axis=1)


class _Slot:
    """One environment: the object ``make_env`` returned and the core we actually step."""

    __slots__ = ("env", "core", "limit", "poolable")

    def __init__(self, env: gym.Env) -> None:
        self.env = env
        core, limit = env, None
        while isinstance(core, gym.Wrapper):
            if type(core) is TimeLimit:
                limit = core._max_episode_steps if limit is None else limit
            elif type(core) not in _PASS_THROUGH:
                break
            core = core.env
        self.core = core
        self.limit = limit
        self.poolable = _is_mujoco(env.unwrapped)


def _is_mujoco(env) -> bool:
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:  # pragma: no cover - mujoco is a dependency
        return False
    return isinstance(env, MujocoEnv)


_pool: dict[tuple, list[_Slot]] = {}
_pool_lock = threading.Lock()


def clear_env_cache() -> None:
    """Close and forget every pooled environment."""
    with _pool_lock:
        slots = [s for lst in _pool.values() for s in lst]
        _pool.clear()
    for s in slots:
        s.env.close()


def _pool_key(env_id: str, max_episode_steps: int | None, env_kwargs: dict) -> tuple | None:
    try:
        key = (env_id, max_episode_steps, tuple(sorted(env_kwargs.items())))
        hash(key)
    except TypeError:
        return None
    return key


def _acquire(env_id: str, n: int, max_episode_steps: int | None, env_kwargs: dict):
    key = _pool_key(env_id, max_episode_steps, env_kwargs)
    slots: list[_Slot] = []
    if key is not None:
        with _pool_lock:
            free = _pool.get(key, [])
            take = min(n, len(free))
            if take:
                slots = free[-take:]
                del free[-take:]
    kwargs = dict(env_kwargs)
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    while len(slots) < n:
        slots.append(_Slot(make_env(env_id, **kwargs)))
    return key, slots


def _release(key: tuple | None, slots: list[_Slot]) -> None:
    keep = [s for s in slots if s.poolable] if key is not None else []
    drop = [s for s in slots if key is None or not s.poolable]
    if keep:
        with _pool_lock:
            lst = _pool.setdefault(key, [])
            room = max(0, _MAX_POOLED_PER_KEY - len(lst))
            lst.extend(keep[:room])
            drop.extend(keep[room:])
    for s in drop:
        s.env.close()


def rollout_policies(
    env_id: str,
    act: Callable[[np.ndarray], np.ndarray],
    num_policies: int,
    episodes: int,
    seed: int,
    max_episode_steps: int | None = None,
    *,
    progress: bool = False,
    env_kwargs: dict | None = None,
) -> EvalResult:
    """Run ``num_policies`` x ``episodes`` episodes in lockstep; returns, lengths, terminations.

    ``act(obs)``: obs float32 ``(P, E, obs_dim)`` -> actions ``(P, E, act_dim)`` (numpy or
    anything ``np.asarray`` accepts, e.g. a JAX array). Actions are clipped to the action
    space (in the dtype ``act`` returned, as a plain loop would pass them). Rows of finished
    episodes hold their last observation; their actions are ignored.
    Episode ``j`` of every policy resets with seed ``seed + j``. ``max_episode_steps``
    overrides the environment's time limit. ``progress`` shows a tqdm bar over episodes.
    Raises ``ValueError`` if ``act`` returns the wrong shape or non-finite actions for a
    running episode.
    """
    P, E = int(num_policies), int(episodes)
    if P < 1 or E < 1:
        raise UserError(f"num_policies and episodes must be >= 1, got {P} and {E}")
    if max_episode_steps is not None and int(max_episode_steps) < 1:
        raise UserError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    env_kwargs = dict(env_kwargs or {})
    n = P * E
    key, slots = _acquire(env_id, n, max_episode_steps, env_kwargs)
    try:
        return _run(env_id, act, P, E, int(seed), max_episode_steps, progress, slots)
    finally:
        _release(key, slots)


def _run(env_id, act, P, E, seed, max_episode_steps, progress, slots) -> EvalResult:
    n = P * E
    first = slots[0].env
    space = first.action_space
    if not isinstance(space, gym.spaces.Box):
        raise UserError(f"{env_id}: only Box action spaces are supported, got {space}")
    obs_shape = first.observation_space.shape
    if obs_shape is None or len(obs_shape) != 1:
        raise UserError(f"{env_id}: only flat (1-D) observations are supported, got {obs_shape}")
    obs_dim, act_dim = int(obs_shape[0]), int(np.prod(space.shape))
    low, high = space.low.reshape(-1), space.high.reshape(-1)

    limit = max_episode_steps if max_episode_steps is not None else slots[0].limit
    if limit is None:
        spec = first.spec
        limit = spec.max_episode_steps if spec is not None else None
    if limit is None:
        raise UserError(f"{env_id} has no time limit: pass max_episode_steps")
    limit = int(limit)

    obs = np.empty((n, obs_dim), dtype=np.float32)
    for i, slot in enumerate(slots):
        o, _ = slot.core.reset(seed=seed + i % E)
        obs[i] = np.asarray(o).reshape(-1)
    cores = [s.core for s in slots]

    returns = [0.0] * n
    lengths = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    active = list(range(n))
    want = (P, E, act_dim)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc=f"eval {env_id}", unit="ep", leave=False)
    try:
        t = 0
        while active:
            raw = np.asarray(act(obs.reshape(P, E, obs_dim).copy()))
            if raw.shape != want:
                if raw.size != n * act_dim:
                    raise ValueError(f"act returned actions of shape {raw.shape}, expected {want}")
                raw = raw.reshape(want)
            a = raw.reshape(n, act_dim)
            if not np.issubdtype(a.dtype, np.floating):
                a = a.astype(np.float64)
            if not np.isfinite(a).all() and not np.isfinite(a[active]).all():
                raise ValueError(f"act returned non-finite actions at step {t} on {env_id}")
            a = np.clip(a, low, high)
            t += 1
            still = []
            for i in active:
                o, r, term, trunc, _ = cores[i].step(a[i].reshape(space.shape))
                obs[i] = np.asarray(o).reshape(-1)
                returns[i] += float(r)
                if term or trunc or t >= limit:
                    lengths[i] = t
                    terminated[i] = bool(term)
                else:
                    still.append(i)
            if bar is not None and len(still) != len(active):
                bar.update(len(active) - len(still))
            active = still
    finally:
        if bar is not None:
            bar.close()
    return EvalResult(
        returns=np.asarray(returns, dtype=np.float64).reshape(P, E),
        lengths=lengths.reshape(P, E),
        terminated=terminated.reshape(P, E),
    )


def evaluate_policies(
    env_id: str,
    act: Callable[[np.ndarray], np.ndarray],
    num_policies: int,
    episodes: int,
    seed: int,
    max_episode_steps: int | None = None,
    *,
    progress: bool = False,
    env_kwargs: dict | None = None,
) -> np.ndarray:
    """Undiscounted returns, float64 ``(num_policies, episodes)``; see :func:`rollout_policies`.

    Use :func:`rollout_policies` for the episode lengths and termination flags as well.
    """
    return rollout_policies(
        env_id,
        act,
        num_policies,
        episodes,
        seed,
        max_episode_steps,
        progress=progress,
        env_kwargs=env_kwargs,
    ).returns
