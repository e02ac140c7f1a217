"""Critic Regularized Regression (Wang et al., 2020), the "exp" variant, and CRR-MCEP.

The MCEP authors implemented CRR exp after Acme; this follows Acme's losses with the changes
the MCEP paper states for all its re-implementations (appendix: clipped double-Q, jaxrl-style
soft target updates):

Critic: twin Q (Acme: one) with a soft-updated target (tau 0.005; Acme copies every 100
steps), bootstrapping from one sample of the current policy at s' (Acme: of its periodic
target copy), min over the two target critics, no entropy term. Mean squared TD error averaged
over both critics (Acme's 0.5 factor only rescales the gradient, which Adam undoes).

Policy: tanh-Gaussian, advantage-weighted maximum likelihood (CRR eq. 3 with f = exp)

    -(w * log pi(a|s)).mean(),  w = min(exp(A / beta), 20),  no gradient through w,
    A = Q(s, a) - (1/m) sum_j Q(s, a_j),  a_j ~ pi(s), m = 4,

with Q the pessimistic min of the two critics. The policy step runs every update, after the
critic step and against the updated critic (as the jaxrl-based AWAC here; Acme computes both
from the same parameters). Deployment: max_action * tanh(mean).

The tanh-Gaussian is Acme's (``policy_head="acme"``, the default): std = softplus(x) + 1e-3,
and a dataset action beyond 0.999 of the bound scored by the log of its tail's mean density.
The other head, the log-std clipped to [-20, 2] of AWAC here (``"clipped"``; CRR's only one
before, and what runs recorded without the setting ran with), let rows whose std sat at the
clip, where the clip passes no gradient, cost z^2 ~ 1e19 on Humanoid-v5 and swamp the rest
of the batch (results/humanoid-v5/checks/).

MCEP strength: beta. beta -> infinity gives w = 1, plain behaviour cloning (the strongest
constraint); small beta puts all the weight on the highest-advantage data actions, so *smaller
beta is milder*, exactly like AWAC's lambda. The target policy uses beta = 1.0 (the paper's
selected value); evaluation policies default to beta = 0.6, the milder neighbour of 1.0 in
the paper's own CRR grid {0.1, 0.6, 0.8, 1.0, 1.2, 5.0} and the same ratio as AWAC-MCEP's
0.6 vs 1.0. Evaluation policies use the same loss (CRR has no separate evaluation
objective).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mcep.algos.actors import HEAD_KEYS, head_scale
from mcep.algos.awac import advantage_weights, policy_sample_parts
from mcep.algos.base import (
    Algorithm,
    Batch,
    Params,
    Spec,
    every_step,
    gradient_step,
    init_actor_critic,
    soft_update,
)


@dataclass(frozen=True)
class CRRConfig:
    """CRR: hyper-parameters (defaults: Acme's CRR, with the MCEP paper's twin critics)."""

    beta_target: float = 1.0
    """beta of the target policy's weights exp(A / beta) (smaller = milder)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the target policy (and, unless overridden, evaluation policies)."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actors and critics (ReLU)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Soft target-update rate of the target critics (every step)."""
    num_samples: int = 4
    """Policy samples m per state for the value baseline of the advantage."""
    max_weight: float = 20.0
    """Upper clip of the weights exp(A / beta) (Acme's ratio_upper_bound)."""
    normalize_states: bool = False
    """Standardise observations with the dataset's mean and std (the MCEP paper's CRR does
    not). Needed where raw observation scales differ by orders of magnitude: on raw
    Humanoid-v5 states (contact forces in the thousands) the policy's pre-tanh mean runs off
    within a few thousand updates and its actions sit at the bound (mcep train warns)."""
    policy_head: Literal["clipped", "acme"] = "acme"
    """The policies' tanh-Gaussian: "clipped" = log-std clipped to [-20, 2] (AWAC's here);
    "acme" = Acme's: std = softplus(x) + 1e-3, and dataset actions beyond 0.999 of the bound
    scored by their tail's mass."""


@dataclass(frozen=True)
class CRRMCEPConfig(CRRConfig):
    """CRR-MCEP: CRR's target policy and critic, plus evaluation policies with the same
    weighted-regression loss at milder betas."""

    beta_eval: tuple[float, ...] = (0.6,)
    """beta of each evaluation policy, all trained at once against the one critic."""
    eval_actor_lr: float | None = None
    """Adam learning rate of the evaluation policies (default: actor_lr; recorded resolved)."""


class CRRState(NamedTuple):
    critic: Params
    critic_target: Params
    critic_opt: optax.OptState
    actor: Params
    actor_opt: optax.OptState


def make_crr(cfg: CRRConfig) -> Algorithm:
    beta_target = cfg.beta_target
    # AWAC's parts, its critic loss included: the same TD target and error (module docstring).
    actor_opt, critic_opt, critic_net, policy, critic_loss = policy_sample_parts(
        cfg, cfg.policy_head
    )
    dist, init_actor = policy.dist, policy.init

    def init(key: jax.Array, spec: Spec) -> CRRState:
        fields = init_actor_critic(key, spec, init_actor, critic_net, actor_opt, critic_opt)
        return CRRState(**fields)

    def min_q(critic_params, obs, actions):
        return critic_net.apply(critic_params, obs, actions).min(axis=0)

    def data_q(state: CRRState, batch: Batch) -> jax.Array:
        """Q(s, a_data): the same for the target and every evaluation policy."""
        return min_q(state.critic, batch.observations, batch.actions)

    def advantage(mean, log_std, critic_params, batch: Batch, key, q_data):
        """A(s, a_data) = Q(s, a_data) - mean of Q(s, a_j) over m samples a_j ~ pi(s)."""
        samples, _ = policy.samples_dist(mean, log_std, cfg.num_samples, key)
        obs_rep = jnp.broadcast_to(batch.observations, (cfg.num_samples, *batch.observations.shape))
        value = min_q(critic_params, obs_rep, samples).mean(axis=0)
        return q_data - value

    def policy_loss(actor_params, state: CRRState, batch: Batch, key, strength, q_data=None):
        mean, log_std = dist(actor_params, batch.observations)
        q_data = data_q(state, batch) if q_data is None else q_data
        adv = advantage(mean, log_std, state.critic, batch, key, q_data)
        w = advantage_weights(adv, strength, cfg.max_weight)  # CRR eq. 3, f = exp
        loss = -(w * policy.log_prob(mean, log_std, batch.actions)).mean()
        return loss, {"actor_loss": loss, "weight_mean": w.mean(), **head_scale(mean, log_std)}

    def update(state: CRRState, batch: Batch, key: jax.Array, step: jax.Array):
        k_critic, k_actor = jax.random.split(key)
        critic, c_opt, info = gradient_step(
            critic_loss, state.critic, critic_opt, state.critic_opt, state, batch, k_critic
        )
        state = state._replace(critic=critic, critic_opt=c_opt)
        actor, a_opt, pinfo = gradient_step(
            policy_loss, state.actor, actor_opt, state.actor_opt, state, batch, k_actor, beta_target
        )
        state = state._replace(
            actor=actor,
            actor_opt=a_opt,
            critic_target=soft_update(state.critic_target, critic, cfg.tau),
        )
        return state, {
            **info,
            "actor_loss": pinfo["actor_loss"],
            **{k: pinfo[k] for k in ("weight_mean", *HEAD_KEYS)},
        }

    return Algorithm(
        name="crr",
        strength_name="beta",
        target_strength=beta_target,
        milder="smaller",
        init=init,
        update=update,
        init_actor=init_actor,
        actor_optimizer=actor_opt,
        policy_loss=policy_loss,
        policy_context=data_q,
        policy_update_due=every_step,
        target_actor=lambda state: state.actor,
        deploy_params=lambda state, actor: actor,
        act=policy.act,
        uses_state_normalization=cfg.normalize_states,
        # Acme trains on raw rewards.
        scales_rewards=False,
        # Action selection (the paper's CRR-CWP / CRR-argmax) scores with the online critic,
        # the one the actors train against.
        critic_params=lambda state: state.critic,
        q_value=lambda critic, obs, actions: min_q(critic, obs, actions),
        sample=policy.sample,
        config=cfg,
    )
