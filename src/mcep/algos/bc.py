"""Behaviour cloning (BC) and 10%-BC: the paper's imitation baselines (Table 1, Humanoid).

A deterministic actor a = tanh(MLP(s)) regressed onto the dataset's actions,

    mean((pi(s) - a)^2)    (over batch and action dimensions),

with Adam and standardised states, i.e. TD3+BC's actor loss without its Q term, as the TD3+BC
authors ran their BC baseline. BC has no critic and no constraint knob, so it cannot carry an
MCEP evaluation policy (``supports_mcep=False``).

10%-BC ("bc-10") is the same algorithm trained only on the episodes with the top 10% of
returns. That is a data step (:func:`mcep.data.filters.top_fraction_episodes`, applied by the
training loop before the state statistics are computed); the algorithm itself is unchanged.

Not reproduced: the paper's Table 6 lists BC with actor lr 1e-3, dropout 0.1 and a TanhNormal
policy. We keep the deterministic TD3+BC-style BC; ``--bc.actor-lr 1e-3`` gives its lr.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from mcep.algos.actors import deterministic_actor
from mcep.algos.base import Algorithm, Batch, Params, Spec, every_step, gradient_step


@dataclass(frozen=True)
class BCConfig:
    """BC and 10%-BC hyper-parameters (defaults: TD3+BC's BC baseline)."""

    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the actor (ReLU)."""
    normalize_states: bool = True
    """Standardise observations with the (filtered) dataset's mean and std (+1e-3)."""


@dataclass(frozen=True)
class BC10Config(BCConfig):
    """10%-BC: BC on the dataset's best episodes only."""

    top_fraction: float = 0.1
    """Train on this fraction of the dataset's episodes, those with the highest returns."""


class BCState(NamedTuple):
    actor: Params
    actor_opt: optax.OptState


def make_bc(cfg: BCConfig, name: str = "bc") -> Algorithm:
    """BC as an :class:`Algorithm`; ``name`` is "bc" or "bc-10" (the same learner)."""
    actor_opt = optax.adam(cfg.actor_lr)

    actor = deterministic_actor(cfg.hidden)
    init_actor = actor.init

    def init(key: jax.Array, spec: Spec) -> BCState:
        params = init_actor(key, spec)
        return BCState(actor=params, actor_opt=actor_opt.init(params))

    def act(actor_params: Params, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        return actor.apply(actor_params, obs)

    def policy_loss(actor_params, state: BCState, batch: Batch, key, strength):
        # No constraint knob: ``strength`` is ignored.
        loss = jnp.mean((act(actor_params, batch.observations) - batch.actions) ** 2)
        return loss, {"actor_loss": loss}

    def update(state: BCState, batch: Batch, key: jax.Array, step: jax.Array):
        actor, opt, info = gradient_step(
            policy_loss, state.actor, actor_opt, state.actor_opt, state, batch, key, 0.0
        )
        return BCState(actor, opt), {"actor_loss": info["actor_loss"]}

    return Algorithm(
        name=name,
        strength_name="none",
        target_strength=0.0,
        milder="larger",  # unused: BC has no constraint knob
        init=init,
        update=update,
        init_actor=init_actor,
        actor_optimizer=actor_opt,
        policy_loss=policy_loss,
        policy_update_due=every_step,
        target_actor=lambda state: state.actor,
        deploy_params=lambda state, actor: actor,
        act=act,
        uses_state_normalization=cfg.normalize_states,
        supports_mcep=False,
        config=cfg,
    )
