"""Soft Actor-Critic (Haarnoja et al. 2018, with automatic entropy tuning), used to make data.

Read top to bottom: config, networks, losses, the compiled update. Everything here is pure;
the online loop (env steps, replay buffer, checkpoints) lives in ``mcep.collect``.

Each environment step of the online loop takes one gradient step (``update``) and then samples
the next action with the *updated* actor (``act``). They are two compiled calls so that the
loop can start the update before it steps the environment and only then ask for the action
(``mcep.collect.sac_run``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


@dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (defaults: the D4RL data-making recipe)."""

    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actor and of each critic (ReLU)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    alpha_lr: float = 3e-4
    """Adam learning rate of the log-temperature."""
    batch_size: int = 256
    """Transitions per gradient step."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Soft target-update rate of the target critics."""
    init_alpha: float = 1.0
    """Initial entropy temperature alpha."""
    target_entropy: float | None = None
    """Entropy target; None means -act_dim."""


# ---------------------------------------------------------------- networks


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        return nn.Dense(self.out)(x)


class Actor(nn.Module):
    """Tanh-Gaussian policy: returns the pre-tanh mean and the clipped log-std."""

    hidden: tuple[int, ...]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.act_dim, name="net")(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class TwinCritic(nn.Module):
    """Two independent Q(s, a) networks; returns shape (2, batch)."""

    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, obs: jax.Array, act: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, act], axis=-1)
        q1 = MLP(self.hidden, 1, name="q1")(x)[..., 0]
        q2 = MLP(self.hidden, 1, name="q2")(x)[..., 0]
        return jnp.stack([q1, q2])


class ActionBounds(NamedTuple):
    scale: jax.Array  # (act_dim,) (high - low) / 2
    bias: jax.Array  # (act_dim,) (high + low) / 2


def bounds_from_box(low: np.ndarray, high: np.ndarray) -> ActionBounds:
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
    return ActionBounds(jnp.asarray((high - low) / 2), jnp.asarray((high + low) / 2))


def squash(mean: jax.Array, log_std: jax.Array, eps: jax.Array, bounds: ActionBounds):
    """Reparameterised tanh-Gaussian sample in env units and its log-density."""
    std = jnp.exp(log_std)
    u = mean + std * eps
    logp_u = -0.5 * (eps**2 + jnp.log(2 * jnp.pi)) - log_std
    # log(1 - tanh(u)^2), written stably
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    logp = jnp.sum(logp_u - log_det - jnp.log(bounds.scale), axis=-1)
    return jnp.tanh(u) * bounds.scale + bounds.bias, logp


# ---------------------------------------------------------------- state


class SACState(NamedTuple):
    actor: Any
    critic: Any
    target_critic: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    key: jax.Array
    step: jax.Array


class SAC(NamedTuple):
    """The pure functions of one SAC instance (shapes and hyper-parameters bound)."""

    config: SACConfig
    obs_dim: int
    act_dim: int
    bounds: ActionBounds
    actor_net: Actor
    critic_net: TwinCritic
    actor_tx: optax.GradientTransformation
    critic_tx: optax.GradientTransformation
    alpha_tx: optax.GradientTransformation
    target_entropy: float


def make_sac(config: SACConfig, obs_dim: int, act_low: np.ndarray, act_high: np.ndarray) -> SAC:
    act_dim = int(np.asarray(act_low).shape[0])
    target_entropy = -float(act_dim) if config.target_entropy is None else config.target_entropy
    return SAC(
        config=config,
        obs_dim=obs_dim,
        act_dim=act_dim,
        bounds=bounds_from_box(act_low, act_high),
        actor_net=Actor(tuple(config.hidden), act_dim),
        critic_net=TwinCritic(tuple(config.hidden)),
        actor_tx=optax.adam(config.actor_lr),
        critic_tx=optax.adam(config.critic_lr),
        alpha_tx=optax.adam(config.alpha_lr),
        target_entropy=target_entropy,
    )


def init(sac: SAC, key: jax.Array) -> SACState:
    k_actor, k_critic, key = jax.random.split(key, 3)
    obs = jnp.zeros((1, sac.obs_dim), jnp.float32)
    act = jnp.zeros((1, sac.act_dim), jnp.float32)
    actor = sac.actor_net.init(k_actor, obs)
    critic = sac.critic_net.init(k_critic, obs, act)
    log_alpha = jnp.asarray(np.log(sac.config.init_alpha), jnp.float32)
    return SACState(
        actor=actor,
        critic=critic,
        target_critic=jax.tree_util.tree_map(jnp.copy, critic),
        log_alpha=log_alpha,
        actor_opt=sac.actor_tx.init(actor),
        critic_opt=sac.critic_tx.init(critic),
        alpha_opt=sac.alpha_tx.init(log_alpha),
        key=key,
        step=jnp.zeros((), jnp.int32),
    )


def sample_action(sac: SAC, actor_params, obs: jax.Array, key: jax.Array):
    mean, log_std = sac.actor_net.apply(actor_params, obs)
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    return squash(mean, log_std, eps, sac.bounds)


# ---------------------------------------------------------------- losses


def critic_loss(sac: SAC, critic_params, state: SACState, batch: dict, key: jax.Array):
    """Soft Bellman error of both critics (SAC eq. 5 with the clipped double-Q target)."""
    next_act, next_logp = sample_action(sac, state.actor, batch["next_observations"], key)
    next_q = sac.critic_net.apply(state.target_critic, batch["next_observations"], next_act)
    alpha = jnp.exp(state.log_alpha)
    soft_v = jnp.min(next_q, axis=0) - alpha * next_logp
    target = batch["rewards"] + sac.config.discount * (1.0 - batch["terminals"]) * soft_v
    target = jax.lax.stop_gradient(target)
    q = sac.critic_net.apply(critic_params, batch["observations"], batch["actions"])
    loss = jnp.mean(jnp.sum((q - target[None]) ** 2, axis=0)) * 0.5
    return loss, {"critic_loss": loss, "q_mean": jnp.mean(q)}


def actor_loss(sac: SAC, actor_params, critic_params, log_alpha, obs: jax.Array, key):
    """E[alpha * log pi(a|s) - min_i Q_i(s, a)], a ~ pi(s) reparameterised (SAC eq. 7)."""
    act, logp = sample_action(sac, actor_params, obs, key)
    q = jnp.min(sac.critic_net.apply(critic_params, obs, act), axis=0)
    loss = jnp.mean(jnp.exp(log_alpha) * logp - q)
    return loss, {"actor_loss": loss, "entropy": -jnp.mean(logp), "logp": logp}


def alpha_loss(sac: SAC, log_alpha, logp: jax.Array):
    """Temperature objective: -log_alpha * (log pi + target_entropy) (SAC v2 eq. 18)."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + sac.target_entropy))


# ---------------------------------------------------------------- update


def update(sac: SAC, state: SACState, batch: dict) -> tuple[SACState, dict]:
    """One SAC step: critics, then actor and temperature against the updated critics."""
    key, k_critic, k_actor = jax.random.split(state.key, 3)

    grads, info = jax.grad(partial(critic_loss, sac), has_aux=True)(
        state.critic, state, batch, k_critic
    )
    updates, critic_opt = sac.critic_tx.update(grads, state.critic_opt, state.critic)
    critic = optax.apply_updates(state.critic, updates)

    grads, a_info = jax.grad(partial(actor_loss, sac), has_aux=True)(
        state.actor, critic, state.log_alpha, batch["observations"], k_actor
    )
    updates, actor_opt = sac.actor_tx.update(grads, state.actor_opt, state.actor)
    actor = optax.apply_updates(state.actor, updates)

    a_grad = jax.grad(partial(alpha_loss, sac))(state.log_alpha, a_info.pop("logp"))
    updates, alpha_opt = sac.alpha_tx.update(a_grad, state.alpha_opt, state.log_alpha)
    log_alpha = optax.apply_updates(state.log_alpha, updates)

    tau = sac.config.tau
    target_critic = jax.tree_util.tree_map(
        lambda t, c: (1.0 - tau) * t + tau * c, state.target_critic, critic
    )
    new_state = SACState(
        actor=actor,
        critic=critic,
        target_critic=target_critic,
        log_alpha=log_alpha,
        actor_opt=actor_opt,
        critic_opt=critic_opt,
        alpha_opt=alpha_opt,
        key=key,
        step=state.step + 1,
    )
    return new_state, {**info, **a_info, "alpha": jnp.exp(log_alpha)}


def act(sac: SAC, actor_params, key: jax.Array, obs: jax.Array):
    """A stochastic action for ``obs`` (1-D); returns ``(next key, action, log_prob)``."""
    key, k_act = jax.random.split(key)
    action, logp = sample_action(sac, actor_params, obs[None], k_act)
    return key, action[0], logp[0]


def compile_update(sac: SAC):
    """``update`` jitted, with the state donated (updated in place)."""
    return jax.jit(partial(update, sac), donate_argnums=(0,))


def compile_act(sac: SAC):
    """``act`` jitted: ``(actor_params, key, obs) -> (next key, [*action, log_prob])``.

    The action and its log-density come back as one array, so the loop reads one array from
    the device per step instead of two.
    """

    def act_packed(actor_params, key, obs):
        key, action, logp = act(sac, actor_params, key, obs)
        return key, jnp.concatenate([action, logp[None]])

    return jax.jit(act_packed)


# ---------------------------------------------------------------- numpy policy


def actor_arrays(actor_params) -> dict[str, np.ndarray]:
    """Actor weights as flat numpy arrays: {"net/Dense_0/kernel": ..., ...}."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(actor_params["params"])[0]:
        flat["/".join(p.key for p in path)] = np.asarray(leaf)
    return flat


class NumpyPolicy:
    """The SAC actor evaluated in numpy float32: fast for one observation, and deterministic.

    ``act(obs)`` gives the deterministic action tanh(mean); ``sample(obs, eps)`` the
    stochastic one for given standard-normal noise, with its log-density.
    """

    def __init__(self, arrays: dict[str, np.ndarray], low: np.ndarray, high: np.ndarray):
        n = len([k for k in arrays if k.endswith("/kernel")])
        self.layers = [
            (
                np.asarray(arrays[f"net/Dense_{i}/kernel"], np.float32),
                np.asarray(arrays[f"net/Dense_{i}/bias"], np.float32),
            )
            for i in range(n)
        ]
        low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.scale = (high - low) / 2
        self.bias = (high + low) / 2
        self.act_dim = self.scale.shape[0]

    def mean_log_std(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(obs, np.float32)
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < len(self.layers) - 1:
                x = np.maximum(x, 0.0)
        mean, log_std = x[..., : self.act_dim], x[..., self.act_dim :]
        return mean, np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)

    def act(self, obs: np.ndarray) -> np.ndarray:
        mean, _ = self.mean_log_std(obs)
        return np.tanh(mean) * self.scale + self.bias

    def sample(self, obs: np.ndarray, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean, log_std = self.mean_log_std(obs)
        eps = np.asarray(eps, np.float32)
        u = mean + np.exp(log_std) * eps
        logp_u = -0.5 * (eps**2 + np.log(2 * np.pi)) - log_std
        log_det = 2.0 * (np.log(2.0) - u - np.logaddexp(0.0, -2.0 * u))
        logp = np.sum(logp_u - log_det - np.log(self.scale), axis=-1)
        return np.tanh(u) * self.scale + self.bias, logp.astype(np.float32)
