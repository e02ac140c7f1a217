"""mcep.rollout: lockstep evaluation of many policies."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from mcep.errors import UserError
from mcep.rollout import (
    EvalResult,
    clear_env_cache,
    evaluate_policies,
    rollout_policies,
)

IP = "InvertedPendulum-v5"  # obs [x, theta, xdot, thetadot], terminates when the pole falls
GOOD = np.array([1.0, 10.0, 1.0, 1.0], np.float32)  # PD-like controller: balances
SHAKY = np.array([0.0, 1.0, 0.0, 0.1], np.float32)  # falls after a varying number of steps


def linear(w):
    """obs (..., obs_dim) -> (..., 1). Elementwise product + last-axis sum: every row is computed
    the same way whatever the batch shape, so batched and per-env calls agree bitwise."""
    w = np.asarray(w, np.float32)
    return lambda obs: (obs * w).sum(-1, keepdims=True)


def pendulum_policy(obs):
    # obs [cos th, sin th, thdot]; something non-trivial (and larger than the bounds sometimes)
    return (-3.0 * obs[..., 1:2] - 0.5 * obs[..., 2:3]).astype(np.float32)


def sequential(env_id, policy, episodes, seed, max_episode_steps=None):
    """A plain gymnasium loop, one env, episode j reset with seed + j."""
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    env = gym.make(env_id, **kwargs)
    low, high = env.action_space.low, env.action_space.high
    rets, lens = [], []
    for j in range(episodes):
        obs, _ = env.reset(seed=seed + j)
        ret, steps, done = 0.0, 0, False
        while not done:
            a = np.clip(policy(np.asarray(obs, np.float32)), low, high)
            obs, r, term, trunc, _ = env.step(a)
            ret += float(r)
            steps += 1
            done = term or trunc
        rets.append(ret)
        lens.append(steps)
    env.close()
    return np.array(rets), np.array(lens)


def test_shapes_and_time_limit_on_pendulum():
    res = rollout_policies("Pendulum-v1", pendulum_policy, 2, 3, seed=0, max_episode_steps=37)
    assert isinstance(res, EvalResult)
    assert res.returns.shape == (2, 3) and res.returns.dtype == np.float64
    assert res.lengths.shape == (2, 3) and res.lengths.dtype == np.int64
    assert (res.lengths == 37).all() and not res.terminated.any()
    assert res.mean_returns.shape == (2,)
    # different reset seeds -> different start states -> different returns
    assert len(set(res.returns[0].tolist())) == 3


def test_matches_sequential_gymnasium_loop_exactly():
    for env_id, policy, limit in [
        (IP, linear(SHAKY), 150),
        (IP, linear(GOOD), 60),
        ("Pendulum-v1", pendulum_policy, None),
    ]:
        res = rollout_policies(env_id, policy, 2, 4, seed=11, max_episode_steps=limit)
        rets, lens = sequential(env_id, policy, 4, seed=11, max_episode_steps=limit)
        for p in range(2):
            assert res.returns[p].tolist() == rets.tolist()
            assert res.lengths[p].tolist() == lens.tolist()


def test_copies_of_one_policy_give_identical_rows():
    returns = evaluate_policies(IP, linear(SHAKY), 4, 5, seed=3, max_episode_steps=200)
    assert returns.shape == (4, 5)
    for p in range(1, 4):
        assert returns[p].tolist() == returns[0].tolist()


def test_different_policies_in_one_call_match_separate_calls():
    weights = np.stack([GOOD, SHAKY, np.zeros(4, np.float32)])[:, None, :]  # (P, 1, obs_dim)
    mixed = rollout_policies(IP, linear(weights), 3, 4, seed=5, max_episode_steps=80)
    for p in range(3):
        alone = rollout_policies(IP, linear(weights[p, 0]), 1, 4, seed=5, max_episode_steps=80)
        assert mixed.returns[p].tolist() == alone.returns[0].tolist()
        assert mixed.lengths[p].tolist() == alone.lengths[0].tolist()


def test_deterministic_across_calls_and_env_reuse():
    args = (IP, linear(SHAKY), 2, 3)
    first = evaluate_policies(*args, seed=7, max_episode_steps=100)
    evaluate_policies(*args, seed=1000, max_episode_steps=100)  # dirty the pooled envs
    again = evaluate_policies(*args, seed=7, max_episode_steps=100)
    clear_env_cache()
    fresh = evaluate_policies(*args, seed=7, max_episode_steps=100)
    assert first.tolist() == again.tolist() == fresh.tolist()


def test_act_sees_a_fixed_shape_and_finished_rows_keep_their_last_obs():
    calls = []

    def act(obs):
        calls.append(obs)
        w = np.stack([GOOD, -GOOD])[:, None, :]  # policy 1 falls over fast
        return (obs * w).sum(-1, keepdims=True)

    res = rollout_policies(IP, act, 2, 3, seed=0, max_episode_steps=30)
    assert len(calls) == 30  # the longest episode
    assert all(c.shape == (2, 3, 4) and c.dtype == np.float32 for c in calls)
    assert (res.lengths[0] == 30).all() and not res.terminated[0].any()
    assert (res.lengths[1] < 30).all() and res.terminated[1].all()
    for j in range(3):
        n = res.lengths[1, j]
        last = calls[n][1, j]  # observation after its final step
        for c in calls[n:]:
            assert c[1, j].tolist() == last.tolist()


def test_zero_policy_falls_good_policy_balances():
    zero = rollout_policies(IP, lambda o: np.zeros(o.shape[:-1] + (1,)), 1, 5, 0, 100)
    good = rollout_policies(IP, linear(GOOD), 1, 5, 0, 100)
    assert zero.terminated.all() and (zero.lengths < 100).all()
    assert (good.lengths == 100).all() and not good.terminated.any()
    assert (good.returns > zero.returns).all()
    assert (good.returns == 100.0).all()  # reward 1 per step, no termination


def test_actions_are_clipped_to_the_action_space():
    big = rollout_policies(IP, lambda o: np.full(o.shape[:-1] + (1,), 50.0), 1, 2, 0, 50)
    bound = rollout_policies(IP, lambda o: np.full(o.shape[:-1] + (1,), 3.0), 1, 2, 0, 50)
    assert big.returns.tolist() == bound.returns.tolist()


def test_bad_actions_raise():
    with pytest.raises(ValueError, match="shape"):
        evaluate_policies(IP, lambda o: np.zeros((5, 1)), 2, 3, 0, 10)
    with pytest.raises(ValueError, match="non-finite"):
        evaluate_policies(IP, lambda o: np.full(o.shape[:-1] + (1,), np.nan), 1, 2, 0, 10)
    with pytest.raises(UserError):
        evaluate_policies(IP, linear(GOOD), 0, 2, 0, 10)


def test_non_finite_actions_of_finished_episodes_are_ignored():
    def act(obs):
        out = (obs * GOOD).sum(-1, keepdims=True)
        out[0, 0] = np.nan if act.calls >= 5 else -3.0  # episode (0, 0) falls before step 5
        act.calls += 1
        return out

    act.calls = 0
    res = rollout_policies(IP, act, 1, 2, 0, 20)
    assert res.lengths[0, 0] <= 5 and res.lengths[0, 1] == 20


def test_progress_bar_runs():
    rets = evaluate_policies("Pendulum-v1", pendulum_policy, 1, 2, 0, 5, progress=True)
    assert rets.shape == (1, 2)
