"""Inference-time action selection: candidates, argmax / softmax against hand computations,
the critic each algorithm scores with, policy improvement on a toy critic, `mcep evaluate`."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import bind, mlp_forward, synthetic_arrays

from mcep.algos.awac import AWACConfig, make_awac
from mcep.algos.base import Spec
from mcep.algos.dql import DQLConfig, make_dql
from mcep.algos.td3bc import TD3BCConfig, make_td3bc
from mcep.nets import TanhGaussianActor
from mcep.selection import (
    SelectionConfig,
    candidate_actions,
    candidate_mode,
    check_selection,
    choose,
    select_actions,
)

SPEC = Spec(obs_dim=3, act_dim=2)
TD3BC = make_td3bc(TD3BCConfig(hidden=(8,)))


def stub(best=lambda obs, c: jnp.broadcast_to(c, (obs.shape[0], c.shape[-1]))):
    """A deterministic 'policy' whose parameters are its action, and a 'critic' whose
    parameters c place the best action: Q(s, a) = -||a - best(s, c)||^2."""
    return dataclasses.replace(
        TD3BC,
        act=lambda p, obs, key=None: jnp.broadcast_to(p, (obs.shape[0], p.shape[-1])),
        q_value=lambda c, obs, a: -jnp.sum((a - best(obs, c)) ** 2, axis=-1),
    )


def observations(n=4, seed=0):
    return jnp.asarray(synthetic_arrays(n, SPEC.obs_dim, SPEC.act_dim, seed)[0])


def test_argmax_picks_the_highest_q_candidate():
    algo, c = stub(), np.array([0.5, -0.7], np.float32)
    params, obs, key = jnp.array([0.1, -0.2]), observations(), jax.random.PRNGKey(0)
    cfg = SelectionConfig("argmax", num_candidates=16, noise_std=0.3, candidates="noise")
    a = np.asarray(select_actions(algo, params, jnp.asarray(c), obs, key, cfg))
    k_cand, _ = jax.random.split(key)
    cands = np.asarray(candidate_actions(algo, params, obs, k_cand, cfg), np.float64)
    q = -((cands - c) ** 2).sum(-1)  # by hand
    best = q.argmax(1)
    assert len(set(best.tolist())) > 1  # not trivially the same slot everywhere
    np.testing.assert_array_equal(a, cands[np.arange(4), best].astype(np.float32))


def test_softmax_frequencies_and_its_temperature_limits():
    q = jnp.array([[0.0, 1.0, 2.0, 3.0]])
    keys = jax.random.split(jax.random.PRNGKey(1), 20_000)

    def freq(temperature):
        idx = jax.jit(jax.vmap(lambda k, t: choose(q, k, "softmax", t)[0], (0, None)))(
            keys, temperature
        )
        return np.bincount(np.asarray(idx), minlength=4) / len(keys)

    np.testing.assert_allclose(
        freq(1.0), np.exp([0, 1, 2, 3]) / np.exp([0, 1, 2, 3]).sum(), atol=0.012
    )
    np.testing.assert_allclose(
        freq(0.5), np.exp([0, 2, 4, 6]) / np.exp([0, 2, 4, 6]).sum(), atol=0.012
    )
    np.testing.assert_allclose(freq(1e6), 0.25, atol=0.012)  # close to uniform
    assert freq(1e-6).tolist() == [0.0, 0.0, 0.0, 1.0]  # argmax

    # Through select_actions: temperature -> 0 is argmax for every state.
    algo, c, obs = stub(), jnp.array([0.3, 0.2]), observations(8)
    cold = SelectionConfig("softmax", num_candidates=10, noise_std=0.3, temperature=1e-6)
    for seed in range(3):
        key = jax.random.PRNGKey(seed)
        got = select_actions(algo, jnp.zeros(2), c, obs, key, cold)
        want = select_actions(
            algo, jnp.zeros(2), c, obs, key, dataclasses.replace(cold, method="argmax")
        )
        np.testing.assert_array_equal(got, want)


def test_noise_candidates_are_clipped_and_have_the_asked_spread():
    algo, obs = stub(), observations(2)
    cfg = SelectionConfig("argmax", num_candidates=4000, noise_std=0.1, candidates="noise")
    cands = np.asarray(
        candidate_actions(algo, jnp.array([0.0, 0.97]), obs, jax.random.PRNGKey(2), cfg)
    )
    assert cands.shape == (2, 4000, 2)
    assert cands.min() >= -1.0 and cands.max() == 1.0
    free = cands[..., 0]  # around 0: never clipped at this std
    assert abs(free.mean()) < 0.006 and abs(free.std() - 0.1) < 0.004
    # around 0.97: P(noise > 0.03) = 1 - Phi(0.3) = 0.382 of the draws sit on the bound
    assert abs((cands[..., 1] == 1.0).mean() - 0.382) < 0.02
    assert not np.array_equal(cands[0], cands[1])  # each state draws its own noise
    # noise_std 0 gives N copies of the policy's action
    zero = candidate_actions(
        algo,
        jnp.array([0.2, -0.4]),
        obs,
        jax.random.PRNGKey(2),
        dataclasses.replace(cfg, num_candidates=3, noise_std=0.0),
    )
    np.testing.assert_array_equal(zero, np.broadcast_to(np.float32([0.2, -0.4]), (2, 3, 2)))


@pytest.fixture(scope="module")
def states():
    """name -> (algorithm, initial state) with online and target critics made to differ, so
    that a test sees which one is used."""
    algos = {
        "td3bc": TD3BC,
        "awac": make_awac(AWACConfig(hidden=(8,))),
        "dql": make_dql(DQLConfig(hidden=(8,), t_dim=4)),
    }
    out = {}
    for i, (name, algo) in enumerate(algos.items()):
        state = algo.init(jax.random.PRNGKey(5 + i), SPEC)
        target = jax.tree.map(lambda x: 1.5 * x + 0.1, state.critic)
        out[name] = (algo, state._replace(critic_target=target))
    return out


def test_sample_candidates_are_draws_of_the_stochastic_policy(states):
    awac, state = states["awac"]
    assert candidate_mode(awac, SelectionConfig("argmax")) == "sample"
    assert candidate_mode(TD3BC, SelectionConfig("argmax")) == "noise"
    with pytest.raises(ValueError, match="deterministic"):
        check_selection(TD3BC, SelectionConfig("argmax", candidates="sample"))
    obs, key = observations(3), jax.random.PRNGKey(4)
    cfg = SelectionConfig("argmax", num_candidates=5)
    params = awac.deploy_params(state, state.actor)
    cands = np.asarray(candidate_actions(awac, params, obs, key, cfg))
    # by hand: tanh(mean + std * z) at each state repeated N times, z one normal draw
    mean, log_std = TanhGaussianActor(2, (8,)).apply(state.actor, jnp.repeat(obs, 5, axis=0))
    z = np.asarray(jax.random.normal(key, (15, 2)), np.float64)
    want = np.tanh(np.asarray(mean, np.float64) + np.exp(np.asarray(log_std, np.float64)) * z)
    np.testing.assert_allclose(cands, want.reshape(3, 5, 2), atol=1e-5)
    assert (cands.std(axis=1) > 0).all()  # N distinct draws per state


def critic_np(params, obs, act, name, activation):
    outer = params["params"][name]
    layers = jax.tree.map(np.asarray, outer[next(iter(outer))])
    x = np.concatenate([obs, act], axis=1)
    qs = [
        mlp_forward(jax.tree.map(lambda v, i=i: v[i], layers), x, activation)[:, 0]
        for i in range(2)
    ]
    return np.minimum(*qs)


def mish(x):
    return x * np.tanh(np.logaddexp(0.0, x))


@pytest.mark.parametrize("name", ["td3bc", "awac", "dql"])
def test_q_value_is_the_min_over_the_ensemble_of_the_chosen_critic(states, name):
    relu = lambda h: np.maximum(h, 0.0)  # noqa: E731
    critic, module, act = {
        "td3bc": ("critic", "VmapCritic_0", relu),
        "awac": ("critic", "VmapCritic_0", relu),
        "dql": ("critic_target", "VmapMishCritic_0", mish),  # what DQL's own act uses
    }[name]
    algo, state = states[name]
    obs = observations(6)
    actions = jax.random.uniform(jax.random.PRNGKey(6), (6, 2), minval=-1, maxval=1)
    got = algo.q_value(algo.critic_params(state), obs, actions)
    want = critic_np(getattr(state, critic), np.asarray(obs), np.asarray(actions), module, act)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("method", ["argmax", "softmax"])
def test_selection_reproduces_dqls_own_deployment_and_none_is_act(states, method):
    cfg = DQLConfig(hidden=(8,), t_dim=4, eval_selection=method, eval_candidates=6)
    dql = bind(make_dql(cfg), SPEC)
    state = states["dql"][1]
    params, obs, key = dql.deploy_params(state, state.actor), observations(4), jax.random.PRNGKey(8)
    own = dql.act(params, obs, key)
    # --select none is exactly the policy's own act (here DQL's built-in selection) ...
    none = select_actions(dql, params, dql.critic_params(state), obs, key, SelectionConfig())
    np.testing.assert_array_equal(none, own)
    # ... and sample candidates scored with critic_params give the same pick as DQL's own.
    cfg = SelectionConfig(method, num_candidates=6, candidates="sample")
    ours = select_actions(dql, params, dql.critic_params(state), obs, key, cfg)
    np.testing.assert_allclose(ours, own, atol=1e-6)
    td3 = states["td3bc"][1]
    np.testing.assert_array_equal(
        select_actions(TD3BC, td3.actor, td3.critic, obs, key, SelectionConfig()),
        TD3BC.act(td3.actor, obs, key),
    )


def test_argmax_corrects_a_wrong_actor_toward_the_critics_best_action():
    # The critic knows the best action 0.8 tanh(s[:2]); the actor always outputs 0.
    algo = stub(best=lambda obs, c: c * jnp.tanh(obs[:, :2]))
    c, obs, key = jnp.float32(0.8), observations(256, seed=1), jax.random.PRNGKey(10)
    best = np.asarray(0.8 * jnp.tanh(obs[:, :2]))

    def report(cfg):
        a = np.asarray(select_actions(algo, jnp.zeros(2), c, obs, key, cfg))
        return np.abs(a - best).sum(-1).mean(), np.asarray(algo.q_value(c, obs, a)).mean()

    dist0, q0 = report(SelectionConfig())
    dist_arg, q_arg = report(SelectionConfig("argmax", num_candidates=50, noise_std=0.3))
    dist_soft, q_soft = report(
        SelectionConfig("softmax", num_candidates=50, noise_std=0.3, temperature=0.05)
    )
    assert dist0 == pytest.approx(np.abs(best).sum(-1).mean())  # no selection: still wrong
    assert dist_arg < 0.35 * dist0 and q_arg > 0.2 * q0  # q < 0: closer to 0 is better
    assert dist_arg < dist_soft < 0.8 * dist0 and q0 < q_soft < q_arg


# ----------------------------------------------------------------------------------------------
# mcep evaluate on a tiny run


def test_mcep_evaluate_select_flags(hopper_random, tmp_path, capsys):
    from helpers import train_config

    from mcep.cli import main
    from mcep.train import train

    cfg = train_config(
        "td3bc-mcep",
        hopper_random,
        env="Hopper-v5",
        steps=20,
        eval_every=20,
        log_every=20,
        eval_episodes=2,
        batch_size=16,
        alpha_eval=[10.0],
        hidden=[8],
        progress=False,
        out=str(tmp_path / "run"),
    )
    out = train(cfg)
    capsys.readouterr()
    trained = {
        r["policy"]: r["return_mean"]
        for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
        if "policy" in r
    }

    def evaluate(*flags):
        args = ["evaluate", str(out), "--episodes", "2", "--env-seed", "10000", *flags]
        code = main(args)
        captured = capsys.readouterr()
        assert code == 0, captured.err
        return captured.out

    plain = [json.loads(line) for line in evaluate("--json", "--select", "none").splitlines()]
    # The default evaluation is unchanged: the training loop's numbers, bitwise.
    assert {r["policy"]: r["return_mean"] for r in plain} == trained
    assert all(r["selection"] == {"method": "none"} for r in plain)

    flags = ["--select", "argmax", "--candidates", "8", "--noise-std", "0.1"]
    picked = [json.loads(line) for line in evaluate("--json", *flags).splitlines()]
    assert [r["policy"] for r in picked] == ["target", "evaluation"]
    for r in picked:
        assert r["selection"] == {
            "method": "argmax",
            "num_candidates": 8,
            "candidates": "noise",
            "noise_std": 0.1,
        }
        assert np.isfinite(r["return_mean"]) and r["episodes"] == 2
    assert [r["return_mean"] for r in picked] != [r["return_mean"] for r in plain]

    table = evaluate(*flags)
    assert "action selection: argmax of min-ensemble Q over 8 candidates" in table
    assert "N(0, 0.1^2) noise" in table and "target" in table

    code = main(["evaluate", str(out), "--select", "softmax", "--candidate-mode", "sample"])
    err = capsys.readouterr().err
    assert code == 2 and "deterministic" in err and err.count("\n") == 1
