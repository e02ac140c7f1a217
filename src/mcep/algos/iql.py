"""Implicit Q-Learning (Kostrikov, Nair & Levine, 2022) as its official (jaxrl-based) code runs it.

One update, with Q_t the soft-updated target twin critic and (s, a, r, s', d) a data batch:

    V:       mean( |tau - 1(u < 0)| u^2 ),   u = min_i Q_t,i(s, a) - V(s)      (expectile tau)
    Q:       sum_i mean( (Q_i(s, a) - r - gamma (1 - d) V(s'))^2 )             (V just updated)
    policy:  -mean( w log pi(a|s) ),  w = min(exp(beta (min_i Q_t,i(s, a) - V(s))), 100)

The policy is extracted by advantage-weighted regression (AWR) and never enters the critic's
or V's targets, so MCEP evaluation policies are AWR at a larger inverse temperature beta (a
milder constraint) against the very same Q and V: ``policy_loss``'s ``strength`` is beta.

Policy: Gaussian with a state-independent log-std (clipped to [-5, 2]) around m tanh(MLP(s)), m
the action bound, log-likelihood of the raw data action (no tanh squashing of the distribution);
deployment is the mean. Defaults are the official MuJoCo locomotion config: (256, 256) networks,
lr 3e-4, expectile 0.7, beta 3, tau 0.005, no dropout, actor lr on a cosine decay to 0 over the
run, rewards scaled by 1000 / (max - min episode return), no state normalisation (optional here:
``normalize_states``), orthogonal sqrt(2) init with zero bias on every layer.

One deliberate difference: the official code takes the policy step between the V and the Q
steps, so its AWR weights see the target critic before this update's soft update. Here the
policy step comes last and sees the updated V and the soft-updated target critic: the state
the plug-in hands the evaluation policies, so that target and evaluation policies are
weighted by the same Q and V. The two target critics differ by one Polyak step (tau = 0.005).

EQL (:mod:`mcep.algos.eql`) reuses this module's update with its own V and Q losses.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from mcep.algos.actors import BoundActor
from mcep.algos.base import (
    Algorithm,
    Batch,
    Params,
    RunFacts,
    Spec,
    every_step,
    gradient_step,
    soft_update,
)
from mcep.nets import MLP, CriticEnsemble, default_init, scale_action

# The official learner passes log_std_min=-5; the policy module's own maximum is 2.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
DEFAULT_DECAY_STEPS = 1_000_000  # the official max_steps, used when the run length is unknown


class DecayFromRun:
    """The IQL and EQL configs' automatic value: an unset ``decay_steps`` is the run's --steps
    (as the official max_steps), resolved into the recorded config."""

    def resolved(self, facts: RunFacts):
        if self.decay_steps is not None:
            return self
        return dataclasses.replace(self, decay_steps=int(facts.steps))


@dataclass(frozen=True)
class IQLConfig(DecayFromRun):
    """IQL: hyper-parameters (defaults: the official code's MuJoCo locomotion config)."""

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
    expectile: float = 0.7
    """Expectile of V's regression onto min target-Q (0.5: the mean; -> 1: the max)."""
    max_weight: float = 100.0
    """Upper clip of the AWR weights exp(beta * (Q - V))."""
    actor_lr_decay: bool = True
    """Cosine decay of the actor learning rate to 0 over ``decay_steps`` (the official
    opt_decay_schedule="cosine"); off: constant Adam lr."""
    decay_steps: int | None = None
    """Length of the cosine decay (default: the run's --steps, as the official max_steps;
    recorded resolved, so a run extended with --resume --steps keeps this horizon and its
    actor lr stays at 0 past it)."""
    reward_scale: bool = True
    """Hopper/HalfCheetah/Walker2d: rewards x 1000 / (max - min episode return), as the
    official code does."""
    normalize_states: bool = False
    """Standardise observations with the dataset's mean and std (+1e-3), for training and
    evaluation. Off in the official code; on where raw observation scales differ by orders of
    magnitude: Humanoid-v5's contact forces reach thousands, and IQL on raw Humanoid-v5
    states stays flat near a do-nothing humanoid's return (results/humanoid-v5/checks/)."""


@dataclass(frozen=True)
class AWRMCEPFields:
    """What X-mcep adds to the IQL and EQL configs: evaluation policies extracted by AWR at
    larger betas (milder) against the very same Q and V."""

    beta_eval: tuple[float, ...] = (10.0,)
    """beta of each evaluation policy, all trained at once (10: our choice; no IQL-MCEP or
    EQL-MCEP code exists)."""
    eval_actor_lr: float | None = None
    """Adam learning rate of the evaluation policies (default: actor_lr; recorded resolved).
    They follow the same cosine decay as the target policy."""


@dataclass(frozen=True)
class IQLMCEPConfig(AWRMCEPFields, IQLConfig):
    """IQL-MCEP: IQL's critics, V and target policy, plus evaluation policies extracted by AWR
    at larger betas (milder) against the very same Q and V."""


class IQLState(NamedTuple):
    critic: Params
    critic_target: Params
    critic_opt: optax.OptState
    value: Params
    value_opt: optax.OptState
    actor: Params
    actor_opt: optax.OptState


# ---------------------------------------------------------------------------------------------
# networks


class GaussianActor(nn.Module):
    """pi(a|s) = N(max_action tanh(MLP(s)), diag(exp(log_std))^2), state-independent log-std."""

    act_dim: int
    hidden: Sequence[int] = (256, 256)
    max_action: float = 1.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = MLP(self.hidden, activate_final=True)(obs)
        mean = scale_action(
            jnp.tanh(nn.Dense(self.act_dim, kernel_init=default_init())(h)), self.max_action
        )
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_dim,))
        log_std = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        return mean, jnp.broadcast_to(log_std, mean.shape)


class ValueNet(nn.Module):
    """V(s) -> scalar; optional LayerNorm before each hidden activation (EQL's V)."""

    hidden: Sequence[int] = (256, 256)
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for size in self.hidden:
            x = nn.Dense(size, kernel_init=default_init())(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return nn.Dense(1, kernel_init=default_init())(x)[..., 0]


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """log N(action; mean, diag(exp(log_std))^2), summed over action dimensions."""
    z = (action - mean) / jnp.exp(log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


# ---------------------------------------------------------------------------------------------
# losses


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """Asymmetric squared loss |expectile - 1(diff < 0)| diff^2, elementwise (IQL eq. 5)."""
    weight = jnp.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff**2


def awr_weights(adv: jax.Array, beta: float | jax.Array, max_weight: float) -> jax.Array:
    """w = min(exp(beta * A), max_weight), treated as a constant (IQL eq. 7)."""
    return jax.lax.stop_gradient(jnp.minimum(jnp.exp(beta * adv), max_weight))


def actor_optimizer(lr: float, decay_steps: int | None) -> optax.GradientTransformation:
    """Adam at ``lr``, on a cosine decay to 0 over ``decay_steps`` updates when given."""
    if not decay_steps:
        return optax.adam(lr)
    return optax.chain(
        optax.scale_by_adam(),
        optax.scale_by_schedule(optax.cosine_decay_schedule(-lr, decay_steps)),
    )


def resolve_decay_steps(actor_lr_decay: bool, decay_steps: int | None) -> int | None:
    """The cosine decay's length: None when off, else ``decay_steps`` (a config built outside a
    run, never resolved: the official 1M)."""
    if not actor_lr_decay:
        return None
    return int(decay_steps or DEFAULT_DECAY_STEPS)


# ---------------------------------------------------------------------------------------------
# the algorithm, shared with EQL


def make_awr_algorithm(
    *,
    name: str,
    hidden: tuple[int, ...],
    actor_lr: float,
    critic_lr: float,
    value_lr: float,
    discount: float,
    tau: float,
    max_weight: float,
    decay_steps: int | None,
    value_objective: Callable[[jax.Array], jax.Array],
    td_objective: Callable[[jax.Array], jax.Array],
    value_layer_norm: bool,
    beta_target: float,
    scales_rewards: bool,
    config,
    normalize_states: bool = False,
) -> Algorithm:
    """IQL-style learner: V fit to min target-Q by ``value_objective(Q_t - V)`` (per sample,
    averaged), twin Q fit by ``td_objective(Q - y)`` (averaged per critic, summed over both),
    AWR policy extraction at inverse temperature ``beta``."""
    make_actor_opt = lambda lr: actor_optimizer(lr, decay_steps)  # noqa: E731
    actor_opt = make_actor_opt(actor_lr)
    critic_opt = optax.adam(critic_lr)
    value_opt = optax.adam(value_lr)
    critic_net = CriticEnsemble(hidden, num=2)
    value_net = ValueNet(hidden, layer_norm=value_layer_norm)

    actor = BoundActor(lambda spec: GaussianActor(spec.act_dim, hidden, spec.max_action))
    dist, init_actor = actor.apply, actor.init

    def init(key: jax.Array, spec: Spec) -> IQLState:
        k_actor, k_critic, k_value = jax.random.split(key, 3)
        actor = init_actor(k_actor, spec)
        critic = critic_net.init(
            k_critic, jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim))
        )
        value = value_net.init(k_value, jnp.zeros((1, spec.obs_dim)))
        return IQLState(
            critic=critic,
            critic_target=critic,
            critic_opt=critic_opt.init(critic),
            value=value,
            value_opt=value_opt.init(value),
            actor=actor,
            actor_opt=actor_opt.init(actor),
        )

    def act(actor_params: Params, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        # The official evaluation samples at temperature 0: the mean (already tanh'd).
        return dist(actor_params, obs)[0]

    def sample(actor_params: Params, obs: jax.Array, key: jax.Array) -> jax.Array:
        mean, log_std = dist(actor_params, obs)
        noise = jax.random.normal(key, mean.shape)
        m = actor.max_action  # the official clip, to the action bound
        return jnp.clip(mean + jnp.exp(log_std) * noise, -m, m)

    def min_target_q(state: IQLState, obs: jax.Array, actions: jax.Array) -> jax.Array:
        return critic_net.apply(state.critic_target, obs, actions).min(axis=0)

    def value_loss(value_params, q_target: jax.Array, obs: jax.Array):
        v = value_net.apply(value_params, obs)
        loss = value_objective(q_target - v).mean()
        return loss, {"value_loss": loss, "v_mean": v.mean()}

    def critic_loss(critic_params, value_params, batch: Batch):
        next_v = value_net.apply(value_params, batch.next_observations)
        target = batch.rewards + discount * (1.0 - batch.dones) * next_v
        q = critic_net.apply(critic_params, batch.observations, batch.actions)
        loss = td_objective(q - jax.lax.stop_gradient(target)).mean(axis=1).sum()
        return loss, {"critic_loss": loss, "q_mean": q[0].mean()}

    def advantage(state: IQLState, batch: Batch) -> jax.Array:
        """A = min_i Q_t,i(s, a) - V(s): the same for the target and every evaluation policy."""
        q = min_target_q(state, batch.observations, batch.actions)
        return q - value_net.apply(state.value, batch.observations)

    def policy_loss(actor_params, state: IQLState, batch: Batch, key, strength, adv=None):
        mean, log_std = dist(actor_params, batch.observations)
        adv = advantage(state, batch) if adv is None else adv
        w = awr_weights(adv, strength, max_weight)
        loss = -(w * gaussian_log_prob(mean, log_std, batch.actions)).mean()
        return loss, {"actor_loss": loss, "weight_mean": w.mean()}

    def update(state: IQLState, batch: Batch, key: jax.Array, step: jax.Array):
        q_target = min_target_q(state, batch.observations, batch.actions)
        value, v_opt, vinfo = gradient_step(
            value_loss, state.value, value_opt, state.value_opt, q_target, batch.observations
        )
        critic, c_opt, cinfo = gradient_step(
            critic_loss, state.critic, critic_opt, state.critic_opt, value, batch
        )
        state = state._replace(
            value=value,
            value_opt=v_opt,
            critic=critic,
            critic_opt=c_opt,
            critic_target=soft_update(state.critic_target, critic, tau),
        )
        actor, a_opt, pinfo = gradient_step(
            policy_loss, state.actor, actor_opt, state.actor_opt, state, batch, key, beta_target
        )
        state = state._replace(actor=actor, actor_opt=a_opt)
        return state, {**cinfo, **vinfo, "actor_loss": pinfo["actor_loss"]}

    return Algorithm(
        name=name,
        strength_name="beta",
        target_strength=beta_target,
        milder="larger",
        init=init,
        update=update,
        init_actor=init_actor,
        actor_optimizer=actor_opt,
        make_actor_optimizer=make_actor_opt,
        policy_loss=policy_loss,
        policy_context=advantage,
        policy_update_due=every_step,
        target_actor=lambda state: state.actor,
        deploy_params=lambda state, actor: actor,
        act=act,
        scales_rewards=scales_rewards,
        uses_state_normalization=normalize_states,
        # The target critics: the Q that V and the AWR weights are computed from.
        critic_params=lambda state: state.critic_target,
        q_value=lambda critic, obs, actions: critic_net.apply(critic, obs, actions).min(axis=0),
        sample=sample,
        config=config,
    )


def make_iql(cfg: IQLConfig) -> Algorithm:
    """IQL as an :class:`Algorithm` (``cfg.decay_steps`` None: the official 1M updates)."""
    return make_awr_algorithm(
        name="iql",
        hidden=cfg.hidden,
        actor_lr=cfg.actor_lr,
        critic_lr=cfg.critic_lr,
        value_lr=cfg.value_lr,
        discount=cfg.discount,
        tau=cfg.tau,
        max_weight=cfg.max_weight,
        decay_steps=resolve_decay_steps(cfg.actor_lr_decay, cfg.decay_steps),
        value_objective=lambda diff: expectile_loss(diff, cfg.expectile),
        td_objective=lambda x: x**2,
        value_layer_norm=False,
        beta_target=cfg.beta_target,
        scales_rewards=cfg.reward_scale,
        config=cfg,
        normalize_states=cfg.normalize_states,
    )
