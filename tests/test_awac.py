"""AWAC and AWAC-MCEP: losses against hand computations and a short run (the plug-in identity:
test_plugin_identity.py)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import mlp_forward, synthetic_arrays

from mcep.algos.awac import AWACConfig, advantage_weights, make_awac
from mcep.algos.base import Batch, Spec
from mcep.nets import (
    CriticEnsemble,
    TanhGaussianActor,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
)

SPEC = Spec(obs_dim=3, act_dim=2)
relu = lambda h: np.maximum(h, 0.0)  # noqa: E731


HIDDEN = (4, 4)


def dist(params, obs):
    return TanhGaussianActor(SPEC.act_dim, HIDDEN).apply(params, obs)


def min_q(critic, obs, act):
    return CriticEnsemble(HIDDEN).apply(critic, obs, act).min(axis=0)


def tiny_batch(seed=0, n=6):
    obs, act, rew, nxt, done = synthetic_arrays(n, SPEC.obs_dim, SPEC.act_dim, seed)
    done[0] = 1.0
    return Batch(*(jnp.asarray(x) for x in (obs, act, rew, nxt, done)))


def actor_np(params, obs):
    p = params["params"]
    h = relu(mlp_forward(p["MLP_0"], obs))
    mean = h @ np.asarray(p["Dense_0"]["kernel"], np.float64) + np.asarray(p["Dense_0"]["bias"])
    log_std = h @ np.asarray(p["Dense_1"]["kernel"], np.float64) + np.asarray(p["Dense_1"]["bias"])
    return mean, np.clip(log_std, -20.0, 2.0)


def critic_np(params, i, obs, act):
    layers = jax.tree.map(lambda x: np.asarray(x)[i], params["params"]["VmapCritic_0"]["MLP_0"])
    return mlp_forward(layers, np.concatenate([obs, act], axis=1))[:, 0]


def log_prob_np(mean, log_std, a):
    """log N(atanh a; mu, sigma) - sum log(1 - a^2), straight from the change of variables."""
    u = np.arctanh(a)
    sigma = np.exp(log_std)
    normal = -0.5 * ((u - mean) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)
    return (normal - np.log(1 - a**2)).sum(-1)


def sample_np(mean, log_std, key):
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    return np.tanh(mean + np.exp(log_std) * eps)


@pytest.fixture(scope="module")
def algo_state():
    algo = make_awac(AWACConfig(hidden=HIDDEN, lambda_target=1.0))
    return algo, jax.jit(algo.init, static_argnums=1)(jax.random.PRNGKey(3), SPEC)


def test_tanh_gaussian_log_prob_matches_direct_formula():
    rng = np.random.default_rng(0)
    mean = rng.standard_normal((5, 3)).astype(np.float32)
    log_std = rng.uniform(-2, 1, (5, 3)).astype(np.float32)
    a = rng.uniform(-0.99, 0.99, (5, 3)).astype(np.float32)
    got = tanh_gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(a))
    np.testing.assert_allclose(got, log_prob_np(mean, log_std, a), rtol=2e-4, atol=2e-4)
    # The sampler's stable log-det form agrees with the direct one at its own sample.
    act, lp = tanh_gaussian_sample(jnp.asarray(mean), jnp.asarray(log_std), jax.random.PRNGKey(1))
    np.testing.assert_allclose(
        lp, log_prob_np(mean, log_std, np.asarray(act)), rtol=1e-3, atol=1e-3
    )
    # Data actions at exactly +-1 stay finite.
    edge = tanh_gaussian_log_prob(jnp.zeros((1, 2)), jnp.zeros((1, 2)), jnp.array([[1.0, -1.0]]))
    assert np.isfinite(edge).all()


def test_advantage_weights_and_their_clip():
    adv = jnp.array([-1.0, 0.0, 2.0, 10.0, 1e6])
    w = advantage_weights(adv, 1.0, 1000.0)
    np.testing.assert_allclose(w, [np.exp(-1), 1.0, np.exp(2), 1000.0, 1000.0], rtol=1e-6)
    np.testing.assert_allclose(advantage_weights(adv, 2.0, 1000.0)[2], np.e, rtol=1e-6)
    # No gradient flows through the weights.
    assert float(jax.grad(lambda x: advantage_weights(x, 1.0, 1000.0).sum())(adv).sum()) == 0.0


@pytest.mark.parametrize("lmbda", [1.0, 1e-3])  # 1e-3: every weight is 0 or clipped at 1000
def test_target_policy_loss_matches_hand_computation(algo_state, lmbda):
    algo, state = algo_state
    batch = tiny_batch()
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    key = jax.random.PRNGKey(7)
    mean, log_std = actor_np(state.actor, obs)
    a_tilde = sample_np(mean, log_std, key)
    q_data = np.minimum(*(critic_np(state.critic, i, obs, act) for i in range(2)))
    v = np.minimum(*(critic_np(state.critic, i, obs, a_tilde) for i in range(2)))
    w = np.minimum(np.exp((q_data - v) / lmbda), 1000.0)
    expected = -(w * log_prob_np(mean, log_std, act)).mean()
    loss, info = algo.policy_loss(state.actor, state, batch, key, lmbda)
    assert float(loss) == pytest.approx(expected, rel=1e-4)
    assert float(info["weight_mean"]) == pytest.approx(w.mean(), rel=1e-4)
    # the head's scale, logged: medians over the batch's states and dimensions
    assert float(info["head_mean_abs"]) == pytest.approx(np.median(np.abs(mean)), rel=1e-5)
    assert float(info["head_std"]) == pytest.approx(np.median(np.exp(log_std)), rel=1e-5)
    if lmbda < 1:
        assert (w == 1000.0).any()


def test_target_policy_gradient_is_weighted_log_likelihood(algo_state):
    algo, state = algo_state
    batch = tiny_batch(1)
    key = jax.random.PRNGKey(2)

    def fixed_weights_loss(actor):
        mean, log_std = dist(actor, batch.observations)
        a_tilde, _ = tanh_gaussian_sample(*dist(state.actor, batch.observations), key)
        q = min_q(state.critic, batch.observations, batch.actions)
        v = min_q(state.critic, batch.observations, a_tilde)
        w = jax.lax.stop_gradient(jnp.minimum(jnp.exp(q - v), 1000.0))
        return -(w * tanh_gaussian_log_prob(mean, log_std, batch.actions)).mean()

    g_algo = jax.grad(lambda a: algo.policy_loss(a, state, batch, key, 1.0)[0])(state.actor)
    g_ref = jax.grad(fixed_weights_loss)(state.actor)
    for a, b in zip(jax.tree.leaves(g_algo), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("q_clip", [10000.0, -50.0])  # -50: every Qbar clipped
def test_evaluation_policy_loss_matches_hand_computation(q_clip):
    algo = make_awac(AWACConfig(hidden=HIDDEN, eval_q_clip=q_clip))
    state = algo.init(jax.random.PRNGKey(3), SPEC)
    batch = tiny_batch(2)
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    key = jax.random.PRNGKey(5)
    mean, log_std = actor_np(state.actor, obs)
    a_hat = sample_np(mean, log_std, key)
    q_bar = np.mean([critic_np(state.critic, i, obs, a_hat) for i in range(2)], axis=0)
    expected = (-np.minimum(q_bar, q_clip) - 0.6 * log_prob_np(mean, log_std, act)).mean()
    loss, _ = algo.eval_policy_loss(state.actor, state, batch, key, 0.6)
    assert float(loss) == pytest.approx(expected, rel=1e-4)

    # a^ is reparameterised: the Q term alone has a gradient, unless Qbar is clipped.
    g_q = jax.grad(lambda a: algo.eval_policy_loss(a, state, batch, key, 0.0)[0])(state.actor)
    g_norm = sum(float(jnp.abs(g).sum()) for g in jax.tree.leaves(g_q))
    assert (g_norm > 0) == (q_clip > 0)


def test_critic_loss_and_target_update_match_hand_computation(algo_state):
    algo, state = algo_state
    batch = tiny_batch(3)
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    nxt = np.asarray(batch.next_observations)
    key = jax.random.PRNGKey(0)
    k_critic, _ = jax.random.split(key)
    mean, log_std = actor_np(state.actor, nxt)  # the current target policy, no target actor
    next_a = sample_np(mean, log_std, k_critic)
    next_q = np.minimum(*(critic_np(state.critic_target, i, nxt, next_a) for i in range(2)))
    y = np.asarray(batch.rewards) + 0.99 * (1 - np.asarray(batch.dones)) * next_q
    q = np.stack([critic_np(state.critic, i, obs, act) for i in range(2)])
    s1, metrics = jax.jit(algo.update)(state, batch, key, jnp.int32(0))
    assert float(metrics["critic_loss"]) == pytest.approx(((q - y) ** 2).mean(), rel=1e-4)
    assert float(metrics["q_mean"]) == pytest.approx(q[0].mean(), rel=1e-4, abs=1e-6)
    assert float(metrics["actor_loss"]) != 0.0  # a policy step every update
    assert bool(algo.policy_update_due(jnp.int32(1)))
    for t, t0, o in zip(
        jax.tree.leaves(s1.critic_target),
        jax.tree.leaves(state.critic_target),
        jax.tree.leaves(s1.critic),
        strict=True,
    ):
        np.testing.assert_allclose(t, 0.995 * np.asarray(t0) + 0.005 * np.asarray(o), atol=1e-7)


def test_deployed_action_is_tanh_of_the_mean_and_in_bounds(algo_state):
    algo, state = algo_state
    obs = jnp.asarray(np.random.default_rng(0).standard_normal((8, 3)) * 100, jnp.float32)
    a = np.asarray(algo.act(state.actor, obs, jax.random.PRNGKey(0)))
    np.testing.assert_allclose(a, np.tanh(actor_np(state.actor, np.asarray(obs))[0]), atol=1e-5)
    assert a.shape == (8, 2) and np.abs(a).max() <= 1.0
    sampled, _ = tanh_gaussian_sample(*dist(state.actor, obs), jax.random.PRNGKey(1))
    assert np.abs(np.asarray(sampled)).max() <= 1.0


def test_evaluation_policies_start_from_the_target_policy():
    from mcep.mcep import with_mcep

    agent = with_mcep(make_awac(AWACConfig(hidden=HIDDEN)), (0.3, 0.6))
    st = agent.init(jax.random.PRNGKey(0), SPEC)
    for t, e in zip(jax.tree.leaves(st.base.actor), jax.tree.leaves(st.eval_actors), strict=True):
        np.testing.assert_array_equal(e[0], t)
        np.testing.assert_array_equal(e[1], t)


def test_cli_flags_take_several_strengths():
    from mcep.config import from_json, parse_train, to_json
    from mcep.registry import build_agent, default_config

    argv = ["--dataset", "d.hdf5", "--lambda-eval", "0.3", "0.6", "--actor-lr", "1e-4"]
    cfg = parse_train("awac-mcep", argv)
    assert cfg.params.lambda_eval == (0.3, 0.6) and cfg.params.actor_lr == 1e-4
    agent = build_agent(cfg.algo, cfg.params)
    assert [(s.role, s.strength) for s in agent.slots] == [
        ("target", 1.0),
        ("evaluation", 0.3),
        ("evaluation", 0.6),
    ]
    assert build_agent("awac-mcep", default_config("awac-mcep")).eval_strengths == (0.6,)
    assert from_json(json.loads(json.dumps(to_json(cfg)))) == cfg


# ----------------------------------------------------------------------------------------------
# a short run through the real loop


def checkpoint_arrays(run_dir) -> dict[str, np.ndarray]:
    from mcep import checkpoint as ckpt

    _, path = ckpt.list_checkpoints(run_dir / "checkpoints")[-1]
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.slow
def test_awac_mcep_trains_and_evaluates(hopper_random, tmp_path, capsys):
    from helpers import assert_recorded, train_config

    from mcep.cli import main
    from mcep.train import train

    common = dict(
        steps=60,
        eval_every=30,
        log_every=30,
        eval_episodes=2,
        batch_size=32,
        seeds=[0, 1],
        progress=False,
        hidden=[32, 32],  # the shapes test_train gives TD3BC
    )
    cfg = train_config(
        "awac-mcep", hopper_random, out=str(tmp_path / "mcep"), lambda_eval=[0.3, 0.6], **common
    )
    mcep = train(cfg)
    assert_recorded(mcep, cfg)

    b = checkpoint_arrays(mcep)
    evals = [k for k in b if ".eval_actors" in k and "Dense" in k]
    assert evals and not np.array_equal(b[evals[0]][:, 0], b[evals[0]][:, 1])

    rows = [json.loads(line) for line in (mcep / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if "policy" not in r]
    assert {r["step"] for r in train_rows} == {30, 60}
    assert all(np.isfinite(r["critic_loss"]) and len(r["eval_actor_loss"]) == 2 for r in train_rows)
    evals_at_end = {
        (r["seed"], r["policy"], r["strength"])
        for r in rows
        if r.get("step") == 60 and "policy" in r
    }
    assert evals_at_end == {
        (s, p, x)
        for s in (0, 1)
        for p, x in (("target", 1.0), ("evaluation", 0.3), ("evaluation", 0.6))
    }
    assert all(r["strength_name"] == "lambda" for r in rows if "policy" in r)

    # mcep evaluate at training's own start seeds reproduces its last evaluation.
    capsys.readouterr()
    assert main(["evaluate", str(mcep), "--episodes", "2", "--env-seed", "10000", "--json"]) == 0
    got = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    last = {
        (r["seed"], r["strength"]): r["return_mean"]
        for r in rows
        if r["step"] == 60 and "policy" in r
    }
    assert {(g["seed"], g["strength"]): g["return_mean"] for g in got} == pytest.approx(last)
