"""BC, 10%-BC, IQL and EQL: losses against hand computations, the top-fraction filter, learning
on tiny tasks, determinism, and a short run through the real loop (the MCEP plug-in
identity: test_plugin_identity.py)."""

from __future__ import annotations

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import mlp_forward, synthetic_arrays

from mcep.algos.base import Batch, Spec
from mcep.algos.bc import BCConfig, make_bc
from mcep.algos.eql import EQLConfig, gumbel_rescale_loss, huber_loss, make_eql
from mcep.algos.iql import IQLConfig, awr_weights, expectile_loss, make_iql
from mcep.config import parse_train
from mcep.data import Dataset
from mcep.data.filters import episode_ends, top_fraction_episodes
from mcep.errors import UserError
from mcep.mcep import with_mcep
from mcep.registry import algorithm_names, build_agent, default_config, entry

relu = lambda h: np.maximum(h, 0.0)  # noqa: E731
SPEC = Spec(obs_dim=3, act_dim=2)
HIDDEN = (32, 32)  # one size everywhere: initialisers compile once per shape


# ----------------------------------------------------------------------------------------------
# the losses on tiny arrays


def test_expectile_loss_matches_hand_computation():
    diff = jnp.array([-2.0, -0.5, 0.0, 1.0, 3.0])
    got = expectile_loss(diff, 0.7)
    np.testing.assert_allclose(got, [0.3 * 4, 0.3 * 0.25, 0.0, 0.7 * 1, 0.7 * 9], rtol=1e-6)
    # tau = 0.5 is half the squared error.
    np.testing.assert_allclose(expectile_loss(diff, 0.5), 0.5 * np.asarray(diff) ** 2, rtol=1e-6)


def gumbel_np(diff, beta, max_clip):
    z = np.asarray(diff, np.float64) / beta
    if max_clip is not None:
        z = np.minimum(z, max_clip)
    m = max(z.max(), -1.0)
    return np.exp(-m) * (np.exp(z) - z - 1.0)


@pytest.mark.parametrize(
    "diff, max_clip",
    [
        ([-1.0, 0.5, 2.0, 4.0], 7.0),  # max z = 2: rescaled by exp(-2)
        ([-1.0, 0.5, 2.0, 30.0], 7.0),  # 30 / 2 = 15 clipped to 7
        ([-9.0, -6.0, -4.0], 7.0),  # max z = -2 < -1: m = -1
        ([-1.0, 0.5, 2.0, 30.0], None),
    ],
)
def test_gumbel_rescale_loss_matches_hand_computation(diff, max_clip):
    got = gumbel_rescale_loss(jnp.asarray(diff, jnp.float32), 2.0, max_clip)
    np.testing.assert_allclose(got, gumbel_np(diff, 2.0, max_clip), rtol=1e-5, atol=1e-7)


def test_gumbel_regression_minimiser_is_the_soft_maximum():
    # mean(exp(z) - z - 1), z = (Q - V) / beta, is minimal at V = beta log mean exp(Q / beta).
    q = jnp.array([-1.0, 0.0, 0.3, 1.2, 2.0])
    beta = 2.0
    v_star = beta * np.log(np.mean(np.exp(np.asarray(q, np.float64) / beta)))

    def loss(v):
        return gumbel_rescale_loss(q - v, beta, 7.0).mean()

    # The rescaling exp(-m) moves with V (without gradient), so compare gradients, not values:
    # zero at V*, pushing V up below it and down above it.
    grad = jax.grad(loss)
    assert abs(float(grad(jnp.float32(v_star)))) < 1e-5
    assert (
        float(grad(jnp.float32(v_star - 0.1)))
        < -1e-3
        < 1e-3
        < float(grad(jnp.float32(v_star + 0.1)))
    )
    # The soft maximum lies between the mean and the max of Q.
    assert float(q.mean()) < v_star < float(q.max())


def test_huber_loss_is_quadratic_inside_delta_and_linear_outside():
    x = jnp.array([-30.0, -5.0, 0.0, 19.0, 25.0])
    np.testing.assert_allclose(
        huber_loss(x, 20.0), [20 * (30 - 10), 12.5, 0.0, 0.5 * 19**2, 20 * (25 - 10)], rtol=1e-6
    )


def test_awr_weights_and_their_clip():
    adv = jnp.array([-1.0, 0.0, 0.5, 2.0, 100.0])
    w = awr_weights(adv, 3.0, 100.0)
    np.testing.assert_allclose(w, [np.exp(-3.0), 1.0, np.exp(1.5), 100.0, 100.0], rtol=1e-6)
    assert np.exp(3.0 * 2.0) > 100.0  # the fourth weight was clipped, not just large
    # A larger beta (a milder constraint) sharpens the weights.
    np.testing.assert_allclose(awr_weights(adv, 10.0, 100.0)[2], 100.0)
    assert float(jax.grad(lambda a: awr_weights(a, 3.0, 100.0).sum())(adv).sum()) == 0.0


# ----------------------------------------------------------------------------------------------
# one IQL / EQL update against a numpy forward of the networks


def tiny_batch(seed=0, n=6):
    obs, act, rew, nxt, done = synthetic_arrays(n, SPEC.obs_dim, SPEC.act_dim, seed)
    done[0] = 1.0
    return Batch(*(jnp.asarray(x) for x in (obs, act, rew, nxt, done)))


def critic_np(params, i, obs, act):
    layers = jax.tree.map(lambda x: np.asarray(x)[i], params["params"]["VmapCritic_0"]["MLP_0"])
    return mlp_forward(layers, np.concatenate([obs, act], axis=1))[:, 0]


def value_np(params, obs, layer_norm):
    p = params["params"]
    h = np.asarray(obs, np.float64)
    for i in range(len(HIDDEN)):
        h = h @ np.asarray(p[f"Dense_{i}"]["kernel"], np.float64) + np.asarray(
            p[f"Dense_{i}"]["bias"]
        )
        if layer_norm:
            ln = p[f"LayerNorm_{i}"]
            mu, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
            h = (h - mu) / np.sqrt(var + 1e-6) * np.asarray(ln["scale"]) + np.asarray(ln["bias"])
        h = relu(h)
    out = p[f"Dense_{len(HIDDEN)}"]
    return (h @ np.asarray(out["kernel"], np.float64) + np.asarray(out["bias"]))[:, 0]


def actor_np(params, obs):
    p = params["params"]
    h = relu(mlp_forward(p["MLP_0"], obs))
    mean = np.tanh(
        h @ np.asarray(p["Dense_0"]["kernel"], np.float64) + np.asarray(p["Dense_0"]["bias"])
    )
    return mean, np.clip(np.asarray(p["log_std"], np.float64), -5.0, 2.0)


def gaussian_log_prob_np(mean, log_std, a):
    z = (a - mean) / np.exp(log_std)
    return (-0.5 * z**2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)


@pytest.mark.parametrize("which", ["iql", "eql"])
def test_one_update_matches_hand_computation(which):
    if which == "iql":
        algo = make_iql(IQLConfig(hidden=HIDDEN, beta_target=3.0, decay_steps=10))
        v_obj = lambda d: np.where(d > 0, 0.7, 0.3) * d**2  # noqa: E731
        td_obj = lambda x: x**2  # noqa: E731
        layer_norm = False
    else:
        algo = make_eql(EQLConfig(hidden=HIDDEN, huber_delta=0.5, beta_target=3.0, decay_steps=10))
        v_obj = lambda d: gumbel_np(d, 2.0, 7.0)  # noqa: E731
        td_obj = lambda x: np.where(abs(x) <= 0.5, 0.5 * x**2, 0.5 * (abs(x) - 0.25))  # noqa: E731
        layer_norm = True
    state = algo.init(jax.random.PRNGKey(3), SPEC)
    batch = tiny_batch()
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    nxt, rew, done = (np.asarray(x) for x in (batch.next_observations, batch.rewards, batch.dones))
    # Make the two critics and their target differ, so that "min" and "target" matter.
    state = state._replace(
        critic_target=jax.tree.map(lambda x: x * 1.3, state.critic_target),
        value=jax.tree.map(lambda x: x + 0.1, state.value),
    )
    s1, m = jax.jit(algo.update)(state, batch, jax.random.PRNGKey(0), jnp.int32(0))

    # V: regressed onto min_i Q_target,i(s, a) with the loss at the current V.
    q_t = np.minimum(*(critic_np(state.critic_target, i, obs, act) for i in range(2)))
    v = value_np(state.value, obs, layer_norm)
    assert float(m["value_loss"]) == pytest.approx(v_obj(q_t - v).mean(), rel=1e-4)
    # Q: regressed onto r + gamma (1 - d) V'(s') with the V of this very update.
    y = rew + 0.99 * (1 - done) * value_np(s1.value, nxt, layer_norm)
    q = np.stack([critic_np(state.critic, i, obs, act) for i in range(2)])
    assert float(m["critic_loss"]) == pytest.approx(td_obj(q - y).mean(axis=1).sum(), rel=1e-4)
    # Target critic: one Polyak step towards the updated critic.
    for t, t0, o in zip(
        jax.tree.leaves(s1.critic_target),
        jax.tree.leaves(state.critic_target),
        jax.tree.leaves(s1.critic),
        strict=True,
    ):
        np.testing.assert_allclose(t, 0.995 * np.asarray(t0) + 0.005 * np.asarray(o), atol=1e-6)
    # Policy: AWR with the updated V and the soft-updated target critic.
    q_t1 = np.minimum(*(critic_np(s1.critic_target, i, obs, act) for i in range(2)))
    w = np.minimum(np.exp(3.0 * (q_t1 - value_np(s1.value, obs, layer_norm))), 100.0)
    mean, log_std = actor_np(state.actor, obs)
    expected = -(w * gaussian_log_prob_np(mean, log_std, act)).mean()
    assert float(m["actor_loss"]) == pytest.approx(expected, rel=1e-4)
    # Deployment: the tanh'd mean; policy_loss at another beta reweights the same Q and V.
    np.testing.assert_allclose(
        algo.act(s1.actor, batch.observations), actor_np(s1.actor, obs)[0], atol=1e-5
    )
    loss10, _ = algo.policy_loss(state.actor, s1, batch, None, 10.0)
    w10 = np.minimum(np.exp(10.0 * (q_t1 - value_np(s1.value, obs, layer_norm))), 100.0)
    assert float(loss10) == pytest.approx(
        -(w10 * gaussian_log_prob_np(mean, log_std, act)).mean(), rel=1e-4
    )
    q_sel = algo.q_value(algo.critic_params(s1), batch.observations, batch.actions)
    np.testing.assert_allclose(q_sel, q_t1, rtol=1e-5, atol=1e-6)


def test_actor_lr_follows_the_cosine_decay():
    # Two Adam steps on the same gradient: the second is cos-scaled by (1 + cos(pi / 4)) / 2.
    from mcep.algos.iql import actor_optimizer

    params = {"w": jnp.zeros(())}
    grads = {"w": jnp.ones(())}
    opt = actor_optimizer(1.0, 4)
    state = opt.init(params)
    first, state = opt.update(grads, state, params)
    second, _ = opt.update(grads, state, params)
    assert float(first["w"]) == pytest.approx(-1.0, rel=1e-4)  # Adam's first step is -lr
    assert float(second["w"]) == pytest.approx(-(1 + np.cos(np.pi / 4)) / 2, rel=1e-4)
    from mcep.algos.base import RunFacts
    from mcep.algos.iql import resolve_decay_steps

    # The decay spans the run (--steps) unless given, resolved into the config; off means a
    # constant lr.
    facts = RunFacts("d.hdf5", steps=123, act_dim=3)
    assert IQLConfig().resolved(facts).decay_steps == 123
    assert IQLConfig(decay_steps=50).resolved(facts).decay_steps == 50
    assert resolve_decay_steps(True, 50) == 50
    assert resolve_decay_steps(False, 50) is None


# ----------------------------------------------------------------------------------------------
# the 10% filter


def hand_made_dataset() -> Dataset:
    """Five episodes: lengths 2, 3, 1, 2, 2 and returns 3, 6, 5, -1, 6.

    Episode 0 ends at a terminal; episode 1 ends at a time limit whose row was dropped (no done
    flag, but the next row starts elsewhere); episode 2 is one terminal step; episode 3 ends
    at a terminal; episode 4 runs to the end of the data without one.
    """
    rewards = np.array([1, 2, 1, 2, 3, 5, -1, 0, 3, 3], np.float32)
    dones = np.array([0, 1, 0, 0, 0, 1, 0, 1, 0, 0], np.float32)
    starts = [0, 2, 5, 6, 8]
    obs = np.zeros((10, 2), np.float32)
    nxt = np.zeros((10, 2), np.float32)
    for e, (a, b) in enumerate(zip(starts, [*starts[1:], 10], strict=True)):
        steps = np.arange(b - a + 1, dtype=np.float32)
        chain = np.stack([np.full_like(steps, 10.0 * e), steps], axis=1)
        obs[a:b], nxt[a:b] = chain[:-1], chain[1:]
    return Dataset(
        observations=obs,
        actions=np.arange(10, dtype=np.float32)[:, None] / 10,
        rewards=rewards,
        next_observations=nxt,
        dones=dones,
        episode_returns=np.array([3, 7, 5, -1, 6], np.float64),
        env_id="Toy-v0",
    )


def test_episode_boundaries_from_terminals_and_breaks():
    ds = hand_made_dataset()
    assert np.flatnonzero(episode_ends(ds)).tolist() == [1, 4, 5, 7, 9]


@pytest.mark.parametrize(
    "fraction, rows, returns",
    [
        (0.2, [2, 3, 4], [6]),  # 1 of 5; episodes 1 and 4 tie at 6: the earlier one wins
        (0.4, [2, 3, 4, 8, 9], [6, 6]),
        (0.6, [2, 3, 4, 5, 8, 9], [6, 5, 6]),
        (0.1, [2, 3, 4], [6]),  # floor(0.5) = 0, but at least one episode
        (1.0, list(range(10)), [3, 6, 5, -1, 6]),
    ],
)
def test_top_fraction_keeps_exactly_the_best_episodes(fraction, rows, returns):
    ds = hand_made_dataset()
    top = top_fraction_episodes(ds, fraction)
    np.testing.assert_array_equal(top.actions[:, 0], np.asarray(rows, np.float32) / 10)
    np.testing.assert_array_equal(top.rewards, ds.rewards[rows])
    np.testing.assert_array_equal(top.observations, ds.observations[rows])
    np.testing.assert_array_equal(top.next_observations, ds.next_observations[rows])
    np.testing.assert_array_equal(top.dones, ds.dones[rows])
    # Transition returns: episode 1 lost its dropped row's reward (7 in the source, 6 here).
    np.testing.assert_array_equal(top.episode_returns, returns)
    assert top.env_id == "Toy-v0" and top.metadata["top_fraction"] == fraction


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5])
def test_top_fraction_rejects_bad_fractions(fraction):
    with pytest.raises(UserError, match="must be in"):
        top_fraction_episodes(hand_made_dataset(), fraction)


# ----------------------------------------------------------------------------------------------
# the registry


def test_registry_names_and_bc_refuses_mcep():
    names = algorithm_names()
    assert {"bc", "bc-10", "iql", "iql-mcep", "eql", "eql-mcep"} <= set(names)
    assert "bc-mcep" not in names and "bc-10-mcep" not in names
    for name in ("bc-mcep", "bc-10-mcep"):
        with pytest.raises(UserError, match="no MCEP variant") as err:
            entry(name)
        assert "\n" not in str(err.value)
    bc = build_agent("bc", default_config("bc")).base
    assert not bc.supports_mcep and bc.q_value is None and bc.critic_params is None
    assert bc.uses_state_normalization and not bc.scales_rewards


def test_strength_flags_and_defaults():
    argv = ["--dataset", "d.hdf5", "--beta-target", "2", "--beta-eval", "5", "20"]
    cfg = parse_train("eql-mcep", argv)
    agent = build_agent(cfg.algo, cfg.params)
    assert [(s.role, s.strength) for s in agent.slots] == [
        ("target", 2.0),
        ("evaluation", 5.0),
        ("evaluation", 20.0),
    ]
    iql = build_agent("iql-mcep", default_config("iql-mcep"))
    assert iql.base.strength_name == "beta" and iql.base.scales_rewards
    assert [s.strength for s in iql.slots] == [3.0, 10.0]


@pytest.mark.parametrize("algo", ["iql", "iql-mcep"])
def test_iql_state_normalisation_is_off_by_default_and_reaches_the_data(algo):
    from mcep.engine import prepare_data

    ds = hand_made_dataset()
    for argv, on in ([], False), (["--normalize-states"], True):
        cfg = parse_train(algo, ["--dataset", "d.hdf5", *argv])
        base = build_agent(cfg.algo, cfg.params).base
        assert base.uses_state_normalization is on
        prepared = prepare_data(ds, base.uses_state_normalization, False, None)
        obs = prepared.arrays[0]
        if on:  # standardised with the dataset's mean and std + 1e-3
            std = ds.observations.std(axis=0) + 1e-3
            want = (ds.observations - ds.observations.mean(axis=0)) / std
            np.testing.assert_allclose(obs, want, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(obs, ds.observations.astype(np.float32))


# ----------------------------------------------------------------------------------------------
# learning on tiny tasks, and determinism

N, STEPS = 512, 400
BEST = np.array([0.5, -0.4], np.float32)  # the bandit's best action


def scan_fn(agent, steps=STEPS, batch_size=64):
    """jit(f)(state, data) -> (state, per-step metrics): ``steps`` updates on sampled batches."""

    def run(state, data):
        def body(state, step):
            k_sample, k_update = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(9), step))
            idx = jax.random.randint(k_sample, (batch_size,), 0, data[0].shape[0])
            return agent.update(state, Batch(*(x[idx] for x in data)), k_update, step)

        return jax.lax.scan(body, state, jnp.arange(steps, dtype=jnp.int32))

    return jax.jit(run)


def bandit_data():
    """One-step task: r = -|a - BEST|^2, data actions uniform on [-1, 1]^2, all terminal."""
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((N, SPEC.obs_dim)).astype(np.float32)
    act = rng.uniform(-1, 1, (N, SPEC.act_dim)).astype(np.float32)
    rew = -((act - BEST) ** 2).sum(axis=1)
    nxt = rng.standard_normal((N, SPEC.obs_dim)).astype(np.float32)
    return tuple(jnp.asarray(x) for x in (obs, act, rew, nxt, np.ones(N, np.float32)))


LR = 1e-3
IQL_TINY = IQLConfig(hidden=HIDDEN, actor_lr=LR, critic_lr=LR, value_lr=LR)


@pytest.fixture(scope="module")
def bandit_runs():
    """(data, {name: (agent, compiled run, final state, per-step metrics)})."""
    data = bandit_data()
    out = {}
    base = make_iql(replace(IQL_TINY, decay_steps=STEPS))
    bc = make_bc(BCConfig(hidden=HIDDEN, actor_lr=LR))
    for name, agent in [
        ("iql", with_mcep(base)),
        ("iql-mcep", with_mcep(base, (3.0, 10.0))),
        ("bc", with_mcep(bc)),
    ]:
        fn = scan_fn(agent)
        out[name] = (agent, fn, *fn(agent.init(jax.random.PRNGKey(0), SPEC), data))
    return data, out


def mean_action(algo, actor, n=200):
    obs = jnp.asarray(np.random.default_rng(1).standard_normal((n, SPEC.obs_dim)), jnp.float32)
    return np.asarray(algo.act(actor, obs)).mean(axis=0)


def test_iql_moves_towards_the_best_data_action_and_bc_does_not(bandit_runs):
    data, runs = bandit_runs
    algo, _, iql, _ = runs["iql"]
    bc_agent, _, bc, _ = runs["bc"]
    a_iql = mean_action(algo.base, iql.base.actor)
    a_bc = mean_action(bc_agent.base, bc.base.actor)
    # BC imitates the uniform data (mean action ~0); IQL's AWR moves towards BEST.
    gap_iql, gap_bc = np.linalg.norm(a_iql - BEST), np.linalg.norm(a_bc - BEST)
    assert np.abs(a_bc).max() < 0.1
    assert gap_iql < 0.2 and gap_iql < gap_bc - 0.4
    # The critic has learned the reward: its values on the data follow r closely.
    obs, act, rew = (np.asarray(x) for x in data[:3])
    q = np.asarray(algo.base.q_value(algo.base.critic_params(iql.base), obs, act))
    assert np.corrcoef(q, rew)[0, 1] > 0.9


def test_milder_beta_evaluation_policy_is_greedier(bandit_runs):
    _, runs = bandit_runs
    agent, _, state, _ = runs["iql-mcep"]
    target = mean_action(agent.base, state.base.actor)
    evals = [
        mean_action(agent.base, jax.tree.map(lambda x, i=i: x[i], state.eval_actors))
        for i in range(2)
    ]
    gaps = [np.linalg.norm(a - BEST) for a in (target, *evals)]
    # beta 3 (the target's own, from another init) lands where the target policy does; beta 10
    # (milder) goes further towards the best action.
    assert abs(gaps[1] - gaps[0]) < 0.05
    assert gaps[2] < gaps[0] - 0.03


def test_same_seed_same_result(bandit_runs):
    data, runs = bandit_runs
    agent, fn, plain, _ = runs["iql"]
    # A second run of the same program is identical.
    again, _ = fn(agent.init(jax.random.PRNGKey(0), SPEC), data)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)


def test_bc_fits_a_deterministic_expert(bandit_runs):
    _, runs = bandit_runs
    agent, fn, _, _ = runs["bc"]
    rng = np.random.default_rng(2)
    obs = rng.standard_normal((N, SPEC.obs_dim)).astype(np.float32)
    act = 0.8 * np.tanh(obs[:, :2] - 0.5 * obs[:, 1:]).astype(np.float32)
    zeros = np.zeros(N, np.float32)
    data = tuple(jnp.asarray(x) for x in (obs, act, zeros, obs, zeros))
    state = agent.init(jax.random.PRNGKey(1), SPEC)
    mse0 = float(np.mean((np.asarray(agent.base.act(state.base.actor, data[0])) - act) ** 2))
    state, metrics = fn(state, data)  # the bandit's compiled program, new data
    mse = float(np.mean((np.asarray(agent.base.act(state.base.actor, data[0])) - act) ** 2))
    assert mse < 2e-3 and mse < mse0 / 50
    assert float(metrics["actor_loss"][-20:].mean()) < 3e-3


# ----------------------------------------------------------------------------------------------
# the real loop


@pytest.mark.slow
def test_train_iql_end_to_end(hopper_random, tmp_path, capsys):
    from mcep.cli import main

    out = tmp_path / "iql"
    args = [
        "train",
        "iql",
        "--dataset",
        str(hopper_random),
        "--steps",
        "60",
        "--eval-every",
        "30",
        "--log-every",
        "30",
        "--eval-episodes",
        "2",
        "--batch-size",
        "32",
        "--hidden",
        "32",
        "32",
        "--no-progress",
        "--out",
        str(out),
    ]
    assert main(args) == 0, capsys.readouterr().err
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if "policy" not in r]
    assert [r["step"] for r in train_rows] == [30, 60]
    for r in train_rows:
        for k in ("critic_loss", "value_loss", "actor_loss", "q_mean", "v_mean"):
            assert np.isfinite(r[k]), (k, r)
    evals = [r for r in rows if "policy" in r]
    assert [(r["step"], r["policy"], r["strength"]) for r in evals] == [
        (30, "target", 3.0),
        (60, "target", 3.0),
    ]
    assert all(r["strength_name"] == "beta" and np.isfinite(r["return_mean"]) for r in evals)
    # Hopper rewards are scaled as the official IQL code does: 1000 / (max - min return).
    from mcep.data import load_dataset

    ret = load_dataset(str(hopper_random)).episode_returns
    facts = json.loads((out / "run.json").read_text())
    assert facts["reward_scale"] == pytest.approx(1000.0 / (ret.max() - ret.min()))
    assert json.loads((out / "config.json").read_text())["expectile"] == 0.7


def test_bc10_trains_on_its_top_episodes_only(hopper_random):
    from helpers import train_config

    from mcep.data import load_dataset
    from mcep.policy_eval import q_probe_rows
    from mcep.train import Run

    full = load_dataset(str(hopper_random))
    run = Run(train_config("bc-10", hopper_random, top_fraction=0.2))
    kept = run.dataset
    n_before = len(episode_ends(full).nonzero()[0])
    assert kept.num_episodes == max(1, int(0.2 * n_before))
    assert run.facts()["dataset"]["episodes_before_filter"] == n_before
    # Every kept episode returns at least as much as any dropped one.
    all_returns = top_fraction_episodes(full, 1.0).episode_returns
    assert kept.episode_returns.min() >= np.sort(all_returns)[::-1][kept.num_episodes]
    # The state statistics are the kept subset's own.
    np.testing.assert_allclose(run.prepared.obs_mean, kept.observations.mean(0), rtol=1e-5)
    assert len(run.prepared.arrays[0]) == len(kept) < len(full)
    # On the device, the host copies go; the Q probe's rows and the dataset's facts stay.
    host, facts = run.prepared.arrays, run.facts()
    data = run.device_data()
    assert run.dataset is None and run.prepared.arrays == () and run.facts() == facts
    for a, b in zip(data, host, strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    idx = q_probe_rows(len(host[0]))
    np.testing.assert_array_equal(run.probe_data[0], host[0][idx])
    np.testing.assert_array_equal(run.probe_data[1], host[1][idx])
    with pytest.raises(UserError, match="--top-fraction"):
        train_config("bc-10", hopper_random, top_fraction=0.0)
