"""DQL and DQL-MCEP: the diffusion model and losses against hand computations, the EMA
schedule, Q-based action selection and a short run (the plug-in identity:
test_plugin_identity.py)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import bind, mlp_forward, synthetic_arrays

from mcep.algos.base import Batch, Spec
from mcep.algos.dql import (
    DQLConfig,
    conditioned_noise_net,
    grad_norm_for,
    make_dql,
    make_schedule,
    next_state_value,
    reverse_sample,
    vp_beta_schedule,
)

SPEC = Spec(obs_dim=3, act_dim=2)
HIDDEN, T_DIM, T = (8,), 4, 5
CFG = DQLConfig(hidden=HIDDEN, t_dim=T_DIM)


def mish(x):
    return x * np.tanh(np.logaddexp(0.0, x))


def tiny_batch(seed=0, n=6):
    obs, act, rew, nxt, done = synthetic_arrays(n, SPEC.obs_dim, SPEC.act_dim, seed)
    done[0] = 1.0
    return Batch(*(jnp.asarray(x) for x in (obs, act, rew, nxt, done)))


def schedule_np(T=T, b_min=0.1, b_max=10.0):
    """The VP schedule and DDPM constants written out by hand."""
    betas = np.array(
        [
            1 - np.exp(-b_min / T - 0.5 * (b_max - b_min) * (2 * t - 1) / T**2)
            for t in range(1, T + 1)
        ]
    )
    ac = np.cumprod(1 - betas)
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    return {
        "betas": betas,
        "ac": ac,
        "coef1": betas * np.sqrt(ac_prev) / (1 - ac),
        "coef2": (1 - ac_prev) * np.sqrt(1 - betas) / (1 - ac),
        "post_var": betas * (1 - ac_prev) / (1 - ac),
    }


def noise_net_np(params, x, t, obs):
    p = params["params"]
    half = T_DIM // 2
    freqs = np.exp(np.arange(half) * -(np.log(10000.0) / (half - 1)))
    arg = np.asarray(t, np.float64)[:, None] * freqs
    temb = mlp_forward(p["time_mlp"], np.concatenate([np.sin(arg), np.cos(arg)], 1), mish)
    h = mish(mlp_forward(p["mid"], np.concatenate([x, temb, obs], axis=1), mish))
    return h @ np.asarray(p["final"]["kernel"], np.float64) + np.asarray(p["final"]["bias"])


def critic_np(params, i, obs, act):
    layers = params["params"]["VmapMishCritic_0"]["TorchMLP_0"]
    layers = jax.tree.map(lambda x: np.asarray(x)[i], layers)
    return mlp_forward(layers, np.concatenate([obs, act], axis=1), mish)[:, 0]


def chain_np(params, obs, noise):
    s = schedule_np()
    x = np.asarray(noise[0], np.float64)
    for i in reversed(range(T)):
        eps = noise_net_np(params, x, np.full(len(obs), i), obs)
        x0 = np.clip(np.sqrt(1 / s["ac"][i]) * x - np.sqrt(1 / s["ac"][i] - 1) * eps, -1, 1)
        x = s["coef1"][i] * x0 + s["coef2"][i] * x
        if i > 0:
            x = x + np.sqrt(s["post_var"][i]) * np.asarray(noise[i + 1])
    return np.clip(x, -1, 1)


@pytest.fixture(scope="module")
def algo_state():
    algo = make_dql(replace(CFG, eta_target=1.0))
    return algo, jax.jit(algo.init, static_argnums=1)(jax.random.PRNGKey(3), SPEC)


def test_vp_schedule_matches_formula():
    s = schedule_np()
    np.testing.assert_allclose(vp_beta_schedule(T), s["betas"], rtol=1e-12)
    # The discretised VP SDE ends at abar_T = exp(-b_min - (b_max - b_min) / 2).
    np.testing.assert_allclose(np.prod(1 - s["betas"]), np.exp(-0.1 - 9.9 / 2), rtol=1e-12)
    sched = make_schedule(T)
    np.testing.assert_allclose(sched.alphas_cumprod, s["ac"], rtol=1e-6)
    np.testing.assert_allclose(sched.posterior_mean_coef1, s["coef1"], rtol=1e-6)
    np.testing.assert_allclose(sched.posterior_mean_coef2, s["coef2"], rtol=1e-6)
    np.testing.assert_allclose(
        np.exp(sched.posterior_log_variance[1:]), s["post_var"][1:], rtol=1e-5
    )


def test_epsilon_loss_matches_hand_computation(algo_state):
    from mcep.algos.dql import epsilon_loss

    _, state = algo_state
    batch = tiny_batch()
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    t = np.array([0, 1, 2, 3, 4, 2], np.int32)
    noise = np.random.default_rng(1).standard_normal(act.shape).astype(np.float32)
    ac = schedule_np()["ac"][t][:, None]
    x_t = np.sqrt(ac) * act + np.sqrt(1 - ac) * noise
    expected = ((noise_net_np(state.actor, x_t, t, obs) - noise) ** 2).mean()
    eps = conditioned_noise_net(state.actor, batch.observations, T)
    got = epsilon_loss(eps, make_schedule(T), batch.actions, jnp.asarray(t), jnp.asarray(noise))
    assert float(got) == pytest.approx(expected, rel=1e-5)
    # one step for every row (a Python int, as the chain calls it) is the same net
    np.testing.assert_allclose(
        eps(jnp.asarray(x_t, jnp.float32), 3),
        noise_net_np(state.actor, x_t, np.full(len(t), 3), obs),
        rtol=1e-5,
        atol=1e-6,
    )


def test_reverse_chain_matches_hand_computation_and_stays_in_bounds(algo_state):
    _, state = algo_state
    obs = tiny_batch().observations
    noise = jax.random.normal(jax.random.PRNGKey(4), (T + 1, obs.shape[0], SPEC.act_dim))
    eps = conditioned_noise_net(state.actor, obs, T)
    a = reverse_sample(eps, make_schedule(T), noise)
    np.testing.assert_allclose(a, chain_np(state.actor, np.asarray(obs), noise), atol=1e-5)
    wild_eps = conditioned_noise_net(state.actor, obs * 1e3, T)
    wild = reverse_sample(wild_eps, make_schedule(T), noise * 1e3)
    assert np.abs(np.asarray(wild)).max() <= 1.0


def test_policy_loss_and_q_normaliser_match_hand_computation(algo_state):
    algo, state = algo_state
    batch = tiny_batch(1)
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    key = jax.random.PRNGKey(9)
    # One normal draw: BC noise, the chain's noise, then Phi(z) for the 6 timesteps and the critic.
    flat = np.asarray(jax.random.normal(key, ((T + 2) * 6 * SPEC.act_dim + 7,)), np.float64)
    z = flat[:-7].reshape(T + 2, 6, SPEC.act_dim)
    u = 0.5 * (1 + np.vectorize(math.erf)(flat[-7:] / np.sqrt(2)))
    t = np.minimum(np.floor(u[:6] * T), T - 1).astype(int)
    assert len(set(t)) > 1
    ac = schedule_np()["ac"][t][:, None]
    x_t = np.sqrt(ac) * act + np.sqrt(1 - ac) * z[0]
    bc = ((noise_net_np(state.actor, x_t, t, obs) - z[0]) ** 2).mean()
    a_pi = chain_np(state.actor, obs, z[1:])
    i = int(u[6] < 0.5)
    q = [critic_np(state.critic, j, obs, a_pi) for j in range(2)]
    q_loss = -q[i].mean() / np.abs(q[1 - i]).mean()

    loss, info = algo.policy_loss(state.actor, state, batch, key, 1.0)
    assert float(info["bc_loss"]) == pytest.approx(bc, rel=1e-4)
    assert float(info["q_loss"]) == pytest.approx(q_loss, rel=1e-4)
    assert float(loss) == pytest.approx(bc + q_loss, rel=1e-4)
    loss_e, _ = algo.policy_loss(state.actor, state, batch, key, 2.5)
    assert float(loss_e - loss) == pytest.approx(1.5 * q_loss, rel=1e-3, abs=1e-5)


def test_next_state_value_and_max_q_backup():
    obs = jnp.array([[0.0], [10.0], [20.0]])

    def sample_fn(o, k):
        return jax.random.normal(k, (o.shape[0], 1))

    def q_fn(o, a):  # two critics: s + a and s + 2a
        return jnp.stack([o[:, 0] + a[:, 0], o[:, 0] + 2 * a[:, 0]])

    key = jax.random.PRNGKey(0)
    a1 = np.asarray(sample_fn(obs, key))[:, 0]
    np.testing.assert_allclose(
        next_state_value(q_fn, sample_fn, obs, key), np.minimum(obs[:, 0] + a1, obs[:, 0] + 2 * a1)
    )
    a = np.asarray(sample_fn(jnp.repeat(obs, 4, axis=0), key))[:, 0].reshape(3, 4)
    s = np.asarray(obs)
    expected = np.minimum((s + a).max(1), (s + 2 * a).max(1))
    np.testing.assert_allclose(next_state_value(q_fn, sample_fn, obs, key, 4), expected, rtol=1e-6)


def test_critic_loss_ema_schedule_and_target_update(algo_state):
    algo, state = algo_state
    # Make the EMA actor differ from the actor, so that its schedule is visible.
    state = state._replace(actor_ema=jax.tree.map(lambda x: x + 0.1, state.actor))
    batch = tiny_batch(2)
    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    nxt = np.asarray(batch.next_observations)
    key = jax.random.PRNGKey(0)
    k_critic, _ = jax.random.split(key)
    next_a = chain_np(state.actor_ema, nxt, jax.random.normal(k_critic, (T + 1, 6, SPEC.act_dim)))
    next_q = np.minimum(*(critic_np(state.critic_target, i, nxt, next_a) for i in range(2)))
    y = np.asarray(batch.rewards) + 0.99 * (1 - np.asarray(batch.dones)) * next_q
    q = np.stack([critic_np(state.critic, i, obs, act) for i in range(2)])

    update = jax.jit(algo.update)
    s999, m = update(state, batch, key, jnp.int32(999))
    # The sum over both critics of their mean squared TD errors, as the public code.
    assert float(m["critic_loss"]) == pytest.approx(((q - y) ** 2).mean(1).sum(), rel=1e-4)
    assert float(m["q_mean"]) == pytest.approx(q[0].mean(), rel=1e-4, abs=1e-6)
    assert float(m["actor_loss"]) != 0.0
    for t, t0, o in zip(
        jax.tree.leaves(s999.critic_target),
        jax.tree.leaves(state.critic_target),
        jax.tree.leaves(s999.critic),
        strict=True,
    ):
        np.testing.assert_allclose(t, 0.995 * np.asarray(t0) + 0.005 * np.asarray(o), atol=1e-7)

    def ema_after(step):
        new, _ = update(state, batch, key, jnp.int32(step))
        return new

    for step, moves in ((999, False), (1000, True), (1001, False), (1005, True)):
        new = s999 if step == 999 else ema_after(step)
        for e, e0, a in zip(
            jax.tree.leaves(new.actor_ema),
            jax.tree.leaves(state.actor_ema),
            jax.tree.leaves(new.actor),
            strict=True,
        ):
            want = 0.995 * np.asarray(e0) + 0.005 * np.asarray(a) if moves else e0
            np.testing.assert_allclose(e, want, atol=1e-7, err_msg=f"step {step}")


@pytest.mark.parametrize("selection", ["argmax", "softmax", "sample"])
def test_action_selection(algo_state, selection):
    _, state = algo_state
    algo = bind(make_dql(replace(CFG, eval_selection=selection, eval_candidates=7)), SPEC)
    params = algo.deploy_params(state, state.actor)
    obs = tiny_batch(3).observations
    key = jax.random.PRNGKey(11)
    a = np.asarray(jax.jit(algo.act)(params, obs, key))
    assert a.shape == (6, SPEC.act_dim) and np.abs(a).max() <= 1.0
    if selection == "sample":
        noise = jax.random.normal(key, (T + 1, 6, SPEC.act_dim))
        np.testing.assert_allclose(a, chain_np(state.actor, np.asarray(obs), noise), atol=1e-5)
        return
    k_sample, _ = jax.random.split(key)
    rep = np.repeat(np.asarray(obs), 7, axis=0)
    cands = chain_np(state.actor, rep, jax.random.normal(k_sample, (T + 1, 42, SPEC.act_dim)))
    q = np.minimum(*(critic_np(state.critic_target, i, rep, cands) for i in range(2)))
    cands, q = cands.reshape(6, 7, -1), q.reshape(6, 7)
    if selection == "argmax":
        np.testing.assert_allclose(a, cands[np.arange(6), q.argmax(1)], atol=1e-5)
    else:  # one of that state's own candidates
        dist = np.abs(cands - a[:, None]).max(-1).min(-1)
        assert dist.max() < 1e-5


def test_grad_norm_per_task():
    from helpers import train_config

    from mcep.config import resolve
    from mcep.registry import build_agent, default_config

    assert grad_norm_for("data/hopper-medium-replay-v2.hdf5") == 4.0
    assert grad_norm_for("walker2d_medium_v2.hdf5") == 1.0
    assert grad_norm_for("mujoco/halfcheetah/medium-expert-v0") == 7.0
    assert grad_norm_for("pendulum.hdf5") == 1.0
    cfg = train_config("dql-mcep", "hopper-medium-v2.hdf5", eta_eval=[2.0, 3.0])
    agent = build_agent("dql-mcep", resolve(cfg, "Hopper-v5", act_dim=3).params)
    assert agent.base.config.grad_norm == 9.0 and agent.eval_strengths == (2.0, 3.0)
    assert build_agent("dql-mcep", default_config("dql-mcep")).eval_strengths == (2.5,)


# ----------------------------------------------------------------------------------------------
# a short run through the real loop


def checkpoint_arrays(run_dir) -> dict[str, np.ndarray]:
    from mcep import checkpoint as ckpt

    _, path = ckpt.list_checkpoints(run_dir / "checkpoints")[-1]
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.slow
def test_dql_mcep_trains_and_evaluates(hopper_random, tmp_path, capsys):
    from helpers import assert_recorded, train_config

    from mcep.cli import main
    from mcep.train import train

    common = dict(
        steps=40,
        eval_every=20,
        log_every=20,
        eval_episodes=2,
        batch_size=16,
        seeds=[0, 1],
        progress=False,
        # EMA from step 10 every 5 so that it moves within the run.
        hidden=list(HIDDEN),
        t_dim=T_DIM,
        timesteps=2,  # the chain is unrolled: compile time grows with its length
        ema_start=10,
        eval_candidates=5,
    )
    cfg = train_config(
        "dql-mcep", hopper_random, out=str(tmp_path / "mcep"), eta_eval=[2.5, 5.0], **common
    )
    mcep = train(cfg)
    assert_recorded(mcep, cfg)

    b = checkpoint_arrays(mcep)
    ema = [k for k in b if ".base" in k and ".actor_ema" in k]
    actor = [k.replace(".actor_ema", ".actor") for k in ema]
    assert ema and not np.array_equal(b[ema[0]], b[actor[0]])
    evals = [k for k in b if ".eval_actors" in k and "final" in k]
    assert evals and not np.array_equal(b[evals[0]][:, 0], b[evals[0]][:, 1])

    rows = [json.loads(line) for line in (mcep / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["critic_loss"]) for r in rows if "policy" not in r)
    final = {
        (r["seed"], r["policy"], r["strength"]) for r in rows if r["step"] == 40 and "policy" in r
    }
    slots = (("target", 1.0), ("evaluation", 2.5), ("evaluation", 5.0))
    assert final == {(s, p, x) for s in (0, 1) for p, x in slots}
    assert all(r["strength_name"] == "eta" for r in rows if "policy" in r)

    capsys.readouterr()
    assert main(["evaluate", str(mcep), "--episodes", "2", "--json"]) == 0
    got = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {(g["seed"], g["policy"], g["strength"]) for g in got} == final


# ----------------------------------------------------------------------------------------------
# the fast formulation (issue 16) against the one it replaced


def test_update_equals_the_recorded_formulation_to_rounding():
    """Losses, every gradient of one DQL-MCEP update (critic, target policy, both evaluation
    policies) and the deployed actions equal those of the formulation before the speed work
    (tests/golden/record_dql.py: Flax modules, jax.nn.mish, the chain as a scan, Q through the
    ensemble), recorded on the same fixed inputs."""
    from golden import record_dql as rec

    want = np.load(rec.OUT)
    algo, state, batch, key = rec.inputs()
    new, metrics, caught = rec.caught_update(algo, state, batch, key)
    got = {f"metric/{k}": np.asarray(v) for k, v in metrics.items()}
    for name, loss, grads in caught:
        got[f"loss/{name}"], got[f"grad/{name}"] = np.asarray(loss), rec.flat(grads)
    for k, (loss, grads) in enumerate(rec.eval_gradients(algo, state, new, batch, key)):
        got[f"loss/eval{k}"], got[f"grad/eval{k}"] = np.asarray(loss), rec.flat(grads)
    assert sorted(got) == sorted(k for k in want.files if not k.startswith(("act/", "sample/")))
    for name, value in got.items():
        scale = max(1.0, float(np.abs(want[name]).max()))
        np.testing.assert_allclose(value, want[name], rtol=0, atol=1e-5 * scale, err_msg=name)
    target = algo.base.deploy_params(state.base, algo.base.target_actor(state.base))
    obs, act_key = batch.observations[:8], jax.random.PRNGKey(3)
    for name, fn in (("act", algo.base.act), ("sample", algo.base.sample)):
        out = np.asarray(jax.jit(fn)(target, obs, act_key))
        np.testing.assert_allclose(out, want[f"{name}/target"], atol=1e-5, err_msg=name)


def test_closed_form_mish_equals_the_composed_one():
    from mcep.nets import mish

    x = jnp.concatenate([jnp.linspace(-60.0, 60.0, 20001), jnp.array([-1e4, 0.0, 20.0, 1e4])])
    np.testing.assert_allclose(mish(x), jax.nn.mish(x), rtol=1e-6, atol=1e-7)
    slope = jax.vmap(jax.grad(mish))(x)
    np.testing.assert_allclose(slope, jax.vmap(jax.grad(jax.nn.mish))(x), rtol=0, atol=1e-5)
    # by hand: mish'(0) = tanh(log 2) = 0.6, and mish'(x) -> 1 far right, -> 0 far left
    assert float(jax.grad(mish)(0.0)) == pytest.approx(0.6, abs=1e-7)
    assert float(slope[-1]) == 1.0 and float(slope[0]) == pytest.approx(0.0, abs=1e-20)
