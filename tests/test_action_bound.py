"""The action bound: every policy acts in [-b, b], b the environment's (Humanoid-v5: 0.4), and
the algorithms' action-space quantities (TD3's smoothing noise, tanh-Gaussian densities, CQL's
uniform proposals) are in the environment's units. At b = 1 nothing changes (tests/test_golden.py).
"""

from __future__ import annotations

import dataclasses
import json
import math
from types import SimpleNamespace

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import synthetic_arrays

from mcep.algos.base import Batch, Spec
from mcep.errors import UserError
from mcep.nets import tanh_gaussian_log_prob, tanh_gaussian_sample
from mcep.registry import build_agent, default_config

B = 0.4  # Humanoid-v5's bound


def test_bound_of_each_environment():
    from mcep.envs import action_bound, make_env

    for env_id, want in (("Hopper-v5", 1.0), ("Humanoid-v5", 0.4)):
        env = make_env(env_id)
        assert action_bound(env, env_id) == want
        # float32 of the recorded bound is the environment's bound exactly
        assert np.float32(want) == env.action_space.high[0]
        env.close()
    f32 = np.float32
    lopsided = SimpleNamespace(action_space=gym.spaces.Box(f32([-1, 0]), f32([1, 1])))
    with pytest.raises(UserError, match=r"Odd-v0: .*\[-b, b\].*--max-action"):
        action_bound(lopsided, "Odd-v0")
    uneven = SimpleNamespace(action_space=gym.spaces.Box(f32([-1, -2]), f32([1, 2])))
    with pytest.raises(UserError, match="--max-action"):
        action_bound(uneven, "Odd-v0")


def test_tanh_gaussian_density_in_the_bound_units():
    """a = b tanh(u), u ~ N(mean, std): the density integrates to 1 over (-b, b), a sample's
    log-probability is log_prob of that sample, and b = 1 is the unscaled function bitwise."""
    mean, log_std = jnp.array([[0.3]]), jnp.array([[-0.2]])
    a = jnp.linspace(-B, B, 200_001)[1:-1, None]
    dens = np.exp(np.asarray(tanh_gaussian_log_prob(mean, log_std, a, eps=0.0, max_action=B)))
    assert np.trapezoid(dens, np.asarray(a[:, 0])) == pytest.approx(1.0, abs=1e-3)
    # by hand at one point: N(atanh(a/b)) / (b (1 - (a/b)^2))
    x = 0.25
    u = math.atanh(x / B)
    std = math.exp(-0.2)
    hand = math.exp(-0.5 * ((u - 0.3) / std) ** 2) / (std * math.sqrt(2 * math.pi))
    hand /= B * (1 - (x / B) ** 2)
    got = tanh_gaussian_log_prob(mean, log_std, jnp.array([[x]]), eps=0.0, max_action=B)
    assert float(got[0]) == pytest.approx(math.log(hand), rel=1e-5)

    key = jax.random.PRNGKey(0)
    m, s = jnp.zeros((64, 3)) + 0.1, jnp.full((64, 3), -0.5)
    act_b, logp_b = tanh_gaussian_sample(m, s, key, max_action=B)
    act_1, logp_1 = tanh_gaussian_sample(m, s, key)
    np.testing.assert_allclose(act_b, B * act_1, rtol=1e-6)
    np.testing.assert_allclose(logp_b, logp_1 - 3 * math.log(B), rtol=1e-5)
    np.testing.assert_allclose(
        tanh_gaussian_log_prob(m, s, act_b, max_action=B), logp_b, rtol=1e-3, atol=1e-3
    )
    assert np.array_equal(
        tanh_gaussian_log_prob(m, s, act_1, max_action=1.0), tanh_gaussian_log_prob(m, s, act_1)
    )


@pytest.mark.parametrize("mean", [0.3, 4.0, -6.0])
def test_acme_tails_hold_their_mass(mean):
    """Acme's tanh distribution (threshold 0.999): inside the threshold the density is the
    plain one; each tail scores its mass spread over its width, so the inside integral plus
    both tails' (width x density) is 1, whether the mean sits inside or far out in a tail."""
    from scipy.stats import norm

    thr, log_std = 0.999, -0.7
    m, s = jnp.array([[mean]]), jnp.array([[log_std]])
    a = jnp.linspace(-thr * B, thr * B, 400_001)[1:-1, None]
    plain = tanh_gaussian_log_prob(m, s, a, eps=0.0, max_action=B)
    acme = tanh_gaussian_log_prob(m, s, a, max_action=B, threshold=thr)
    np.testing.assert_allclose(acme, plain, rtol=2e-5, atol=2e-5)
    edges = tanh_gaussian_log_prob(m, s, jnp.array([[-B], [B]]), max_action=B, threshold=thr)
    width = (1 - thr) * B  # each tail's width in the environment's units
    std, u = math.exp(log_std), math.atanh(thr)
    hand = (norm.logcdf((-u - mean) / std), norm.logsf((u - mean) / std))  # log tail masses
    np.testing.assert_allclose(np.asarray(edges) + math.log(width), hand, rtol=1e-4, atol=1e-4)
    inside = np.trapezoid(np.exp(np.asarray(acme)), np.asarray(a[:, 0]))
    assert inside + float(np.exp(edges).sum()) * width == pytest.approx(1.0, abs=2e-3)
    # a dataset action at the bound stays finite where the plain density is astronomical
    z, floor = jnp.zeros((1, 1)), jnp.full((1, 1), -6.9)
    at_bound = tanh_gaussian_log_prob(z, floor, jnp.array([[B]]), max_action=B)
    assert float(at_bound[0]) < -1e6
    assert np.isfinite(edges).all() and float(edges.min()) > -1e6


FAMILIES = ("td3bc", "bc", "awac", "crr", "cql", "iql", "eql", "dql")


@pytest.mark.parametrize("algo", FAMILIES)
def test_every_family_acts_in_the_bound(algo):
    """Initialised for b, a policy's deployed action is b times the one it has for b = 1 (the
    same parameters: the bound is no parameter); sampled actions stay inside [-b, b]."""
    cfg = dataclasses.replace(default_config(algo), hidden=(8, 8))
    if algo == "dql":
        cfg = dataclasses.replace(cfg, eval_selection="sample")
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(256, 3)) * 3.0, jnp.float32)
    key = jax.random.PRNGKey(5)
    acts, states = {}, {}
    for b in (1.0, B):
        agent = build_agent(algo, cfg, warn_stricter=False)
        states[b] = state = agent.init(jax.random.PRNGKey(1), Spec(3, 2, b))
        deploy = agent.deploy_params(state)
        acts[b] = np.asarray(jax.vmap(agent.base.act, in_axes=(0, None, None))(deploy, obs, key))
        assert np.abs(acts[b]).max() <= b * (1 + 1e-6)
        if agent.base.sample is not None:
            drawn = np.asarray(agent.base.sample(jax.tree.map(lambda x: x[0], deploy), obs, key))
            assert np.abs(drawn).max() <= b * (1 + 1e-6)
            assert np.abs(drawn).max() > 0.5 * b  # spread over the box, not squeezed
    for x, y in zip(jax.tree.leaves(states[1.0]), jax.tree.leaves(states[B]), strict=True):
        assert np.array_equal(x, y)
    if algo == "dql":  # the reverse chain clips on every step: not a plain rescaling
        assert np.abs(acts[B]).max() > 0.5 * B
    else:
        np.testing.assert_allclose(acts[B], B * acts[1.0], rtol=1e-6, atol=1e-7)


def scale_action_inputs(critic: dict, obs_dim: int, b: float) -> dict:
    """Critic parameters whose first layer reads a / b where these read a: Q'(s, a) = Q(s, a/b)."""
    critic = jax.tree.map(lambda x: x, critic)
    layer = critic["params"]["VmapCritic_0"]["MLP_0"]["Dense_0"]
    layer["kernel"] = layer["kernel"].at[:, obs_dim:, :].multiply(1.0 / b)
    return critic


def tiny_batch(n: int = 64, act_scale: float = 1.0) -> Batch:
    obs, act, rew, nxt, done = synthetic_arrays(n, 3, 2, 7)
    return Batch(*(jnp.asarray(x) for x in (obs, act * act_scale, rew, nxt, done)))


def update_reading_a_over_b(algo: str, b: float) -> dict:
    """One update's metrics at bound b, on actions b * a, of critics that read a / b."""
    cfg = dataclasses.replace(default_config(algo), hidden=(8, 8))
    base = build_agent(algo, cfg).base
    state = base.init(jax.random.PRNGKey(2), Spec(3, 2, b))
    state = state._replace(
        critic=scale_action_inputs(state.critic, 3, b),
        critic_target=scale_action_inputs(state.critic_target, 3, b),
    )
    return base.update(state, tiny_batch(act_scale=b), jax.random.PRNGKey(3), 0)[1]


def test_td3bc_target_noise_is_in_the_bound_units():
    """With the critic reading a / b, a run at bound b on actions b * a is the run at bound 1
    on actions a: the TD target's smoothing noise and its clip scale with b (as the official
    TD3+BC's policy_noise * max_action), so the critic loss is the same."""
    losses = {b: float(update_reading_a_over_b("td3bc", b)["critic_loss"]) for b in (1.0, B)}
    assert losses[B] == pytest.approx(losses[1.0], rel=1e-5)


def test_cql_proposals_are_uniform_on_the_bound_box():
    """CQL(H)'s proposals: uniform on [-b, b]^A (density (2b)^-A) and policy samples whose
    log-densities carry the bound's Jacobian. With the critic reading a / b, every proposal's
    Q - log mu moves by A log b, so the gap moves by exactly that."""
    gaps = {b: float(update_reading_a_over_b("cql", b)["cql_gap"]) for b in (1.0, B)}
    assert gaps[B] - gaps[1.0] == pytest.approx(2 * math.log(B), rel=1e-3)


def test_selection_candidates_stay_in_the_bound():
    from mcep.selection import SelectionConfig, candidate_actions

    td3 = build_agent("td3bc", dataclasses.replace(default_config("td3bc"), hidden=(8, 8))).base
    state = td3.init(jax.random.PRNGKey(0), Spec(3, 2, B))
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(32, 3)) * 5, jnp.float32)
    cfg = SelectionConfig(method="argmax", num_candidates=20, noise_std=0.3)
    cands = np.asarray(candidate_actions(td3, state.actor, obs, jax.random.PRNGKey(2), cfg, B))
    assert np.abs(cands).max() == pytest.approx(B)  # wide noise reaches the bound: clipped
    assert (np.abs(cands) >= B * (1 - 1e-6)).mean() > 0.05


def test_runs_record_their_bound(hopper_random, tmp_path, capsys):
    """config.json and run.json say the bound; --max-action overrides the environment's; a run
    recorded before runs kept it loads with the bound its code used, 1."""
    from mcep.cli import main
    from mcep.rundir import load_latest, load_run_config

    out = tmp_path / "run"
    argv = [
        "train", "td3bc", "--dataset", str(hopper_random), "--steps", "20", "--hidden", "8", "8",
        "--batch-size", "16", "--eval-every", "20", "--eval-episodes", "1", "--no-progress",
        "--max-action", "0.5", "--out", str(out),
    ]  # fmt: skip
    assert main(argv) == 0, capsys.readouterr().err
    assert json.loads((out / "config.json").read_text())["max_action"] == 0.5
    assert json.loads((out / "run.json").read_text())["action_bound"] == 0.5
    cfg, facts, agent, states, mean, std, _ = load_latest(out)
    assert cfg.run.max_action == 0.5
    deploy = jax.tree.map(lambda x: x[0, 0], jax.vmap(agent.deploy_params)(states))
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(64, 11)) * 3, jnp.float32)
    acts = agent.base.act(deploy, obs)
    assert 0.2 < float(jnp.abs(acts).max()) <= 0.5

    record = json.loads((out / "config.json").read_text())
    del record["max_action"]
    (out / "config.json").write_text(json.dumps(record))
    assert load_run_config(out).run.max_action == 1.0

    assert main([*argv[:-2], "--max-action", "-1", "--out", str(tmp_path / "bad")]) == 2
    assert "--max-action must be positive, got -1" in capsys.readouterr().err
