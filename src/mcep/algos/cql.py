"""Conservative Q-Learning (Kumar et al., 2020), CQL(H) for D4RL locomotion.

Defaults follow the official code's Gym-MuJoCo settings (min_q_weight 5, 10 sampled actions,
no Lagrange, deterministic backup, policy lr 1e-4, critic lr 3e-4, raw rewards, no state
normalisation), with (256, 256) networks like the other baselines here (the official code uses
three hidden layers). The MCEP paper itself quotes CQL's scores from the IQL paper.

Critic: twin Q with soft-updated targets, bootstrapping from one sample of the current policy
at s'. By default the backup has no entropy term (the official ``deterministic_backup``). Each
critic minimises its squared TD error plus the CQL(H) term (CQL paper eq. 4, importance-
sampled as in its appendix F)

    min_q_weight * ( T logsumexp_j[(Q(s, a_j) - log mu(a_j)) / T] - Q(s, a_data) ),

where the a_j are ``num_samples`` uniform actions in the action box [-m, m] (log mu = act_dim *
log 1/(2m)), as many samples of the current policy at s and as many at s' (log mu = their
log-probability, no gradient), all scored at s. With ``lagrange`` the weight becomes alpha' *
min_q_weight and alpha' is tuned so that the gap (logsumexp - data Q) stays near
``target_action_gap``.

Actor: SAC, tanh-Gaussian, loss  E[alpha log pi(a|s) - min_i Q_i(s, a)]  with a
reparameterised, and the entropy temperature alpha tuned towards entropy -act_dim. As in the
official code, the critic, actor and temperature steps all start from the same parameters
(the actor sees the critic from before this step's critic update). Deployment:
max_action * tanh(mean).

MCEP and CQL. CQL's only constraint lives in the critic: min_q_weight makes Q pessimistic
outside the data, and the actor maximises that pessimistic Q with no behaviour term at all.
The MCEP plug-in relaxes a *policy* constraint while keeping the critic; CQL's actor has none
to relax (its BC weight is already 0, and the entropy weight is an exploration bonus, not a
closeness-to-data term), and relaxing min_q_weight would need a second critic, i.e. a second
CQL run. So ``supports_mcep=False``: ``cql-mcep`` is refused with a message. The strength is
min_q_weight; ``policy_loss`` ignores it (it acts on the critic only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from mcep.algos.actors import TanhGaussianPolicy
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
from mcep.nets import CriticEnsemble


@dataclass(frozen=True)
class CQLConfig:
    """CQL: hyper-parameters (defaults: the official code's Gym-MuJoCo settings). CQL has no
    MCEP variant: its actor has no policy constraint to relax."""

    min_q_weight: float = 5.0
    """alpha, the weight of the conservative (min-Q) term in the critic loss (the official
    Gym-MuJoCo value)."""
    actor_lr: float = 1e-4
    """Adam learning rate of the policy and of its entropy temperature."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics (and of alpha' with ``lagrange``)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actor and critics (ReLU)."""
    discount: float = 0.99
    """Discount factor gamma."""
    tau: float = 0.005
    """Soft target-update rate of the target critics (every step)."""
    num_samples: int = 10
    """Sampled actions per state for each of the three CQL(H) proposals (uniform, pi(s),
    pi(s'))."""
    temperature: float = 1.0
    """Temperature T of the CQL(H) log-sum-exp."""
    lagrange: bool = False
    """Tune the conservative weight by dual gradient descent towards ``target_action_gap``
    (CQL's Lagrange variant) instead of keeping it fixed at min_q_weight (the official
    Gym-MuJoCo setting)."""
    target_action_gap: float = 5.0
    """With ``lagrange``: the gap (logsumexp - data Q) that alpha' aims for (5.0 as in
    published JAX CQL configs for D4RL)."""
    backup_entropy: bool = False
    """Subtract alpha * log pi(a'|s') in the TD target (soft backup). The official code's
    default is False (``deterministic_backup``)."""
    target_entropy: float | None = None
    """Entropy target of the temperature tuning (default: -act_dim; recorded resolved)."""
    bc_steps: int = 0
    """For the first this many updates the actor maximises log pi(a_data|s) (plus entropy)
    instead of Q, as the official code's ``policy_eval_start`` does; 0 (CORL/JaxCQL) means
    never."""
    normalize_states: bool = False
    """Standardise observations with the dataset's mean and std (the official code does
    not)."""

    def resolved(self, facts: RunFacts) -> CQLConfig:
        if self.target_entropy is not None:
            return self
        return dataclasses.replace(self, target_entropy=-float(facts.act_dim))


class CQLState(NamedTuple):
    critic: Params
    critic_target: Params
    critic_opt: optax.OptState
    actor: Params
    actor_opt: optax.OptState
    log_alpha: jax.Array  # log of the entropy temperature alpha
    alpha_opt: optax.OptState
    # log of the Lagrange multiplier alpha' of the conservative term (only with ``lagrange``)
    log_alpha_prime: jax.Array
    alpha_prime_opt: optax.OptState


def conservative_gap(
    q_data: jax.Array, q_ood: jax.Array, log_density: jax.Array, temperature: float
) -> jax.Array:
    """CQL(H)'s  T logsumexp_j[(Q(s, a_j) - log mu(a_j)) / T] - Q(s, a_data), batch mean.

    q_data (..., B); q_ood and log_density (..., M, B), M proposals per state. The log-sum-exp
    with the proposals' log-densities subtracted is the importance-sampled estimate of
    log integral exp(Q(s, a)) da (CQL appendix F). Returns shape (...).
    """
    lse = temperature * jax.nn.logsumexp((q_ood - log_density) / temperature, axis=-2)
    return (lse - q_data).mean(axis=-1)


def make_cql(cfg: CQLConfig) -> Algorithm:
    min_q_weight = cfg.min_q_weight
    actor_opt = optax.adam(cfg.actor_lr)
    critic_opt = optax.adam(cfg.critic_lr)
    alpha_opt = optax.adam(cfg.actor_lr)
    alpha_prime_opt = optax.adam(cfg.critic_lr)
    critic_net = CriticEnsemble(cfg.hidden, num=2)
    policy = TanhGaussianPolicy(cfg.hidden)
    dist, init_actor = policy.dist, policy.init

    def init(key: jax.Array, spec: Spec) -> CQLState:
        fields = init_actor_critic(key, spec, init_actor, critic_net, actor_opt, critic_opt)
        zero = jnp.zeros((), jnp.float32)  # alpha = alpha' = 1 at the start, as officially
        return CQLState(
            **fields,
            log_alpha=zero,
            alpha_opt=alpha_opt.init(zero),
            log_alpha_prime=zero,
            alpha_prime_opt=alpha_prime_opt.init(zero),
        )

    def critic_loss(critic_params, state: CQLState, batch: Batch, key, alpha_prime):
        k_next, k_rand, k_curr, k_next_pi = jax.random.split(key, 4)
        obs, nxt = batch.observations, batch.next_observations
        mean_n, log_std_n = dist(state.actor, nxt)
        next_action, next_logp = policy.sample_dist(mean_n, log_std_n, k_next)
        next_q = critic_net.apply(state.critic_target, nxt, next_action).min(axis=0)
        if cfg.backup_entropy:
            next_q = next_q - jnp.exp(state.log_alpha) * next_logp
        target = jax.lax.stop_gradient(batch.rewards + cfg.discount * (1.0 - batch.dones) * next_q)
        q = critic_net.apply(critic_params, obs, batch.actions)  # (2, B)
        td = jnp.mean((q - target) ** 2, axis=-1)  # per critic

        # CQL(H) proposals, all scored at s: uniform, pi(.|s), pi(.|s').
        n, (b, a_dim) = cfg.num_samples, batch.actions.shape
        m = policy.max_action  # uniform on [-m, m]^A: density (1 / 2m)^A
        uniform = jax.random.uniform(k_rand, (n, b, a_dim), minval=-m, maxval=m)
        curr, curr_logp = policy.samples_dist(*dist(state.actor, obs), n, k_curr)
        next_pi, next_pi_logp = policy.samples_dist(mean_n, log_std_n, n, k_next_pi)
        proposals = jnp.concatenate([uniform, curr, next_pi], axis=0)  # (3n, B, A)
        log_density = jnp.concatenate(
            [jnp.full((n, b), a_dim * jnp.log(0.5 / m)), curr_logp, next_pi_logp], axis=0
        )
        obs_rep = jnp.broadcast_to(obs, (3 * n, *obs.shape))
        q_ood = critic_net.apply(critic_params, obs_rep, proposals)  # (2, 3n, B)
        gap = conservative_gap(q, q_ood, jax.lax.stop_gradient(log_density), cfg.temperature)
        if cfg.lagrange:
            conservative = alpha_prime * min_q_weight * (gap - cfg.target_action_gap)
        else:
            conservative = min_q_weight * gap
        # Each critic's own loss, summed over the two (CQL eq. 4 per critic).
        loss = jnp.sum(td + conservative)
        info = {
            "critic_loss": loss,
            "td_loss": td.mean(),
            "cql_gap": gap.mean(),
            "q_mean": q[0].mean(),
        }
        return loss, (info, jax.lax.stop_gradient(gap))

    def actor_loss(actor_params, state: CQLState, batch: Batch, key, bc_phase):
        mean, log_std = dist(actor_params, batch.observations)
        action, logp = policy.sample_dist(mean, log_std, key)
        alpha = jnp.exp(state.log_alpha)
        q = critic_net.apply(state.critic, batch.observations, action).min(axis=0)
        loss = (alpha * logp - q).mean()  # SAC's policy objective on the conservative Q
        if cfg.bc_steps > 0:
            bc = (alpha * logp - policy.log_prob(mean, log_std, batch.actions)).mean()
            loss = jnp.where(bc_phase, bc, loss)
        return loss, {"actor_loss": loss, "log_prob": jax.lax.stop_gradient(logp)}

    def policy_loss(actor_params, state: CQLState, batch: Batch, key, strength):
        # ``strength`` (min_q_weight) shapes the critic only: see the module docstring.
        return actor_loss(actor_params, state, batch, key, False)

    def update(state: CQLState, batch: Batch, key: jax.Array, step: jax.Array):
        k_critic, k_actor = jax.random.split(key)
        alpha_prime = jnp.clip(jnp.exp(state.log_alpha_prime), 0.0, 1e6)
        grads, (info, gap) = jax.grad(critic_loss, has_aux=True)(
            state.critic, state, batch, k_critic, alpha_prime
        )
        updates, c_opt = critic_opt.update(grads, state.critic_opt, state.critic)
        critic = optax.apply_updates(state.critic, updates)

        # The actor and temperature steps use this step's starting parameters (official order).
        actor, a_opt, ainfo = gradient_step(
            actor_loss,
            state.actor,
            actor_opt,
            state.actor_opt,
            state,
            batch,
            k_actor,
            step < cfg.bc_steps,
        )
        target_entropy = (
            -batch.actions.shape[-1] if cfg.target_entropy is None else cfg.target_entropy
        )

        def alpha_loss(log_alpha):
            return -(log_alpha * (ainfo["log_prob"] + target_entropy)).mean()

        g_alpha = jax.grad(alpha_loss)(state.log_alpha)
        updates, al_opt = alpha_opt.update(g_alpha, state.alpha_opt, state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, updates)

        log_alpha_prime, ap_opt = state.log_alpha_prime, state.alpha_prime_opt
        metrics = {**info, "actor_loss": ainfo["actor_loss"], "alpha": jnp.exp(log_alpha)}
        if cfg.lagrange:

            def alpha_prime_loss(log_ap):
                ap = jnp.clip(jnp.exp(log_ap), 0.0, 1e6)
                # Dual ascent: alpha' grows while the gap exceeds its target.
                return -0.5 * jnp.sum(ap * min_q_weight * (gap - cfg.target_action_gap))

            g_ap = jax.grad(alpha_prime_loss)(log_alpha_prime)
            updates, ap_opt = alpha_prime_opt.update(g_ap, ap_opt, log_alpha_prime)
            log_alpha_prime = optax.apply_updates(log_alpha_prime, updates)
            metrics["alpha_prime"] = jnp.exp(log_alpha_prime)

        state = CQLState(
            critic=critic,
            critic_target=soft_update(state.critic_target, critic, cfg.tau),
            critic_opt=c_opt,
            actor=actor,
            actor_opt=a_opt,
            log_alpha=log_alpha,
            alpha_opt=al_opt,
            log_alpha_prime=log_alpha_prime,
            alpha_prime_opt=ap_opt,
        )
        return state, metrics

    return Algorithm(
        name="cql",
        strength_name="min_q_weight",
        target_strength=min_q_weight,
        milder="smaller",  # unused: CQL has no MCEP variant
        init=init,
        update=update,
        init_actor=init_actor,
        actor_optimizer=actor_opt,
        policy_loss=policy_loss,
        policy_update_due=every_step,
        target_actor=lambda state: state.actor,
        deploy_params=lambda state, actor: actor,
        act=policy.act,
        uses_state_normalization=cfg.normalize_states,
        # The official code trains on raw D4RL rewards.
        scales_rewards=False,
        critic_params=lambda state: state.critic,
        q_value=lambda critic, obs, actions: critic_net.apply(critic, obs, actions).min(axis=0),
        sample=policy.sample,
        supports_mcep=False,
        config=cfg,
    )
