"""AWAC, IQL, CRR and CQL update throughput: `mcep bench` against hand-fused JAX updates.

Each hand-fused update is that algorithm's mcep update written out with raw arrays and one
lax.scan: the same networks and sizes ((256, 256) ReLU MLPs, twin critics, batch 256), the same
losses, optimisers, key splits and target updates, and, where the MCEP variant is measured, the
same evaluation policy trained against the updated critic from ``fold_in(key, EVAL_STREAM)``.
It is written the fastest way we know on a CPU: the policy samples that only feed stopped
advantage weights carry no gradient; a value the target and the evaluation policies share
(IQL's advantage, CRR's Q of the data actions) is computed once per update; CQL's actor runs
forward on s once for its own loss and the critic's proposals. Two formulations of the critic
at several action sets of the same observations (CQL scores 31 per state, CRR 5, AWAC 2) are
measured: "fused" computes the observation part of the first layer once for all of them
(fewer FLOPs), "fused, no hoist" runs every set as [s, a] through the whole first layer, as
mcep does. On this CPU the second is the faster one (results/bench/README.md), so it is the
yardstick where both are measured.

``--old-src DIR`` adds, for the algorithms this work changed, another checkout's `mcep bench`
(e.g. the code before the change), run in a subprocess. ``--check`` instead runs mcep's and
the fused update from one identical state (mcep's init, converted), batch and key for a few
steps and prints the largest relative difference of every loss (rounding only is expected)
and XLA's FLOP count of both updates. Timing rounds alternate between the contenders so
machine noise hits all alike; medians are reported. Prints one JSON object.

    python benchmarks/fused_others.py [--rounds 3] [--steps 300] [--chunk 100] [--old-src DIR]
    python benchmarks/fused_others.py --check
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from dql_throughput import alternate, measure_mcep, measure_other_checkout
from td3bc_throughput import ACT, BATCH, HID, OBS

from mcep.algos.base import Batch, Spec
from mcep.bench import synthetic_data
from mcep.mcep import EVAL_STREAM
from mcep.registry import build_agent, default_config

LOG_2PI = float(np.log(2.0 * np.pi))


# ---------------------------------------------------------------------------------------------
# networks on plain arrays: a layer is {"w", "b"}; the twin critics' layers carry a leading 2


def relu_trunk(layers, x):
    for lay in layers:
        x = jax.nn.relu(x @ lay["w"] + lay["b"])
    return x


def critic_layers(c, h):
    """The critics' layers after the first, on first-layer pre-activations h (2, ..., H)."""
    for lay in c[1:]:
        bias = lay["b"].reshape(2, *(1,) * (h.ndim - 2), -1)
        h = jnp.einsum("k...i,kio->k...o", jax.nn.relu(h), lay["w"]) + bias
    return h[..., 0]


def critics(c, s, a):
    """Both critics at (s, a), s (B, OBS), a (B, ACT): (2, B)."""
    x = jnp.concatenate([s, a], -1)
    return critic_layers(c, jnp.einsum("bi,kio->kbo", x, c[0]["w"]) + c[0]["b"][:, None])


def critics_at(c, s, hoist: bool):
    """q(a_sets) -> (2, M, B): both critics at M action sets (M, B, ACT) of the observations s.

    With ``hoist`` the observation part of the first layer is computed once for all of them (and
    for every call of the returned function); without, every set is [s, a] through the whole
    first layer, as mcep's critic does."""
    w0, b0 = c[0]["w"], c[0]["b"]
    if hoist:
        by_s = (jnp.einsum("bi,kio->kbo", s, w0[:, :OBS]) + b0[:, None])[:, None]

        def q(a_sets):
            return critic_layers(c, by_s + jnp.einsum("mbi,kio->kmbo", a_sets, w0[:, OBS:]))

        return q

    def q_concat(a_sets):
        x = jnp.concatenate([jnp.broadcast_to(s, (*a_sets.shape[:-1], OBS)), a_sets], -1)
        return critic_layers(c, jnp.einsum("mbi,kio->kmbo", x, w0) + b0[:, None, None])

    return q_concat


def tanh_gaussian(p, s):
    """(mean, log_std) of the pre-tanh Gaussian; both heads are one matmul."""
    out = relu_trunk(p["trunk"], s) @ p["head"]["w"] + p["head"]["b"]
    return out[..., :ACT], jnp.clip(out[..., ACT:], -20.0, 2.0)


def tanh_sample(mean, log_std, noise):
    """A reparameterised tanh-Gaussian sample at standard-normal ``noise`` and its log-density."""
    pre = mean + jnp.exp(log_std) * noise
    log_det = 2.0 * (jnp.log(2.0) - pre - jax.nn.softplus(-2.0 * pre))
    logp = jnp.sum(-0.5 * noise**2 - log_std - 0.5 * LOG_2PI - log_det, axis=-1)
    return jnp.tanh(pre), logp


def data_action_terms(a):
    """atanh of the (clipped) data actions and their summed log-Jacobian: the per-batch part of
    every tanh-Gaussian log-likelihood of them, shared by all policies of an update."""
    a = jnp.clip(a, -1.0 + 1e-6, 1.0 - 1e-6)
    return jnp.arctanh(a), jnp.sum(jnp.log(1.0 - a**2 + 1e-6), axis=-1)


def tanh_log_prob(mean, log_std, terms):
    pre, log_jac = terms
    z = (pre - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI, axis=-1) - log_jac


def adam_step(opt, grads, opt_state, params):
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def polyak(target, online, tau):
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def eval_keys(key, num_eval):
    return jax.random.split(jax.random.fold_in(key, EVAL_STREAM), num_eval)


# ---------------------------------------------------------------------------------------------
# mcep's parameters as plain arrays (the fused updates start from mcep's init)


def layers_of(tree, names):
    return [{"w": tree[n]["kernel"], "b": tree[n]["bias"]} for n in names]


def critic_from(flax_params):
    mlp = flax_params["params"]["VmapCritic_0"]["MLP_0"]
    return layers_of(mlp, ["Dense_0", "Dense_1", "Dense_2"])


def tanh_actor_from(flax_params):
    p = flax_params["params"]
    head = {
        k: jnp.concatenate([p["Dense_0"][name], p["Dense_1"][name]], -1)
        for k, name in (("w", "kernel"), ("b", "bias"))
    }
    return {"trunk": layers_of(p["MLP_0"], ["Dense_0", "Dense_1"]), "head": head}


# ---------------------------------------------------------------------------------------------
# the algorithms: make(cfg, evaluation strengths, hoist) -> (update, init from an mcep state)


def policy_sample_critic_step(cfg, opt):
    """AWAC's and CRR's critic step: TD error of both critics against r + gamma (1 - d)
    min Q_target(s', a'), a' one sample of the current policy."""

    def step(st, b: Batch, key):
        mean, log_std = tanh_gaussian(st["actor"], b.next_observations)
        a2 = jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape))
        next_q = critics(st["critic_t"], b.next_observations, a2).min(0)
        y = b.rewards + cfg.discount * (1.0 - b.dones) * next_q

        def loss(c):
            q = critics(c, b.observations, b.actions)
            value = jnp.mean((q - y) ** 2)
            return value, value

        g, value = jax.grad(loss, has_aux=True)(st["critic"])
        critic, c_opt = adam_step(opt, g, st["c_opt"], st["critic"])
        return {**st, "critic": critic, "c_opt": c_opt}, value

    return step


def actor_critic_init(num_eval, opts):
    """init(mcep state) for the tanh-Gaussian actor-critics; evaluation actors copy the
    target's (AWAC) or are mcep's own initial ones (CRR)."""
    actor_opt, critic_opt = opts

    def init(state):
        base = state.base
        actor, critic = tanh_actor_from(base.actor), critic_from(base.critic)
        st = {
            "actor": actor,
            "a_opt": actor_opt.init(actor),
            "critic": critic,
            "critic_t": critic,
            "c_opt": critic_opt.init(critic),
        }
        if num_eval:
            evals = jax.vmap(tanh_actor_from)(state.eval_actors)
            st.update(evals=evals, e_opt=jax.vmap(actor_opt.init)(evals))
        return st

    return init


def eval_policies_step(st, loss, opt, keys, strengths, *shared):
    """One step of every evaluation actor on ``loss(actor, key, strength, *shared)``."""

    def one(p, o, k, strength):
        g, value = jax.grad(loss, has_aux=True)(p, k, strength, *shared)
        p, o = adam_step(opt, g, o, p)
        return p, o, value

    evals, e_opt, values = jax.vmap(one)(st["evals"], st["e_opt"], keys, strengths)
    return {**st, "evals": evals, "e_opt": e_opt}, values


def tanh_actor_critic(cfg, eval_strengths, shared, target_loss, eval_loss, target_strength):
    """AWAC's and CRR's update: the critic step, then the target policy's on
    ``target_loss(actor, key, strength, *shared(st, batch))`` against the updated critic, the
    target critics' soft update, and every evaluation policy's step on ``eval_loss`` (same
    arguments)."""
    actor_opt, critic_opt = optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)
    critic_step = policy_sample_critic_step(cfg, critic_opt)
    strengths = jnp.asarray(eval_strengths, jnp.float32)
    num_eval = len(eval_strengths)

    def update(st, b: Batch, key, step):
        k_critic, k_actor = jax.random.split(key)
        st, critic_loss = critic_step(st, b, k_critic)
        args = shared(st, b)
        g, actor_loss = jax.grad(target_loss, has_aux=True)(
            st["actor"], k_actor, target_strength, *args
        )
        actor, a_opt = adam_step(actor_opt, g, st["a_opt"], st["actor"])
        st = {**st, "actor": actor, "a_opt": a_opt}
        st["critic_t"] = polyak(st["critic_t"], st["critic"], cfg.tau)
        m = {"critic_loss": critic_loss, "actor_loss": actor_loss}
        if num_eval:
            keys = eval_keys(key, num_eval)
            st, m["eval_actor_loss"] = eval_policies_step(
                st, eval_loss, actor_opt, keys, strengths, *args
            )
        return st, m

    return update, actor_critic_init(num_eval, (actor_opt, critic_opt))


def make_awac(cfg, eval_strengths, hoist):
    def shared(st, b):
        return st["critic"], b, data_action_terms(b.actions)

    def target_loss(p, key, lmbda, critic, b, terms):
        mean, log_std = tanh_gaussian(p, b.observations)
        # a~ only enters the stopped weights: no gradient through it.
        noise = jax.random.normal(key, mean.shape)
        a_tilde = jax.lax.stop_gradient(jnp.tanh(mean + jnp.exp(log_std) * noise))
        q = critics_at(critic, b.observations, hoist)(jnp.stack([b.actions, a_tilde])).min(0)
        w = jax.lax.stop_gradient(jnp.minimum(jnp.exp((q[0] - q[1]) / lmbda), cfg.max_weight))
        value = -(w * tanh_log_prob(mean, log_std, terms)).mean()
        return value, value

    def eval_loss(p, key, lmbda, critic, b, terms):
        mean, log_std = tanh_gaussian(p, b.observations)
        a_hat = jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape))
        q_bar = jnp.minimum(critics(critic, b.observations, a_hat).mean(0), cfg.eval_q_clip)
        value = (-q_bar - lmbda * tanh_log_prob(mean, log_std, terms)).mean()
        return value, value

    return tanh_actor_critic(cfg, eval_strengths, shared, target_loss, eval_loss, cfg.lambda_target)


def make_crr(cfg, eval_strengths, hoist):
    def shared(st, b):
        q_of = critics_at(st["critic"], b.observations, hoist)
        # Q of the data actions: the same for the target and every evaluation policy.
        return q_of, q_of(b.actions[None]).min(0)[0], b, data_action_terms(b.actions)

    def loss(p, key, beta, q_of, q_data, b, terms):
        mean, log_std = tanh_gaussian(p, b.observations)
        noise = jax.random.normal(key, (cfg.num_samples, *mean.shape))
        # The samples only enter the stopped weights: no gradient through them.
        samples = jax.lax.stop_gradient(jnp.tanh(mean + jnp.exp(log_std) * noise))
        value = q_of(samples).min(0).mean(0)
        w = jax.lax.stop_gradient(jnp.minimum(jnp.exp((q_data - value) / beta), cfg.max_weight))
        out = -(w * tanh_log_prob(mean, log_std, terms)).mean()
        return out, out

    return tanh_actor_critic(cfg, eval_strengths, shared, loss, loss, cfg.beta_target)


def make_iql(cfg, eval_strengths, hoist):
    decay = cfg.decay_steps or 1_000_000  # mcep's default horizon when the run's is unknown
    actor_opt = optax.chain(
        optax.scale_by_adam(),
        optax.scale_by_schedule(optax.cosine_decay_schedule(-cfg.actor_lr, decay)),
    )
    critic_opt, value_opt = optax.adam(cfg.critic_lr), optax.adam(cfg.value_lr)
    strengths = jnp.asarray(eval_strengths, jnp.float32)
    num_eval = len(eval_strengths)

    def v_of(v, s):
        return (relu_trunk(v[:-1], s) @ v[-1]["w"] + v[-1]["b"])[:, 0]

    def actor_loss(p, key, beta, adv, b):
        mean = jnp.tanh(relu_trunk(p["trunk"], b.observations) @ p["head"]["w"] + p["head"]["b"])
        log_std = jnp.clip(p["log_std"], -5.0, 2.0)
        w = jnp.minimum(jnp.exp(beta * adv), cfg.max_weight)
        z = (b.actions - mean) * jnp.exp(-log_std)
        logp = jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI, axis=-1)
        out = -(w * logp).mean()
        return out, out

    def update(st, b: Batch, key, step):
        s = b.observations
        q_t = critics(st["critic_t"], s, b.actions).min(0)

        def value_loss(v):
            diff = q_t - v_of(v, s)
            out = (jnp.where(diff > 0, cfg.expectile, 1.0 - cfg.expectile) * diff**2).mean()
            return out, out

        g, v_loss = jax.grad(value_loss, has_aux=True)(st["value"])
        value, v_opt = adam_step(value_opt, g, st["v_opt"], st["value"])
        y = b.rewards + cfg.discount * (1.0 - b.dones) * v_of(value, b.next_observations)

        def critic_loss(c):
            out = ((critics(c, s, b.actions) - y) ** 2).mean(axis=1).sum()
            return out, out

        g, c_loss = jax.grad(critic_loss, has_aux=True)(st["critic"])
        critic, c_opt = adam_step(critic_opt, g, st["c_opt"], st["critic"])
        critic_t = polyak(st["critic_t"], critic, cfg.tau)
        # The advantage: the same for the target and every evaluation policy.
        adv = critics(critic_t, s, b.actions).min(0) - v_of(value, s)
        g, a_loss = jax.grad(actor_loss, has_aux=True)(st["actor"], key, cfg.beta_target, adv, b)
        actor, a_opt = adam_step(actor_opt, g, st["a_opt"], st["actor"])
        st = {**st, "value": value, "v_opt": v_opt, "critic": critic, "c_opt": c_opt,
              "critic_t": critic_t, "actor": actor, "a_opt": a_opt}  # fmt: skip
        m = {"critic_loss": c_loss, "value_loss": v_loss, "actor_loss": a_loss}
        if num_eval:
            keys = eval_keys(key, num_eval)  # unused by the loss, as in mcep
            st, m["eval_actor_loss"] = eval_policies_step(
                st, actor_loss, actor_opt, keys, strengths, adv, b
            )
        return st, m

    def gaussian_actor_from(flax_params):
        p = flax_params["params"]
        return {
            "trunk": layers_of(p["MLP_0"], ["Dense_0", "Dense_1"]),
            "head": {"w": p["Dense_0"]["kernel"], "b": p["Dense_0"]["bias"]},
            "log_std": p["log_std"],
        }

    def init(state):
        base = state.base
        actor, critic = gaussian_actor_from(base.actor), critic_from(base.critic)
        value = layers_of(base.value["params"], ["Dense_0", "Dense_1", "Dense_2"])
        st = {"actor": actor, "a_opt": actor_opt.init(actor), "critic": critic,
              "critic_t": critic, "c_opt": critic_opt.init(critic), "value": value,
              "v_opt": value_opt.init(value)}  # fmt: skip
        if num_eval:
            evals = jax.vmap(gaussian_actor_from)(state.eval_actors)
            st.update(evals=evals, e_opt=jax.vmap(actor_opt.init)(evals))
        return st

    return update, init


def make_cql(cfg, eval_strengths, hoist):
    actor_opt, critic_opt = optax.adam(cfg.actor_lr), optax.adam(cfg.critic_lr)
    alpha_opt = optax.adam(cfg.actor_lr)
    n, temp = cfg.num_samples, cfg.temperature
    target_entropy = -ACT if cfg.target_entropy is None else cfg.target_entropy

    def update(st, b: Batch, key, step):
        s, s2 = b.observations, b.next_observations
        k_critic, k_actor = jax.random.split(key)
        k_next, k_rand, k_curr, k_next_pi = jax.random.split(k_critic, 4)
        # The actor's forward on s, once: for its own loss and for the critic's proposals.
        (mean, log_std), pullback = jax.vjp(lambda p: tanh_gaussian(p, s), st["actor"])
        mean_n, log_std_n = tanh_gaussian(st["actor"], s2)
        next_a, _ = tanh_sample(mean_n, log_std_n, jax.random.normal(k_next, mean.shape))
        next_q = critics(st["critic_t"], s2, next_a).min(0)
        y = b.rewards + cfg.discount * (1.0 - b.dones) * next_q

        def sets(m, ls, k):
            return tanh_sample(m, ls, jax.random.normal(k, (n, *m.shape)))

        uniform = jax.random.uniform(k_rand, (n, *b.actions.shape), minval=-1.0, maxval=1.0)
        curr, curr_logp = sets(mean, log_std, k_curr)
        next_pi, next_pi_logp = sets(mean_n, log_std_n, k_next_pi)
        proposals = jnp.concatenate([uniform, curr, next_pi])
        log_density = jnp.concatenate(
            [jnp.full((n, BATCH), ACT * jnp.log(0.5)), curr_logp, next_pi_logp]
        )

        def critic_loss(c):
            if hoist:  # the data actions and the 3n proposals in one call
                q_all = critics_at(c, s, True)(jnp.concatenate([b.actions[None], proposals]))
                q, q_ood = q_all[:, 0], q_all[:, 1:]
            else:
                q, q_ood = critics(c, s, b.actions), critics_at(c, s, False)(proposals)
            td = jnp.mean((q - y) ** 2, axis=-1)
            lse = temp * jax.nn.logsumexp((q_ood - log_density) / temp, axis=-2)
            gap = (lse - q).mean(-1)
            out = jnp.sum(td + cfg.min_q_weight * gap)
            return out, out

        g, c_loss = jax.grad(critic_loss, has_aux=True)(st["critic"])
        critic, c_opt = adam_step(critic_opt, g, st["c_opt"], st["critic"])
        alpha = jnp.exp(st["log_alpha"])

        def actor_obj(dist_out):
            action, logp = tanh_sample(*dist_out, jax.random.normal(k_actor, mean.shape))
            out = (alpha * logp - critics(st["critic"], s, action).min(0)).mean()
            return out, (out, logp)

        g_dist, (a_loss, logp) = jax.grad(actor_obj, has_aux=True)((mean, log_std))
        actor, a_opt = adam_step(actor_opt, pullback(g_dist)[0], st["a_opt"], st["actor"])
        g_alpha = -(logp + target_entropy).mean()
        log_alpha, al_opt = adam_step(alpha_opt, g_alpha, st["al_opt"], st["log_alpha"])
        st = {"actor": actor, "a_opt": a_opt, "critic": critic, "c_opt": c_opt,
              "critic_t": polyak(st["critic_t"], critic, cfg.tau), "log_alpha": log_alpha,
              "al_opt": al_opt}  # fmt: skip
        return st, {"critic_loss": c_loss, "actor_loss": a_loss, "alpha": jnp.exp(log_alpha)}

    def init(state):
        st = actor_critic_init(0, (actor_opt, critic_opt))(state)
        return {**st, "log_alpha": state.base.log_alpha, "al_opt": alpha_opt.init(jnp.zeros(()))}

    return update, init


MAKERS = {"awac": make_awac, "iql": make_iql, "crr": make_crr, "cql": make_cql}


def fused(algo: str, hoist: bool = True):
    """(update, init, mcep agent) of ``algo`` ("awac", "awac-mcep", ...) at mcep's defaults."""
    cfg = default_config(algo)
    agent = build_agent(algo, cfg)
    update, init = MAKERS[algo.removesuffix("-mcep")](cfg, agent.eval_strengths, hoist)
    return update, init, agent


# ---------------------------------------------------------------------------------------------
# timing and the check


def fused_chunk(update, chunk: int):
    """jit(run)(st, data, seed_key, start): ``chunk`` updates in one scan, batches drawn as
    mcep's engine draws them (fold_in(seed key, step), uniform indices)."""

    def step(carry, i):
        st, data, seed_key = carry
        k_sample, k_update = jax.random.split(jax.random.fold_in(seed_key, i))
        idx = jax.random.randint(k_sample, (BATCH,), 0, data[0].shape[0])
        st, m = update(st, Batch(*(x[idx] for x in data)), k_update, i)
        return (st, data, seed_key), m

    @jax.jit
    def run(st, data, seed_key, start):
        (st, *_), m = jax.lax.scan(step, (st, data, seed_key), start + jnp.arange(chunk))
        return st, m

    return run


def measure_fused(algo: str, hoist: bool, steps: int, chunk: int) -> dict:
    update, init, agent = fused(algo, hoist)
    data = tuple(jax.device_put(x) for x in synthetic_data(1_000_000, OBS, ACT))
    key = jax.random.PRNGKey(0)
    st = init(agent.init(key, Spec(OBS, ACT)))
    run = fused_chunk(update, chunk)
    t0 = time.perf_counter()
    compiled = run.lower(st, data, key, np.int32(0)).compile()
    compile_s = time.perf_counter() - t0
    st, m = compiled(st, data, key, np.int32(0))
    jax.block_until_ready(m)
    n = max(1, -(-steps // chunk))
    t0 = time.perf_counter()
    for c in range(n):
        st, m = compiled(st, data, key, np.int32((c + 1) * chunk))
    jax.block_until_ready((st, m))
    return {"updates_per_s": n * chunk / (time.perf_counter() - t0), "compile_s": compile_s}


def check(algo: str, updates: int = 3, hoist: bool = True) -> dict:
    """Largest relative difference of every loss over ``updates`` updates of mcep and of the
    fused update from the same state, batches and keys."""
    update, init, agent = fused(algo, hoist)
    data = synthetic_data(4096, OBS, ACT)
    key = jax.random.PRNGKey(1)
    state = agent.init(key, Spec(OBS, ACT))
    st = init(state)
    mcep_step, fused_step = jax.jit(agent.update), jax.jit(update)
    worst: dict[str, float] = {}
    for i in range(updates):
        k_sample, k_update = jax.random.split(jax.random.fold_in(key, i))
        idx = np.asarray(jax.random.randint(k_sample, (BATCH,), 0, data[0].shape[0]))
        batch = Batch(*(jnp.asarray(x[idx]) for x in data))
        state, m_mcep = mcep_step(state, batch, k_update, np.int32(i))
        st, m_fused = fused_step(st, batch, k_update, np.int32(i))
        for k, v in m_fused.items():
            ref = np.asarray(m_mcep[k], np.float64)
            rel = np.max(np.abs(np.asarray(v, np.float64) - ref) / np.maximum(np.abs(ref), 1e-6))
            worst[k] = max(worst.get(k, 0.0), float(rel))
    return worst


def flops(algo: str, hoist: bool) -> dict:
    """XLA's FLOP count of one compiled update, mcep's and the fused one (a cond counts its
    larger branch)."""
    update, init, agent = fused(algo, hoist)
    state = agent.init(jax.random.PRNGKey(0), Spec(OBS, ACT))
    batch = Batch(*(jnp.asarray(x) for x in synthetic_data(BATCH, OBS, ACT)))
    key, step = jax.random.PRNGKey(1), np.int32(0)

    def count(fn, st):
        return jax.jit(fn).lower(st, batch, key, step).compile().cost_analysis()["flops"]

    return {"mcep": count(agent.update, state), "fused": count(update, init(state))}


ALGOS = ("awac", "awac-mcep", "iql", "iql-mcep", "crr", "crr-mcep", "cql")
NO_HOIST = ("awac", "awac-mcep", "crr", "crr-mcep", "cql")  # several action sets per state
CHANGED = ("iql-mcep", "crr-mcep")  # what --old-src measures: the algorithms this work sped up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=300, help="timed updates per contender")
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    ap.add_argument("--check", action="store_true", help="compare losses instead of timing")
    ap.add_argument("--old-src", help="another checkout's src/ to measure beside this one")
    args = ap.parse_args()
    if args.check:
        out = {a: {"loss_rel_diff": check(a), "flops": flops(a, True)} for a in args.algos}
        for a in args.algos:
            if a in NO_HOIST:
                out[a]["flops_no_hoist"] = flops(a, False)["fused"]
        print(json.dumps(out))
        return

    contenders = {}
    for algo in args.algos:
        contenders[f"fused {algo}"] = lambda a=algo: measure_fused(a, True, args.steps, args.chunk)
        if algo in NO_HOIST:
            contenders[f"fused {algo}, no hoist"] = lambda a=algo: measure_fused(
                a, False, args.steps, args.chunk
            )
        contenders[f"mcep {algo}"] = lambda a=algo: measure_mcep(a, args.steps, args.chunk)
        if args.old_src and algo in CHANGED:
            contenders[f"old {algo}"] = lambda a=algo: measure_other_checkout(
                args.old_src, a, args.steps, args.chunk
            )
    rounds, med = alternate(contenders, args.rounds)
    ratios = {f"mcep_{a}_over_fused": med[f"mcep {a}"] / med[f"fused {a}"] for a in args.algos}
    for a in args.algos:
        if a in NO_HOIST:
            ratios[f"mcep_{a}_over_fused_no_hoist"] = med[f"mcep {a}"] / med[f"fused {a}, no hoist"]
            ratios[f"fused_{a}_hoist_speedup"] = med[f"fused {a}"] / med[f"fused {a}, no hoist"]
        if f"old {a}" in med:
            ratios[f"mcep_{a}_speedup_vs_old"] = med[f"mcep {a}"] / med[f"old {a}"]
    sizes = {"batch": BATCH, "hidden": [HID, HID], "obs_dim": OBS, "act_dim": ACT}
    out = {"updates_per_s_median": med, "ratios": ratios, "rounds": rounds}
    out["setup"] = {
        **sizes,
        "transitions": 1_000_000,
        "eval_policies": 1,
        "steps_per_round": args.steps,
        "chunk": args.chunk,
        "old_src": args.old_src,
    }
    machine = {"device": jax.devices()[0].platform, "jax": jax.__version__}
    out["machine"] = {**machine, "load_average_at_end": os.getloadavg()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
