"""AWAC (Nair et al., 2020) and AWAC-MCEP as the MCEP authors ran them (paper eqs. 6-8).

Critic: twin Q with a soft-updated target, bootstrapping from one sample of the current target
policy at s' (no target actor, no entropy term). Target policy ~pi: tanh-Gaussian, advantage-
weighted maximum likelihood (eq. 6)

    -(w * log ~pi(a|s)).mean(),  w = min(exp(A / lambda~), 1000),
    A = min_i Q_i(s, a) - min_i Q_i(s, a~),  a~ ~ ~pi(s),  no gradient through w.

Evaluation policy pi^e: its own objective (eq. 8), with a^ a reparameterised sample of pi^e(s)

    (-min(Qbar(s, a^), 10000) - lambda^e * log pi^e(a|s)).mean(),  Qbar = mean of both critics.

(The paper writes -A(s, a^); the baseline term has no gradient, so the gradient is the same.)
Everything updates every step; both actors start from identical weights; deployment is
max_action * tanh(mean) (max_action: the action bound).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from mcep.algos.actors import HEAD_KEYS, TanhGaussianPolicy, head_scale
from mcep.algos.base import (
    Algorithm,
    Batch,
    Metrics,
    Params,
    Spec,
    every_step,
    gradient_step,
    init_actor_critic,
    soft_update,
)
from mcep.nets import CriticEnsemble


@dataclass(frozen=True)
class AWACConfig:
    """AWAC: hyper-parameters (defaults: the MCEP authors' code)."""

    lambda_target: float = 1.0
    """lambda of the target policy's advantage weights exp(A / lambda) (smaller = milder)."""
    actor_lr: float = 3e-5
    """Adam learning rate of the target policy (and, unless overridden, evaluation policies)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actors and critics (ReLU)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Soft target-update rate of the target critics (every step)."""
    max_weight: float = 1000.0
    """Upper clip of the advantage weights exp(A / lambda)."""
    eval_q_clip: float = 10000.0
    """Upper clip of the mean critic value in the evaluation policy's loss."""
    normalize_states: bool = False
    """Standardise observations with the dataset's mean and std (the authors' AWAC does not)."""
    reward_scale: bool = True
    """Hopper/HalfCheetah/Walker2d: rewards x 1000 / (max - min episode return), as the
    authors' code does."""


@dataclass(frozen=True)
class AWACMCEPConfig(AWACConfig):
    """AWAC-MCEP: AWAC's target policy and critic, plus evaluation policies with their own
    objective -Q + lambda^e log pi(a_data|s) (paper eq. 8)."""

    lambda_eval: tuple[float, ...] = (0.6,)
    """lambda^e of each evaluation policy, all trained at once against the one critic."""
    eval_actor_lr: float | None = None
    """Adam learning rate of the evaluation policies (default: actor_lr; recorded resolved)."""


class AWACState(NamedTuple):
    critic: Params
    critic_target: Params
    critic_opt: optax.OptState
    actor: Params
    actor_opt: optax.OptState


def advantage_weights(adv: jax.Array, lmbda: float | jax.Array, max_weight: float) -> jax.Array:
    """w = min(exp(A / lambda), max_weight), treated as a constant (eq. 6)."""
    return jax.lax.stop_gradient(jnp.minimum(jnp.exp(adv / lmbda), max_weight))


def policy_sample_critic_loss(
    critic_net: CriticEnsemble, policy: TanhGaussianPolicy, discount: float
) -> Callable[..., tuple[jax.Array, Metrics]]:
    """The twin-critic loss of AWAC and CRR: mean squared TD error averaged over both critics
    (eq. 2), the target r + gamma (1 - d) min_i Q_target,i(s', a'), with a' one sample of the
    current policy (``state.actor``) at s'. Returns ``loss(critic_params, state, batch, key)``.
    """

    def critic_loss(critic_params: Params, state, batch: Batch, key: jax.Array):
        next_action = policy.sample(state.actor, batch.next_observations, key)
        next_q = critic_net.apply(state.critic_target, batch.next_observations, next_action)
        target = batch.rewards + discount * (1.0 - batch.dones) * next_q.min(axis=0)
        q = critic_net.apply(critic_params, batch.observations, batch.actions)
        loss = jnp.mean((q - jax.lax.stop_gradient(target)) ** 2)
        return loss, {"critic_loss": loss, "q_mean": q[0].mean()}

    return critic_loss


class PolicySampleParts(NamedTuple):
    """The pieces AWAC and CRR build alike: Adam for actor and twin critics, a tanh-Gaussian
    policy, and the critic loss that bootstraps from one policy sample."""

    actor_opt: optax.GradientTransformation
    critic_opt: optax.GradientTransformation
    critic_net: CriticEnsemble
    policy: TanhGaussianPolicy
    critic_loss: Callable[..., tuple[jax.Array, Metrics]]


def policy_sample_parts(cfg, head: str = "clipped") -> PolicySampleParts:
    """``cfg``: any config with actor_lr, critic_lr, hidden and discount (AWAC's, CRR's);
    ``head``: the policy's (:class:`~mcep.algos.actors.TanhGaussianPolicy`)."""
    critic_net = CriticEnsemble(cfg.hidden, num=2)
    policy = TanhGaussianPolicy(cfg.hidden, head)
    return PolicySampleParts(
        optax.adam(cfg.actor_lr),
        optax.adam(cfg.critic_lr),
        critic_net,
        policy,
        policy_sample_critic_loss(critic_net, policy, cfg.discount),
    )


def make_awac(cfg: AWACConfig) -> Algorithm:
    lambda_target = cfg.lambda_target
    actor_opt, critic_opt, critic_net, policy, critic_loss = policy_sample_parts(cfg)
    dist, init_actor = policy.dist, policy.init

    def init(key: jax.Array, spec: Spec) -> AWACState:
        fields = init_actor_critic(key, spec, init_actor, critic_net, actor_opt, critic_opt)
        return AWACState(**fields)

    def policy_loss(actor_params, state: AWACState, batch: Batch, key, strength):
        mean, log_std = dist(actor_params, batch.observations)
        a_tilde, _ = policy.sample_dist(mean, log_std, key)
        q_data = critic_net.apply(state.critic, batch.observations, batch.actions).min(axis=0)
        v = critic_net.apply(state.critic, batch.observations, a_tilde).min(axis=0)
        w = advantage_weights(q_data - v, strength, cfg.max_weight)
        log_prob = policy.log_prob(mean, log_std, batch.actions)
        loss = -(w * log_prob).mean()  # eq. 6
        return loss, {"actor_loss": loss, "weight_mean": w.mean(), **head_scale(mean, log_std)}

    def eval_policy_loss(actor_params, state: AWACState, batch: Batch, key, strength):
        mean, log_std = dist(actor_params, batch.observations)
        a_hat, _ = policy.sample_dist(mean, log_std, key)
        q_bar = critic_net.apply(state.critic, batch.observations, a_hat).mean(axis=0)
        q_bar = jnp.minimum(q_bar, cfg.eval_q_clip)
        log_prob = policy.log_prob(mean, log_std, batch.actions)
        loss = (-q_bar - strength * log_prob).mean()  # eq. 8
        return loss, {"actor_loss": loss}

    def update(state: AWACState, batch: Batch, key: jax.Array, step: jax.Array):
        k_critic, k_actor = jax.random.split(key)
        critic, c_opt, info = gradient_step(
            critic_loss, state.critic, critic_opt, state.critic_opt, state, batch, k_critic
        )
        state = state._replace(critic=critic, critic_opt=c_opt)
        actor, a_opt, pinfo = gradient_step(
            policy_loss,
            state.actor,
            actor_opt,
            state.actor_opt,
            state,
            batch,
            k_actor,
            lambda_target,
        )
        state = state._replace(
            actor=actor,
            actor_opt=a_opt,
            critic_target=soft_update(state.critic_target, critic, cfg.tau),
        )
        head = {k: pinfo[k] for k in HEAD_KEYS}
        return state, {**info, "actor_loss": pinfo["actor_loss"], **head}

    return Algorithm(
        name="awac",
        strength_name="lambda",
        target_strength=lambda_target,
        milder="smaller",
        init=init,
        update=update,
        init_actor=init_actor,
        actor_optimizer=actor_opt,
        scales_rewards=cfg.reward_scale,
        policy_loss=policy_loss,
        policy_update_due=every_step,
        target_actor=lambda state: state.actor,
        deploy_params=lambda state, actor: actor,
        act=policy.act,
        eval_policy_loss=eval_policy_loss,
        eval_init_from_target=True,
        uses_state_normalization=cfg.normalize_states,
        # Action selection scores with the online critic, the one both actors train against
        # (the paper does not say which).
        critic_params=lambda state: state.critic,
        q_value=lambda critic, obs, actions: critic_net.apply(critic, obs, actions).min(axis=0),
        sample=policy.sample,
        config=cfg,
    )
