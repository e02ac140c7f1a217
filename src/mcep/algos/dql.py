"""Diffusion Q-learning (Wang, Hunt & Zhou, 2023) as its public code runs it.

Target policy: a conditional diffusion model over actions (T = 5 denoising steps, VP beta
schedule, epsilon prediction, x0 clipped to the action range). Its loss is

    BC (epsilon MSE at a uniform t)  +  eta * ( -Q_i(s, a_pi) / stop_grad(mean|Q_j(s, a_pi)|) )

with a_pi drawn through the whole reverse chain (gradients flow through it), i a random one of
the two critics and j the other. The TD target bootstraps from an EMA copy of the actor; at
deployment the policy samples 50 actions and picks one by softmax over min target-Q.

DQL-MCEP (paper eqs. 9-10; no public code): a second diffusion actor with the same loss at
eta^e = 2.5, trained on the same critic, never used in the TD target. Only ``policy_loss`` and
the two strengths are needed for that; the plug-in (``mcep.mcep``) does the rest.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mcep.algos.actors import SpecBound
from mcep.algos.base import (
    Algorithm,
    Batch,
    Params,
    RunFacts,
    Spec,
    every_step,
    gradient_step,
    init_actor_critic,
    soft_update,
)
from mcep.nets import (
    MISH_CRITICS,
    DiffusionNoiseNet,
    MishCriticEnsemble,
    mish,
    sinusoidal_embedding,
)

MAX_ACTION = 1.0  # the default action bound (D4RL locomotion); a run uses its spec's


@dataclass(frozen=True)
class DQLConfig:
    """DQL: Diffusion-QL hyper-parameters (defaults: the public code, MuJoCo locomotion)."""

    eta_target: float = 1.0
    """eta: weight of the target policy's Q term against its BC loss (larger = milder)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the diffusion actor (and, unless overridden, evaluation policies)."""
    critic_lr: float = 3e-4
    """Adam lr of the twin critics."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer sizes of the noise network and of each critic (Mish)."""
    t_dim: int = 16
    """Size of the sinusoidal time embedding."""
    timesteps: int = 5
    """Number of diffusion steps T."""
    beta_min: float = 0.1
    """VP schedule: beta_min."""
    beta_max: float = 10.0
    """VP schedule: beta_max."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Soft-update rate of the target critics."""
    ema_decay: float = 0.995
    """Decay of the EMA actor that feeds the TD target."""
    ema_start: int = 1000
    """EMA actor frozen before this update."""
    ema_every: int = 5
    """Updates between EMA actor steps."""
    max_q_backup: bool = False
    """TD target: max over ``backup_samples`` EMA-actor actions (the public code's antmaze
    setting) instead of one."""
    backup_samples: int = 10
    """Actions per next state for the max-Q backup."""
    grad_norm: float | None = None
    """Clip of the global gradient norm of the critic and actor updates (<= 0: none). Default:
    the public code's value for the task the dataset's name spells, else 1.0 (recorded
    resolved)."""
    eval_selection: Literal["softmax", "argmax", "sample"] = "softmax"
    """Deployment: pick among ``eval_candidates`` sampled actions by softmax (or argmax) over
    min target-Q, or just take one sample ("sample")."""
    eval_candidates: int = 50
    """Sampled actions per state for Q-based selection."""
    eval_temperature: float = 1.0
    """Temperature of the softmax over Q."""
    normalize_states: bool = False
    """Standardise observations with the dataset's mean and std (the public code does not)."""

    def resolved(self, facts: RunFacts) -> DQLConfig:
        if self.grad_norm is not None:
            return self
        return dataclasses.replace(self, grad_norm=grad_norm_for(facts.dataset))


@dataclass(frozen=True)
class DQLMCEPConfig(DQLConfig):
    """DQL-MCEP: DQL's target policy and critic, plus diffusion evaluation policies with the
    same loss at milder etas (no public DQL-MCEP code exists)."""

    eta_eval: tuple[float, ...] = (2.5,)
    """eta of each evaluation policy, all trained at once against the one critic."""
    eval_actor_lr: float | None = None
    """Adam learning rate of the evaluation policies (default: actor_lr; recorded resolved)."""
    eval_init_from_target: bool = False
    """Evaluation policies start from the target policy's initial weights (as the MCEP
    authors' AWAC code does) instead of their own random init."""


# The public code's per-task gradient-norm clip ("gn"); the fallback is its class default.
GRAD_NORM: dict[str, float] = {
    "halfcheetah-medium": 9.0,
    "hopper-medium": 9.0,
    "walker2d-medium": 1.0,
    "halfcheetah-medium-replay": 2.0,
    "hopper-medium-replay": 4.0,
    "walker2d-medium-replay": 4.0,
    "halfcheetah-medium-expert": 7.0,
    "hopper-medium-expert": 5.0,
    "walker2d-medium-expert": 5.0,
}
DEFAULT_GRAD_NORM = 1.0


def grad_norm_for(dataset: str) -> float:
    """GRAD_NORM's entry for the task a dataset name spells (hopper-medium-v2.hdf5,
    mujoco/hopper/medium-v0, ...), else DEFAULT_GRAD_NORM."""
    name = dataset.lower().replace("_", "-").replace("/", "-")
    for family in ("halfcheetah", "hopper", "walker2d"):
        if family in name:
            for level in ("medium-replay", "medium-expert", "medium"):
                if re.search(rf"{family}.*{level}", name):
                    return GRAD_NORM[f"{family}-{level}"]
    return DEFAULT_GRAD_NORM


# ---------------------------------------------------------------------------------------------
# the diffusion model, as pure functions of the noise network


class Schedule(NamedTuple):
    """Per-step constants of q(x_t | x_0) and of the posterior q(x_{t-1} | x_t, x_0)."""

    betas: jax.Array
    alphas_cumprod: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    sqrt_recip_alphas_cumprod: jax.Array
    sqrt_recipm1_alphas_cumprod: jax.Array
    posterior_log_variance: jax.Array
    posterior_mean_coef1: jax.Array
    posterior_mean_coef2: jax.Array


def vp_beta_schedule(timesteps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> np.ndarray:
    """beta_t = 1 - exp(-b_min/T - (b_max - b_min)(2t - 1) / (2 T^2)), t = 1..T (discrete VP)."""
    t = np.arange(1, timesteps + 1, dtype=np.float64)
    T = float(timesteps)
    alpha = np.exp(-beta_min / T - 0.5 * (beta_max - beta_min) * (2 * t - 1) / T**2)
    return 1.0 - alpha


def make_schedule(timesteps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> Schedule:
    betas = vp_beta_schedule(timesteps, beta_min, beta_max)
    alphas = 1.0 - betas
    ac = np.cumprod(alphas)
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
    arrays = (
        betas,
        ac,
        np.sqrt(ac),
        np.sqrt(1.0 - ac),
        np.sqrt(1.0 / ac),
        np.sqrt(1.0 / ac - 1.0),
        # The posterior variance is 0 at t = 0; that step adds no noise anyway.
        np.log(np.maximum(post_var, 1e-20)),
        betas * np.sqrt(ac_prev) / (1.0 - ac),
        (1.0 - ac_prev) * np.sqrt(alphas) / (1.0 - ac),
    )
    return Schedule(*(jnp.asarray(a, jnp.float32) for a in arrays))


def q_sample(sched: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) noise."""
    return (
        sched.sqrt_alphas_cumprod[t][:, None] * x0
        + sched.sqrt_one_minus_alphas_cumprod[t][:, None] * noise
    )


# ---------------------------------------------------------------------------------------------
# the networks as plain functions of their Flax parameter trees (mcep.nets builds and inits
# them; checkpoints keep that layout). Written out, the update can share what repeats: the
# noise net's first layer is [x_t, time features, s] @ W + b, so its observation part
# s @ W_s + b is the same on all six passes of a policy loss (the BC pass and the five chain
# steps) and its time part has only T distinct values; both are computed once per loss.


def _dense(layer: Params, x: jax.Array) -> jax.Array:
    return x @ layer["kernel"] + layer["bias"]


def _in_order(layers: Params) -> list[Params]:
    """A TorchMLP's layers {"TorchDense_0": ..., "TorchDense_1": ...} in order."""
    return [layers[k] for k in sorted(layers, key=lambda k: int(k.rsplit("_", 1)[1]))]


def _mlp(layers: list[Params], x: jax.Array) -> jax.Array:
    """Dense layers with Mish between them (none after the last), as nets.TorchMLP."""
    for k, layer in enumerate(layers):
        x = _dense(layer, x)
        if k + 1 < len(layers):
            x = mish(x)
    return x


EpsFn = Callable[[jax.Array, "int | jax.Array"], jax.Array]  # (x_t, t) -> predicted noise


def conditioned_noise_net(params: Params, obs: jax.Array, timesteps: int) -> EpsFn:
    """eps(x_t, t) of a nets.DiffusionNoiseNet for the states ``obs``, t a Python int (one
    step for every row) or a (B,) array of steps in [0, timesteps).

    The same function as the module, with the first layer's observation and time parts
    computed here once for every call of the returned function.
    """
    p = params["params"]
    first, *rest = _in_order(p["mid"])
    time_layers = _in_order(p["time_mlp"])
    act_dim, t_dim = p["final"]["bias"].shape[-1], time_layers[-1]["bias"].shape[-1]
    w = first["kernel"]
    w_x, w_t, w_s = w[:act_dim], w[act_dim : act_dim + t_dim], w[act_dim + t_dim :]
    temb = _mlp(time_layers, sinusoidal_embedding(jnp.arange(timesteps), t_dim))  # (T, t_dim)
    by_step = temb @ w_t  # (T, H)
    by_obs = obs @ w_s + first["bias"]  # (B, H)

    def eps(x: jax.Array, t) -> jax.Array:
        h = mish(x @ w_x + by_obs + by_step[t])
        for layer in rest:
            h = mish(_dense(layer, h))
        return _dense(p["final"], h)

    return eps


def critic_member(layers: list[Params], obs: jax.Array, actions: jax.Array) -> jax.Array:
    """Q(s, a) of one nets.MishCritic, (B,)."""
    return _mlp(layers, jnp.concatenate([obs, actions], axis=-1))[..., 0]


def critic_members(critic_params: Params) -> list[Params]:
    """The layers of a nets.MishCriticEnsemble, each with the critics on a leading axis."""
    return _in_order(critic_params["params"][MISH_CRITICS]["TorchMLP_0"])


def critic_values(critic_params: Params, obs: jax.Array, actions: jax.Array) -> jax.Array:
    """Q_i(s, a) of both critics of a nets.MishCriticEnsemble, (2, B)."""
    return jax.vmap(critic_member, in_axes=(0, None, None))(
        critic_members(critic_params), obs, actions
    )


def epsilon_loss(
    eps: EpsFn,
    sched: Schedule,
    actions: jax.Array,
    t: jax.Array,
    noise: jax.Array,
) -> jax.Array:
    """The behaviour-cloning term: mean ||noise - eps_theta(x_t, t, s)||^2, x_t = q_sample."""
    pred = eps(q_sample(sched, actions, t, noise), t)
    return jnp.mean((pred - noise) ** 2)


def reverse_sample(
    eps: EpsFn, sched: Schedule, noise: jax.Array, max_action: float = MAX_ACTION
) -> jax.Array:
    """a ~ pi(.|s) by the full reverse chain x_T -> x_0; differentiable in the net's params.

    ``noise`` (T + 1, B, act_dim) holds standard normals: noise[0] is x_T, noise[i + 1] the
    noise added on the step from i (none on the last step, i = 0).
    """
    # Unrolled (T = 5). Differentiated through, a scan of the same steps was measured at ~32 ms
    # per actor step against ~25 ms unrolled (the scan's backward pass stacks each step's
    # residuals and XLA cannot fuse across its iterations); the price is a longer compile.
    x = noise[0]
    for i in range(sched.betas.shape[0] - 1, -1, -1):
        x0 = sched.sqrt_recip_alphas_cumprod[i] * x - sched.sqrt_recipm1_alphas_cumprod[i] * eps(
            x, i
        )
        x0 = jnp.clip(x0, -max_action, max_action)
        x = sched.posterior_mean_coef1[i] * x0 + sched.posterior_mean_coef2[i] * x
        if i > 0:
            x = x + jnp.exp(0.5 * sched.posterior_log_variance[i]) * noise[i + 1]
    return jnp.clip(x, -max_action, max_action)


# ---------------------------------------------------------------------------------------------
# the algorithm


def next_state_value(
    q_fn: Callable[[jax.Array, jax.Array], jax.Array],
    sample_fn: Callable[[jax.Array, jax.Array], jax.Array],
    next_obs: jax.Array,
    key: jax.Array,
    samples: int = 1,
) -> jax.Array:
    """min_i Q'_i(s', a'), a' = sample_fn(s'); with ``samples`` > 1 the max-Q backup
    min_i max_k Q'_i(s', a'_k) over that many actions per state. q_fn gives (2, B)."""
    if samples == 1:
        return q_fn(next_obs, sample_fn(next_obs, key)).min(axis=0)
    rep = jnp.repeat(next_obs, samples, axis=0)  # s'_0 k times, then s'_1, ...
    q = q_fn(rep, sample_fn(rep, key)).reshape(-1, next_obs.shape[0], samples)
    return q.max(axis=-1).min(axis=0)


def policy_loss_randomness(
    key: jax.Array, timesteps: int, n: int, act_dim: int
) -> tuple[jax.Array, jax.Array]:
    """All of the policy loss's randomness from one draw, since every PRNG call costs a few
    hundred XLA ops and they dominated compile time: z (T + 2, n, act_dim) standard normals
    (z[0] the BC noise, z[1:] the reverse chain's) and u (n + 1,) uniforms (u[:-1] pick the
    BC timesteps, u[-1] the critic), u = Phi(standard normal)."""
    flat = jax.random.normal(key, ((timesteps + 2) * n * act_dim + n + 1,))
    z = flat[: -(n + 1)].reshape(timesteps + 2, n, act_dim)
    return z, jax.scipy.special.ndtr(flat[-(n + 1) :])


class DQLState(NamedTuple):
    critic: Params
    critic_target: Params
    critic_opt: optax.OptState
    actor: Params
    actor_ema: Params
    actor_opt: optax.OptState


def _optimizer(lr: float, grad_norm: float) -> optax.GradientTransformation:
    opt = optax.adam(lr)
    if grad_norm > 0:
        opt = optax.chain(optax.clip_by_global_norm(grad_norm), opt)
    # One flat vector instead of leaf by leaf: the same update, a much smaller program.
    return optax.flatten(opt)


def make_dql(cfg: DQLConfig) -> Algorithm:
    eta_target = cfg.eta_target
    grad_norm = DEFAULT_GRAD_NORM if cfg.grad_norm is None else cfg.grad_norm
    actor_opt = _optimizer(cfg.actor_lr, grad_norm)
    critic_opt = _optimizer(cfg.critic_lr, grad_norm)
    noise_net = DiffusionNoiseNet(cfg.hidden, cfg.t_dim)
    critic_net = MishCriticEnsemble(cfg.hidden, num=2)
    sched = make_schedule(cfg.timesteps, cfg.beta_min, cfg.beta_max)
    bound = SpecBound(lambda spec: spec.max_action)  # x0 and the action clipped to [-it, it]

    def sample(actor_params: Params, obs: jax.Array, key: jax.Array) -> jax.Array:
        act_dim = actor_params["params"]["final"]["bias"].shape[-1]
        # All of the chain's Gaussian noise in one draw: every PRNG call costs compile time.
        noise = jax.random.normal(key, (cfg.timesteps + 1, obs.shape[0], act_dim))
        eps = conditioned_noise_net(actor_params, obs, cfg.timesteps)
        return reverse_sample(eps, sched, noise, bound.value)

    def init_actor(key: jax.Array, spec: Spec) -> Params:
        bound.bind(spec)
        return noise_net.init(
            key,
            jnp.zeros((1, spec.act_dim)),
            jnp.zeros((1,), jnp.int32),
            jnp.zeros((1, spec.obs_dim)),
        )

    def init(key: jax.Array, spec: Spec) -> DQLState:
        fields = init_actor_critic(key, spec, init_actor, critic_net, actor_opt, critic_opt)
        return DQLState(**fields, actor_ema=fields["actor"])

    def critic_loss(critic_params, state: DQLState, batch: Batch, key):
        next_v = next_state_value(
            lambda o, a: critic_values(state.critic_target, o, a),
            lambda o, k: sample(state.actor_ema, o, k),  # only the target policy's EMA
            batch.next_observations,
            key,
            cfg.backup_samples if cfg.max_q_backup else 1,
        )
        target = batch.rewards + cfg.discount * (1.0 - batch.dones) * next_v
        q = critic_values(critic_params, batch.observations, batch.actions)
        # Sum over the two critics of each one's mean squared TD error, as the public code.
        loss = jnp.mean((q - jax.lax.stop_gradient(target)) ** 2, axis=1).sum()
        return loss, {"critic_loss": loss, "q_mean": q[0].mean()}

    def policy_loss(actor_params, state: DQLState, batch: Batch, key, strength):
        z, u = policy_loss_randomness(key, cfg.timesteps, *batch.actions.shape)
        t = jnp.minimum(jnp.floor(u[:-1] * cfg.timesteps), cfg.timesteps - 1).astype(jnp.int32)
        obs = batch.observations
        eps = conditioned_noise_net(actor_params, obs, cfg.timesteps)
        bc = epsilon_loss(eps, sched, batch.actions, t, z[0])  # eq. 9's C
        a_pi = reverse_sample(eps, sched, z[1:], bound.value)
        # Critic i's Q is maximised and the other's |Q| normalises it. Each is evaluated alone
        # (its parameters picked by the traced index), so the gradient runs through critic i
        # only; through the ensemble, the other critic would be differentiated too, with a
        # zero cotangent.
        i = (u[-1] < 0.5).astype(jnp.int32)
        members = critic_members(state.critic)
        q_i = critic_member(jax.tree.map(lambda w: w[i], members), obs, a_pi)
        other = jax.tree.map(lambda w: w[1 - i], members)
        q_other = critic_member(other, obs, jax.lax.stop_gradient(a_pi))
        q_loss = -q_i.mean() / jax.lax.stop_gradient(jnp.abs(q_other).mean())
        loss = bc + strength * q_loss
        return loss, {"actor_loss": loss, "bc_loss": bc, "q_loss": q_loss}

    def update(state: DQLState, batch: Batch, key: jax.Array, step: jax.Array):
        k_critic, k_actor = jax.random.split(key)
        critic, c_opt, info = gradient_step(
            critic_loss, state.critic, critic_opt, state.critic_opt, state, batch, k_critic
        )
        state = state._replace(critic=critic, critic_opt=c_opt)
        actor, a_opt, pinfo = gradient_step(
            policy_loss, state.actor, actor_opt, state.actor_opt, state, batch, k_actor, eta_target
        )

        # ``step`` is shared by all vmapped seeds, so this stays a real branch.
        ema_due = (step >= cfg.ema_start) & (step % cfg.ema_every == 0)
        actor_ema = jax.lax.cond(
            ema_due,
            lambda ema: jax.tree.map(
                lambda e, a: cfg.ema_decay * e + (1.0 - cfg.ema_decay) * a, ema, actor
            ),
            lambda ema: ema,
            state.actor_ema,
        )
        critic_target = soft_update(state.critic_target, critic, cfg.tau)
        state = state._replace(
            actor=actor, actor_opt=a_opt, actor_ema=actor_ema, critic_target=critic_target
        )
        return state, {**info, "actor_loss": pinfo["actor_loss"]}

    def deploy_params(state: DQLState, actor: Params) -> Params:
        return {"actor": actor, "critic": state.critic_target}

    def act(params: Params, obs: jax.Array, key: jax.Array) -> jax.Array:
        if cfg.eval_selection == "sample":
            return sample(params["actor"], obs, key)
        n, batch = cfg.eval_candidates, obs.shape[0]
        k_sample, k_pick = jax.random.split(key)
        obs_rep = jnp.repeat(obs, n, axis=0)
        candidates = sample(params["actor"], obs_rep, k_sample)
        q = critic_values(params["critic"], obs_rep, candidates).min(axis=0).reshape(batch, n)
        if cfg.eval_selection == "argmax":
            idx = jnp.argmax(q, axis=-1)
        else:
            idx = jax.random.categorical(k_pick, q / cfg.eval_temperature, axis=-1)
        return candidates.reshape(batch, n, -1)[jnp.arange(batch), idx]

    return Algorithm(
        name="dql",
        strength_name="eta",
        target_strength=eta_target,
        milder="larger",
        init=init,
        update=update,
        init_actor=init_actor,
        actor_optimizer=actor_opt,
        make_actor_optimizer=lambda lr: _optimizer(lr, grad_norm),
        policy_loss=policy_loss,
        policy_update_due=every_step,
        target_actor=lambda state: state.actor,
        deploy_params=deploy_params,
        act=act,
        eval_init_from_target=getattr(cfg, "eval_init_from_target", False),  # DQL-MCEP only
        uses_state_normalization=cfg.normalize_states,
        # The target critics, as the public code's own selection in ``act`` uses them.
        critic_params=lambda state: state.critic_target,
        q_value=lambda critic, obs, actions: critic_values(critic, obs, actions).min(axis=0),
        # One raw draw of the reverse chain, without ``act``'s own Q-based pick.
        sample=lambda params, obs, key: sample(params["actor"], obs, key),
        config=cfg,
    )
