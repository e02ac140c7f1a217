"""Extreme Q-Learning, offline X-QL (Garg, Hejna, Geist & Ermon, 2023), as its official code has it.

X-QL is IQL (:mod:`mcep.algos.iql`) with V fit by Gumbel regression instead of an expectile:
with z = min(u / beta_loss, max_clip), u = min_i Q_t,i(s, a) - V(s), the official
"gumbel_rescale" loss is

    mean( exp(z - m) - z exp(-m) - exp(-m) ),   m = stop_grad(max(max_batch z, -1)),

i.e. the Gumbel loss exp(z) - z - 1 scaled by exp(-m) (an adaptive step size that keeps the
exponential finite; the constant -1 becomes -exp(-m)). Its minimiser is a soft maximum,
V(s) ~ beta_loss log E_a[exp(Q(s, a) / beta_loss)], approaching max_a Q as beta_loss -> 0.

The twin critics are fit to r + gamma (1 - d) V(s') with a Huber loss (delta 20, i.e.
0.5 x^2 within +-20), summed over both critics; the policy is IQL's AWR extraction, so the MCEP
constraint strength is again the AWR inverse temperature beta. V has LayerNorm before each
hidden activation.

Defaults follow the official offline code and its MuJoCo config: loss temperature 2 (the
value its reproduce/mujoco/mujoco_consistent.sh uses; its per-task scripts use other values),
max_clip 7, AWR beta 3 with weights clipped at 100, expectile unused, double Q, no random-action
or noise smoothing, no gradient penalty, one V step per update, actor lr 3e-4 on a cosine decay,
lr 3e-4 for Q and V, tau 0.005, rewards scaled by 1000 / (max - min episode return), no state
normalisation. The official flag default batch size is 1024 but mujoco_consistent.sh uses 256
(this loop's --batch-size default). As in :mod:`mcep.algos.iql`, the policy step comes after
the Q step and its soft update, so target and evaluation policies see the same Q and V.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from mcep.algos.base import Algorithm
from mcep.algos.iql import AWRMCEPFields, DecayFromRun, make_awr_algorithm, resolve_decay_steps


@dataclass(frozen=True)
class EQLConfig(DecayFromRun):
    """EQL: Extreme Q-learning (X-QL) hyper-parameters (defaults: the official offline code,
    MuJoCo locomotion)."""

    beta_target: float = 3.0
    """beta, the inverse temperature of the target policy's AWR weights exp(beta * (Q - V))
    (the official locomotion config; larger = milder)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the target policy (and, unless overridden, evaluation policies)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    value_lr: float = 3e-4
    """Adam learning rate of the state-value network V."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actors, critics and V (ReLU)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Soft target-update rate of the target critics (every step)."""
    loss_temperature: float = 2.0
    """beta of the Gumbel regression of V (the official --temp)."""
    max_clip: float | None = 7.0
    """Upper clip of the Gumbel loss's exponent (Q - V) / beta (the official --max_clip);
    None: no clip."""
    huber_delta: float = 20.0
    """The critics' Huber loss is quadratic (0.5 x^2) within +-delta of the TD target."""
    value_layer_norm: bool = True
    """LayerNorm before each hidden activation of V (the official MuJoCo config)."""
    max_weight: float = 100.0
    """Upper clip of the AWR weights exp(beta * (Q - V))."""
    actor_lr_decay: bool = True
    """Cosine decay of the actor learning rate to 0 over ``decay_steps`` (the official
    opt_decay_schedule="cosine"); off: constant Adam lr."""
    decay_steps: int | None = None
    """Length of the cosine decay (default: the run's --steps, as the official max_steps;
    recorded resolved)."""
    reward_scale: bool = True
    """Hopper/HalfCheetah/Walker2d: rewards x 1000 / (max - min episode return), as the
    official code does."""


@dataclass(frozen=True)
class EQLMCEPConfig(AWRMCEPFields, EQLConfig):
    """EQL-MCEP: EQL's critics, V and target policy, plus evaluation policies extracted by AWR
    at larger betas (milder) against the very same Q and V."""


def gumbel_rescale_loss(diff: jax.Array, beta: float, max_clip: float | None) -> jax.Array:
    """The official rescaled Gumbel loss of ``diff`` = Q - V, elementwise over a (B,) batch.

    z = diff / beta, clipped above at ``max_clip``; m = max(max(z), -1) without gradient;
    loss = exp(z - m) - z exp(-m) - exp(-m) = exp(-m) (exp(z) - z - 1).
    """
    z = diff / beta
    if max_clip is not None:
        z = jnp.minimum(z, max_clip)
    m = jax.lax.stop_gradient(jnp.maximum(jnp.max(z, axis=0), -1.0))
    return jnp.exp(z - m) - z * jnp.exp(-m) - jnp.exp(-m)


def huber_loss(x: jax.Array, delta: float) -> jax.Array:
    """0.5 x^2 for |x| <= delta, delta (|x| - delta / 2) beyond, elementwise."""
    abs_x = jnp.abs(x)
    quadratic = jnp.minimum(abs_x, delta)
    return 0.5 * quadratic**2 + delta * (abs_x - quadratic)


def make_eql(cfg: EQLConfig) -> Algorithm:
    """X-QL as an :class:`Algorithm` (``cfg.decay_steps`` None: the official 1M updates)."""
    return make_awr_algorithm(
        name="eql",
        hidden=cfg.hidden,
        actor_lr=cfg.actor_lr,
        critic_lr=cfg.critic_lr,
        value_lr=cfg.value_lr,
        discount=cfg.discount,
        tau=cfg.tau,
        max_weight=cfg.max_weight,
        decay_steps=resolve_decay_steps(cfg.actor_lr_decay, cfg.decay_steps),
        value_objective=lambda diff: gumbel_rescale_loss(diff, cfg.loss_temperature, cfg.max_clip),
        td_objective=lambda x: huber_loss(x, cfg.huber_delta),
        value_layer_norm=cfg.value_layer_norm,
        beta_target=cfg.beta_target,
        scales_rewards=cfg.reward_scale,
        config=cfg,
    )
