"""CQL and CRR: losses against hand computations, what each learns on tiny synthetic data, and
CQL's refusal of MCEP (CRR's plug-in identity: test_plugin_identity.py).

The learning checks run through the real loop (``mcep.train.train``) on tiny D4RL files for
InvertedPendulum-v5 (obs 4, act 1), so each also serves as the end-to-end run. Compile time
dominates, so the programs are few: one jitted CQL update, and one init and one training
program each for cql and crr-mcep. The hand computations use networks from the very
init program the CQL run compiles (same config and shapes: the compilation cache shares it).
"""

from __future__ import annotations

import json
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import bind, mlp_forward

from mcep.algos.awac import advantage_weights
from mcep.algos.base import Batch, Spec
from mcep.algos.cql import CQLConfig, conservative_gap, make_cql
from mcep.algos.crr import CRRConfig, CRRMCEPConfig, make_crr
from mcep.config import RunOptions, TrainConfig
from mcep.mcep import StricterEvaluationWarning

SPEC = Spec(obs_dim=4, act_dim=1)  # InvertedPendulum-v5
CQL_CFG = CQLConfig(hidden=(32, 32), critic_lr=1e-3, actor_lr=1e-3)  # the CQL run's config
relu = lambda h: np.maximum(h, 0.0)  # noqa: E731


def tiny_batch(seed=0, n=6):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, SPEC.obs_dim)).astype(np.float32)
    act = rng.uniform(-0.9, 0.9, (n, SPEC.act_dim)).astype(np.float32)
    rew = rng.standard_normal(n).astype(np.float32)
    nxt = rng.standard_normal((n, SPEC.obs_dim)).astype(np.float32)
    done = np.zeros(n, np.float32)
    done[0] = 1.0
    return Batch(*(jnp.asarray(x) for x in (obs, act, rew, nxt, done)))


def actor_np(params, obs, head="clipped"):
    p = params["params"]
    h = relu(mlp_forward(p["MLP_0"], obs))
    mean = h @ np.asarray(p["Dense_0"]["kernel"], np.float64) + np.asarray(p["Dense_0"]["bias"])
    log_std = h @ np.asarray(p["Dense_1"]["kernel"], np.float64) + np.asarray(p["Dense_1"]["bias"])
    if head == "acme":  # std = softplus(x) + 1e-3
        return mean, np.log(np.logaddexp(0.0, log_std) + 1e-3)
    return mean, np.clip(log_std, -20.0, 2.0)


def q_np(critic, obs, act):
    """Both critics' Q, shape (2, ...); ``act`` may carry a leading sample axis."""
    x = np.concatenate([np.broadcast_to(obs, (*act.shape[:-1], obs.shape[-1])), act], axis=-1)
    flat = x.reshape(-1, x.shape[-1])
    qs = []
    for i in range(2):
        layers = jax.tree.map(
            lambda a, i=i: np.asarray(a)[i], critic["params"]["VmapCritic_0"]["MLP_0"]
        )
        qs.append(mlp_forward(layers, flat)[:, 0].reshape(act.shape[:-1]))
    return np.stack(qs)  # (2, ...)


def sample_np(mean, log_std, key, n=None):
    """tanh(mu + sigma eps) with the code's noise, and its log-probability (direct formula)."""
    shape = mean.shape if n is None else (n, *mean.shape)
    eps = np.asarray(jax.random.normal(key, shape), np.float64)
    u = mean + np.exp(log_std) * eps
    normal = -0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)
    return np.tanh(u), (normal - np.log(1 - np.tanh(u) ** 2)).sum(-1)


def log_prob_np(mean, log_std, a, threshold=None):
    """log tanh-Gaussian density; with ``threshold``, a dimension at or beyond it scores its
    tail's mass over the tail's width (Acme's)."""
    from scipy.stats import norm

    # the clipped head's density: the code's eps of 1e-6 inside the interval and the log
    lim, eps = (1 - 1e-6, 1e-6) if threshold is None else (threshold, 0.0)
    inside = np.clip(a, -lim, lim)
    u = np.arctanh(inside)
    std = np.exp(log_std)
    normal = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
    per = normal - np.log(1 - inside**2 + eps)
    if threshold is not None:
        edge, width = np.arctanh(threshold), 1 - threshold
        per = np.where(a <= -threshold, norm.logcdf((-edge - mean) / std) - np.log(width), per)
        per = np.where(a >= threshold, norm.logsf((edge - mean) / std) - np.log(width), per)
    return per.sum(-1)


def logsumexp_np(x, axis):
    m = x.max(axis=axis, keepdims=True)
    return (m + np.log(np.exp(x - m).sum(axis=axis, keepdims=True))).squeeze(axis)


# ----------------------------------------------------------------------------------------------
# CQL


def test_conservative_gap_is_logsumexp_minus_data_q():
    # Two critics, three proposals, two states; numbers chosen by hand.
    q_ood = np.array([[[1.0, -2.0], [0.0, 3.0], [2.0, 0.5]], [[0.0, 0.0], [1.0, 1.0], [-1.0, 4.0]]])
    log_density = np.array([[-0.5, -0.5], [0.2, -1.0], [-0.5, 0.0]])
    q_data = np.array([[0.5, 1.0], [2.0, -1.0]])
    for temp in (1.0, 0.5):
        lse = temp * logsumexp_np((q_ood - log_density) / temp, axis=1)
        expected = (lse - q_data).mean(axis=-1)
        got = conservative_gap(
            jnp.asarray(q_data), jnp.asarray(q_ood), jnp.asarray(log_density[None]), temp
        )
        np.testing.assert_allclose(got, expected, rtol=1e-6)
    # One proposal equal to the data action with density 1: the gap is 0; a higher proposal
    # makes it positive (that is what the regulariser pushes down).
    same = conservative_gap(jnp.array([[2.0]]), jnp.array([[[2.0]]]), jnp.zeros((1, 1)), 1.0)
    assert float(same[0]) == pytest.approx(0.0, abs=1e-7)
    assert float(conservative_gap(jnp.array([[2.0]]), jnp.array([[[3.0]]]), 0.0, 1.0)[0]) > 0


@pytest.fixture(scope="module")
def cql_state():
    """A freshly initialised CQL state (the training loop's own init program)."""
    from mcep.mcep import with_mcep

    agent = with_mcep(make_cql(CQL_CFG), ())
    return jax.jit(agent.init, static_argnums=1)(jax.random.PRNGKey(3), SPEC).base


def test_cql_update_matches_hand_computation(cql_state):
    cfg, weight, state = CQL_CFG, 5.0, cql_state
    algo = bind(make_cql(replace(cfg, min_q_weight=weight)), SPEC)
    batch = tiny_batch()
    key = jax.random.PRNGKey(11)
    s1, m = jax.jit(algo.update)(state, batch, key, jnp.int32(0))

    obs, act = np.asarray(batch.observations), np.asarray(batch.actions)
    nxt, n = np.asarray(batch.next_observations), cfg.num_samples
    k_critic, k_actor = jax.random.split(key)
    k_next, k_rand, k_curr, k_next_pi = jax.random.split(k_critic, 4)
    mean_n, log_std_n = actor_np(state.actor, nxt)
    next_a, _ = sample_np(mean_n, log_std_n, k_next)
    # Deterministic backup: no entropy term in the target.
    y = np.asarray(batch.rewards) + 0.99 * (1 - np.asarray(batch.dones)) * q_np(
        state.critic_target, nxt, next_a
    ).min(0)
    q = q_np(state.critic, obs, act)  # (2, B), both critics
    td = ((q - y) ** 2).mean(-1)
    uniform = np.asarray(jax.random.uniform(k_rand, (n, *act.shape), minval=-1.0, maxval=1.0))
    curr, curr_lp = sample_np(*actor_np(state.actor, obs), k_curr, n)
    nxt_pi, nxt_lp = sample_np(mean_n, log_std_n, k_next_pi, n)  # pi(s') scored at s
    q_ood = np.concatenate(
        [
            q_np(state.critic, obs, uniform) - SPEC.act_dim * np.log(0.5),
            q_np(state.critic, obs, curr) - curr_lp,
            q_np(state.critic, obs, nxt_pi) - nxt_lp,
        ],
        axis=1,
    )
    gap = (logsumexp_np(q_ood, axis=1) - q).mean(-1)
    assert float(m["td_loss"]) == pytest.approx(td.mean(), rel=1e-4)
    assert float(m["cql_gap"]) == pytest.approx(gap.mean(), rel=1e-4)
    assert float(m["critic_loss"]) == pytest.approx((td + weight * gap).sum(), rel=1e-4)

    # SAC actor at alpha = 1 against the critic from before this step's critic update.
    a_pi, lp_pi = sample_np(*actor_np(state.actor, obs), k_actor)
    expected_actor = (lp_pi - q_np(state.critic, obs, a_pi).min(0)).mean()
    assert float(m["actor_loss"]) == pytest.approx(expected_actor, rel=1e-4)
    # The temperature's first Adam step is lr * sign: it falls when the entropy is above
    # -act_dim (log pi below act_dim) and rises otherwise.
    direction = np.sign(lp_pi.mean() - SPEC.act_dim)
    assert float(s1.log_alpha) == pytest.approx(direction * cfg.actor_lr, rel=1e-3)
    # Targets move by tau every step.
    for t, t0, o in zip(
        jax.tree.leaves(s1.critic_target),
        jax.tree.leaves(state.critic_target),
        jax.tree.leaves(s1.critic),
        strict=True,
    ):
        np.testing.assert_allclose(t, 0.995 * np.asarray(t0) + 0.005 * np.asarray(o), atol=1e-7)


def test_cql_has_no_mcep_variant():
    from mcep.errors import UserError
    from mcep.registry import algorithm_names, build_agent, entry

    assert "cql" in algorithm_names() and "cql-mcep" not in algorithm_names()
    assert "crr-mcep" in algorithm_names()
    with pytest.raises(UserError, match="cql has no MCEP variant"):
        entry("cql-mcep")
    agent = build_agent("cql", CQLConfig(min_q_weight=2.0))
    assert agent.base.target_strength == 2.0 and agent.base.strength_name == "min_q_weight"


# ----------------------------------------------------------------------------------------------
# CRR


def test_crr_strength_flags_and_defaults():
    from mcep.config import parse_train
    from mcep.registry import build_agent, default_config

    argv = ["--dataset", "d.hdf5", "--beta-target", "2", "--beta-eval", "0.3", "1"]
    cfg = parse_train("crr-mcep", argv)
    agent = build_agent(cfg.algo, cfg.params)
    assert [(s.role, s.strength) for s in agent.slots] == [
        ("target", 2.0),
        ("evaluation", 0.3),
        ("evaluation", 1.0),
    ]
    default = build_agent("crr-mcep", default_config("crr-mcep"))
    assert default.base.target_strength == 1.0 and default.eval_strengths == (0.6,)
    assert default.base.strength_name == "beta" and default.base.sample is not None


def test_crr_weights_and_their_clip():
    # CRR eq. 3 with f = exp is AWAC's weight, at CRR's clip of 20.
    adv = jnp.array([-2.0, 0.0, 1.0, 3.5, 50.0])
    np.testing.assert_allclose(
        advantage_weights(adv, 1.0, 20.0), [np.exp(-2.0), 1.0, np.e, 20.0, 20.0], rtol=1e-6
    )
    np.testing.assert_allclose(
        advantage_weights(adv, 2.0, 20.0),
        [np.exp(-1.0), 1.0, np.exp(0.5), np.exp(1.75), 20.0],
        rtol=1e-6,
    )
    # Weights are constants for the policy gradient.
    assert float(jax.grad(lambda x: advantage_weights(x, 1.0, 20.0).sum())(adv).sum()) == 0.0


@pytest.mark.parametrize("head", ["acme", "clipped"])
@pytest.mark.parametrize("beta", [1.0, 0.02])  # 0.02: every weight is ~0 or clipped at 20
def test_crr_policy_loss_matches_hand_computation(cql_state, beta, head):
    from mcep.algos.crr import CRRState

    cfg = CRRConfig(hidden=CQL_CFG.hidden, policy_head=head)
    algo = bind(make_crr(cfg), SPEC)
    # CRR's actor and critics are the same networks as CQL's: borrow initialised ones.
    state = CRRState(cql_state.critic, cql_state.critic_target, (), cql_state.actor, ())
    batch = tiny_batch(1)
    # data actions at and beyond Acme's threshold (0.999) of the bound: its tails
    act = np.asarray(batch.actions).copy()
    act[0, 0], act[1, -1] = 0.9995, -1.0
    batch = batch._replace(actions=jnp.asarray(act))
    key = jax.random.PRNGKey(9)
    obs = np.asarray(batch.observations)
    mean, log_std = actor_np(state.actor, obs, head)
    samples, _ = sample_np(mean, log_std, key, cfg.num_samples)  # m = 4 draws per state
    value = q_np(state.critic, obs, samples).min(0).mean(0)
    adv = q_np(state.critic, obs, act).min(0) - value
    w = np.minimum(np.exp(adv / beta), 20.0)
    threshold = 0.999 if head == "acme" else None
    expected = -(w * log_prob_np(mean, log_std, act, threshold)).mean()
    loss, info = algo.policy_loss(state.actor, state, batch, key, beta)
    assert float(loss) == pytest.approx(expected, rel=1e-4)
    assert float(info["weight_mean"]) == pytest.approx(w.mean(), rel=1e-4)
    # the head's scale, watched in metrics.jsonl: medians over the batch's states and dims
    assert float(info["head_mean_abs"]) == pytest.approx(np.median(np.abs(mean)), rel=1e-5)
    assert float(info["head_std"]) == pytest.approx(np.median(np.exp(log_std)), rel=1e-5)
    if beta < 1:
        assert (w == 20.0).any()


# ----------------------------------------------------------------------------------------------
# learning on tiny datasets, through the real training loop


def write_one_step_d4rl(path, actions, rewards, seed=0):
    """One-step episodes (every row terminal) with random InvertedPendulum-shaped states."""
    from mcep.data import write_d4rl

    n = len(actions)
    obs = np.random.default_rng(seed).standard_normal((n, 4)).astype(np.float32)
    arrays = {
        "observations": obs,
        "actions": np.asarray(actions, np.float32).reshape(n, 1),
        "rewards": np.asarray(rewards, np.float32),
        "terminals": np.ones(n, bool),
        "timeouts": np.zeros(n, bool),
    }
    write_d4rl(path, arrays, {"env_id": "InvertedPendulum-v5"})
    return path


def train_rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def common_config(dataset, steps, **kw):
    return dict(
        dataset=str(dataset),
        steps=steps,
        eval_every=steps,
        log_every=steps // 2,
        eval_episodes=1,
        batch_size=64,
        seeds=(0,),
        progress=False,
        **kw,
    )


@pytest.mark.slow
def test_cql_pushes_down_out_of_distribution_actions(tmp_path):
    from mcep.rundir import load_latest
    from mcep.train import train

    rng = np.random.default_rng(0)
    data_actions = np.clip(-0.5 + 0.1 * rng.standard_normal(1000), -1, 1)
    dataset = write_one_step_d4rl(tmp_path / "narrow.hdf5", data_actions, np.zeros(1000))
    cfg = TrainConfig(
        "cql", RunOptions(out=str(tmp_path / "cql"), **common_config(dataset, 300)), CQL_CFG
    )
    run = train(cfg)
    rows = train_rows(run)
    losses = [r for r in rows if "policy" not in r]
    assert [r["step"] for r in losses] == [150, 300]
    for r in losses:
        for name in ("critic_loss", "actor_loss", "td_loss", "cql_gap", "alpha"):
            assert np.isfinite(r[name]), name
    assert {(r["policy"], r["strength"]) for r in rows if "policy" in r} == {("target", 5.0)}

    _, _, agent, states, *_ = load_latest(run)
    critic = agent.base.critic_params(jax.tree.map(lambda x: x[0], states.base))
    obs = jnp.asarray(rng.standard_normal((256, 4)), jnp.float32)
    q = lambda a: float(agent.base.q_value(critic, obs, jnp.full((256, 1), a)).mean())  # noqa: E731
    # The data's reward is 0 everywhere; CQL keeps the data action near it and pushes the
    # unseen ones well below (with min_q_weight 0 they stay within ~0.1 of it here).
    assert abs(q(-0.5)) < 1.0
    assert q(0.5) < q(-0.5) - 2.0 and q(0.9) < q(-0.5) - 2.0


@pytest.mark.slow
def test_crr_moves_towards_the_best_action(tmp_path):
    from mcep.rundir import load_latest
    from mcep.train import train

    # A bandit: uniform data actions, reward -(a - 0.5)^2, best action 0.5; BC would give ~0.
    rng = np.random.default_rng(1)
    data_actions = rng.uniform(-1, 1, 2000)
    dataset = write_one_step_d4rl(
        tmp_path / "bandit.hdf5", data_actions, -((data_actions - 0.5) ** 2)
    )
    common = common_config(dataset, 1000)
    crr = dict(hidden=(32, 32), critic_lr=1e-3, actor_lr=1e-3)
    # Evaluation policies: a milder beta, and beta = 1e6, i.e. weights ~1: plain BC.
    mcep_cfg = CRRMCEPConfig(**crr, beta_eval=(0.1, 1e6))
    with pytest.warns(StricterEvaluationWarning, match="beta 1e[+]06 constrains more"):
        mcep = train(
            TrainConfig("crr-mcep", RunOptions(out=str(tmp_path / "mcep"), **common), mcep_cfg)
        )

    rows = train_rows(mcep)
    for r in (r for r in rows if "policy" not in r):
        assert np.isfinite(r["critic_loss"]) and np.isfinite(r["actor_loss"])
        assert len(r["eval_actor_loss"]) == 2 and np.isfinite(r["eval_actor_loss"]).all()
    assert {(r["policy"], r["strength"]) for r in rows if "policy" in r} == {
        ("target", 1.0),
        ("evaluation", 0.1),
        ("evaluation", 1e6),
    }
    assert all(r["strength_name"] == "beta" for r in rows if "policy" in r)

    _, _, agent, states, *_ = load_latest(mcep)
    params = agent.deploy_params(jax.tree.map(lambda x: x[0], states))  # slots: target, 0.1, 1e6
    obs = jnp.asarray(rng.standard_normal((256, 4)), jnp.float32)
    actions = [
        float(agent.base.act(jax.tree.map(lambda x, i=i: x[i], params), obs, None).mean())
        for i in range(3)
    ]
    target, mild, bc = actions
    assert abs(bc) < 0.15  # weights ~1: the data's centre
    # Advantage weighting moves towards 0.5, and the milder beta moves further.
    assert abs(target - 0.5) < abs(bc - 0.5) - 0.1
    assert abs(mild - 0.5) < abs(target - 0.5)
    assert abs(mild - 0.5) < 0.15
