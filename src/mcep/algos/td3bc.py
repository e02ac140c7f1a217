"""TD3+BC (Fujimoto & Gu, 2021) as the MCEP authors' code runs it (paper eq. 4).

Critic: clipped double-Q with TD3 target smoothing. Target policy: deterministic actor with
loss  -lambda * Q1(s, pi(s)) + mean((pi(s) - a)^2),  lambda = alpha / stop_grad(mean|Q1|).
Policy and target networks update every ``policy_delay`` critic steps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mcep.algos.actors import deterministic_actor
from mcep.algos.base import (
    Algorithm,
    Batch,
    Params,
    Spec,
    gradient_step,
    init_actor_critic,
    soft_update,
)
from mcep.nets import Critic, CriticEnsemble, ensemble_member


@dataclass(frozen=True)
class TD3BCConfig:
    """TD3BC: hyper-parameters (paper Table 6; defaults are the authors')."""

    alpha_target: float = 2.5
    """alpha of the target policy: the weight of the Q term against the BC term (larger =
    milder constraint)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the target policy (and, unless overridden, evaluation policies)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actors and critics."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Soft target-update rate for the critic and target-policy target networks."""
    policy_noise: float = 0.2
    """Std of the TD3 smoothing noise added to the target action (times the action bound)."""
    noise_clip: float = 0.5
    """Clip of the TD3 smoothing noise (times the action bound)."""
    policy_delay: int = 2
    """Policies (and target networks) update once every this many critic steps."""
    q_normalizer: Literal["policy", "data"] = "policy"
    """lambda's denominator: mean|Q1(s, pi(s))| as in the authors' code ("policy"), or
    mean|Q1(s, a_data)| as the paper's text writes it ("data")."""
    normalize_states: bool = True
    """Standardise observations with the dataset's mean and std (+1e-3)."""
    reward_scale: bool = True
    """Hopper/HalfCheetah/Walker2d: rewards x 1000 / (max - min episode return), as the
    authors' code does."""


@dataclass(frozen=True)
class TD3BCMCEPConfig(TD3BCConfig):
    """TD3BC-MCEP: TD3BC's target policy and critic, plus evaluation policies trained with the
    same loss at milder alphas (paper eq. 5)."""

    alpha_eval: tuple[float, ...] = (10.0,)
    """alpha of each evaluation policy, all trained at once against the one critic."""
    eval_actor_lr: float | None = None
    """Adam learning rate of the evaluation policies (default: actor_lr; recorded resolved)."""


class TD3BCState(NamedTuple):
    critic: Params
    critic_target: Params
    critic_opt: optax.OptState
    actor: Params
    actor_target: Params
    actor_opt: optax.OptState


def make_td3bc(cfg: TD3BCConfig) -> Algorithm:
    alpha_target = cfg.alpha_target
    actor_opt = optax.adam(cfg.actor_lr)
    critic_opt = optax.adam(cfg.critic_lr)
    critic_net = CriticEnsemble(cfg.hidden, num=2)
    q1_net = Critic(cfg.hidden)  # Q1 alone, on ensemble_member(critic, 0)
    actor = deterministic_actor(cfg.hidden)
    init_actor = actor.init

    def init(key: jax.Array, spec: Spec) -> TD3BCState:
        fields = init_actor_critic(key, spec, init_actor, critic_net, actor_opt, critic_opt)
        return TD3BCState(**fields, actor_target=fields["actor"])

    def act(actor_params: Params, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        return actor.apply(actor_params, obs)

    def critic_loss(critic_params, state: TD3BCState, batch: Batch, key):
        # In units of the action bound m, as in the official TD3+BC (noise and clip times m).
        m = actor.max_action
        noise = jnp.clip(
            cfg.policy_noise * m * jax.random.normal(key, batch.actions.shape),
            -cfg.noise_clip * m,
            cfg.noise_clip * m,
        )
        next_action = jnp.clip(act(state.actor_target, batch.next_observations) + noise, -m, m)
        next_q = critic_net.apply(state.critic_target, batch.next_observations, next_action)
        target = batch.rewards + cfg.discount * (1.0 - batch.dones) * next_q.min(axis=0)
        q = critic_net.apply(critic_params, batch.observations, batch.actions)
        # Mean squared TD error, averaged over both critics (eq. 2).
        loss = jnp.mean((q - jax.lax.stop_gradient(target)) ** 2)
        return loss, {"critic_loss": loss, "q_mean": q[0].mean()}

    def policy_loss(actor_params, state: TD3BCState, batch: Batch, key, strength):
        pi = act(actor_params, batch.observations)
        q1_params = ensemble_member(state.critic, 0)
        q_pi = q1_net.apply(q1_params, batch.observations, pi)
        if cfg.q_normalizer == "policy":
            scale = jnp.abs(q_pi).mean()
        else:
            scale = jnp.abs(q1_net.apply(q1_params, batch.observations, batch.actions)).mean()
        lmbda = strength / jax.lax.stop_gradient(scale)
        bc = jnp.mean((pi - batch.actions) ** 2)
        loss = -lmbda * q_pi.mean() + bc  # eq. 4 (eq. 5 for an evaluation policy)
        return loss, {"actor_loss": loss, "bc_loss": bc}

    def policy_update_due(step: jax.Array) -> jax.Array:
        # TD3 counts updates from 1: the first policy step comes after ``policy_delay`` critic
        # steps.
        return (step + 1) % cfg.policy_delay == 0

    def update(state: TD3BCState, batch: Batch, key: jax.Array, step: jax.Array):
        critic, c_opt, info = gradient_step(
            critic_loss, state.critic, critic_opt, state.critic_opt, state, batch, key
        )
        state = state._replace(critic=critic, critic_opt=c_opt)

        def policy_step(state: TD3BCState):
            actor, a_opt, pinfo = gradient_step(
                policy_loss,
                state.actor,
                actor_opt,
                state.actor_opt,
                state,
                batch,
                key,
                alpha_target,
            )
            state = state._replace(
                actor=actor,
                actor_opt=a_opt,
                actor_target=soft_update(state.actor_target, actor, cfg.tau),
                critic_target=soft_update(state.critic_target, state.critic, cfg.tau),
            )
            return state, pinfo["actor_loss"]

        def no_policy_step(state: TD3BCState):
            return state, jnp.zeros((), jnp.float32)

        state, actor_loss = jax.lax.cond(
            policy_update_due(step), policy_step, no_policy_step, state
        )
        return state, {**info, "actor_loss": actor_loss}

    return Algorithm(
        name="td3bc",
        strength_name="alpha",
        target_strength=alpha_target,
        milder="larger",
        init=init,
        update=update,
        init_actor=init_actor,
        actor_optimizer=actor_opt,
        policy_loss=policy_loss,
        policy_update_due=policy_update_due,
        target_actor=lambda state: state.actor,
        deploy_params=lambda state, actor: actor,
        act=act,
        uses_state_normalization=cfg.normalize_states,
        scales_rewards=cfg.reward_scale,
        # Action selection scores with the online critic, the one both actors train against
        # (the paper does not say which; TD3BC has no selection of its own).
        critic_params=lambda state: state.critic,
        q_value=lambda critic, obs, actions: critic_net.apply(critic, obs, actions).min(axis=0),
        config=cfg,
    )
