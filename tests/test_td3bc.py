"""TD3BC losses against hand computations, and independent seeds."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import mlp_forward, synthetic_arrays

from mcep.algos.base import Batch, Spec
from mcep.algos.td3bc import TD3BCConfig, make_td3bc
from mcep.engine import make_chunk_fn
from mcep.mcep import with_mcep
from mcep.train import initial_states

jax.config.update("jax_enable_x64", False)

SPEC = Spec(obs_dim=3, act_dim=2)


def tiny_batch(seed=0, n=5):
    obs, act, rew, nxt, done = synthetic_arrays(n, SPEC.obs_dim, SPEC.act_dim, seed)
    done[0] = 1.0
    return Batch(*(jnp.asarray(x) for x in (obs, act, rew, nxt, done)))


def actor_np(params, obs):
    return np.tanh(mlp_forward(params["params"]["MLP_0"], obs))


def critic_np(params, i, obs, act):
    layers = jax.tree.map(lambda x: np.asarray(x)[i], params["params"]["VmapCritic_0"]["MLP_0"])
    return mlp_forward(layers, np.concatenate([obs, act], axis=1))[:, 0]


@pytest.fixture
def algo_state():
    cfg = TD3BCConfig(hidden=(4, 4), policy_noise=0.0)
    algo = make_td3bc(replace(cfg, alpha_target=2.5))
    state = algo.init(jax.random.PRNGKey(3), SPEC)
    return cfg, algo, state


def test_actor_loss_matches_hand_computation(algo_state):
    _, algo, state = algo_state
    batch = tiny_batch()
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    pi = actor_np(state.actor, obs)
    q1 = critic_np(state.critic, 0, obs, pi)
    expected = -2.5 / np.abs(q1).mean() * q1.mean() + ((pi - act) ** 2).mean()
    loss, info = algo.policy_loss(state.actor, state, batch, jax.random.PRNGKey(0), 2.5)
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    assert float(info["bc_loss"]) == pytest.approx(((pi - act) ** 2).mean(), rel=1e-5)
    # A stronger Q weight changes the loss by exactly the Q term.
    loss10, _ = algo.policy_loss(state.actor, state, batch, jax.random.PRNGKey(0), 10.0)
    q_term = -q1.mean() / np.abs(q1).mean()
    assert float(loss10 - loss) == pytest.approx(7.5 * q_term, rel=1e-4, abs=1e-5)


def test_lambda_is_not_differentiated(algo_state):
    _, algo, state = algo_state
    batch = tiny_batch(1)
    from mcep.nets import Critic, ensemble_member

    q1 = Critic((4, 4))

    def fixed_lambda_loss(actor):
        pi = algo.act(actor, batch.observations)
        q = q1.apply(ensemble_member(state.critic, 0), batch.observations, pi)
        lam = 2.5 / jax.lax.stop_gradient(jnp.abs(q).mean())
        return -lam * q.mean() + jnp.mean((pi - batch.actions) ** 2)

    g_algo = jax.grad(lambda a: algo.policy_loss(a, state, batch, None, 2.5)[0])(state.actor)
    g_ref = jax.grad(fixed_lambda_loss)(state.actor)
    for a, b in zip(jax.tree.leaves(g_algo), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)


def test_critic_loss_matches_hand_computation(algo_state):
    cfg, algo, state = algo_state
    batch = tiny_batch(2)
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    nxt = np.asarray(batch.next_observations)
    next_a = np.clip(actor_np(state.actor_target, nxt), -1, 1)  # no smoothing noise here
    next_q = np.minimum(
        critic_np(state.critic_target, 0, nxt, next_a),
        critic_np(state.critic_target, 1, nxt, next_a),
    )
    y = np.asarray(batch.rewards) + 0.99 * (1 - np.asarray(batch.dones)) * next_q
    q = np.stack([critic_np(state.critic, i, obs, act) for i in range(2)])
    expected = ((q - y) ** 2).mean()
    _, metrics = algo.update(state, batch, jax.random.PRNGKey(0), jnp.int32(0))
    assert float(metrics["critic_loss"]) == pytest.approx(expected, rel=1e-5)
    assert float(metrics["q_mean"]) == pytest.approx(q[0].mean(), rel=1e-5, abs=1e-6)


def test_policy_delay_and_soft_updates(algo_state):
    cfg, algo, state = algo_state
    batch = tiny_batch(3)
    s1, m1 = algo.update(state, batch, jax.random.PRNGKey(0), jnp.int32(0))
    # Step 0 updates only the critic: actor and both targets untouched.
    for a, b in zip(jax.tree.leaves(s1.actor), jax.tree.leaves(state.actor), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(
        jax.tree.leaves(s1.critic_target), jax.tree.leaves(state.critic_target), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert float(m1["actor_loss"]) == 0.0
    s2, m2 = algo.update(s1, batch, jax.random.PRNGKey(1), jnp.int32(1))
    assert float(m2["actor_loss"]) != 0.0
    # Targets moved by exactly tau towards the online networks.
    for t, t0, o in zip(
        jax.tree.leaves(s2.critic_target),
        jax.tree.leaves(s1.critic_target),
        jax.tree.leaves(s2.critic),
        strict=True,
    ):
        np.testing.assert_allclose(
            t, 0.995 * np.asarray(t0) + 0.005 * np.asarray(o), rtol=1e-5, atol=1e-7
        )


def run_chunks(agent, n_chunks=3, length=100, seeds=(0, 1)):
    data = tuple(jnp.asarray(x) for x in synthetic_arrays(2000, SPEC.obs_dim, SPEC.act_dim))
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    states = initial_states(agent, keys, SPEC)
    f = make_chunk_fn(agent, 64, length)
    losses = []
    for c in range(n_chunks):
        states, m = f(states, keys, np.int32(c * length), np.int32((c + 1) * length), data)
        losses.append(np.asarray(m["critic_loss"]))  # per step, per seed
    return states, np.stack(losses)


def test_seeds_are_independent_of_each_other():
    base = make_td3bc(TD3BCConfig(hidden=(32, 32)))
    agent = with_mcep(base, (10.0,))
    # Same shapes as each other, so one compiled program; seed 1 must not notice seed 0 vs 5.
    first, _ = run_chunks(agent, n_chunks=1, seeds=(0, 1))
    second, _ = run_chunks(agent, n_chunks=1, seeds=(5, 1))
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True):
        np.testing.assert_array_equal(a[1], b[1])
    critic_first, critic_second = (
        jax.tree.leaves(first.base.critic),
        jax.tree.leaves(second.base.critic),
    )
    assert not np.array_equal(critic_first[-1][0], critic_second[-1][0])
