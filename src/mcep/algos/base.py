"""The contract every base algorithm fulfils, so that MCEP (mcep.py) can wrap any of them.

A base algorithm owns its critic and its target policy. Everything is a pure function over
explicit pytrees; nothing here prints, reads files or holds state.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import optax

Params = Any
State = Any
Metrics = dict[str, jax.Array]


class Spec(NamedTuple):
    """What the networks need to know about the data."""

    obs_dim: int
    act_dim: int
    max_action: float = 1.0


class RunFacts(NamedTuple):
    """What a config's automatic values follow from (``resolved(facts)`` of a config class)."""

    dataset: str  # the dataset path or id, as given
    steps: int  # the run's number of updates
    act_dim: int


class Batch(NamedTuple):
    observations: jax.Array  # (B, obs_dim)
    actions: jax.Array  # (B, act_dim)
    rewards: jax.Array  # (B,)
    next_observations: jax.Array  # (B, obs_dim)
    dones: jax.Array  # (B,) 1.0 = terminal


@dataclass(frozen=True)
class Algorithm:
    """A base offline RL algorithm as a bundle of pure functions.

    ``policy_loss(actor_params, state, batch, key, strength)`` is the algorithm's policy
    improvement objective at constraint ``strength``, evaluated against the critic held in
    ``state`` (the *updated* base state). The base uses it for its own target policy with
    ``target_strength``; the MCEP plug-in reuses it, with milder strengths, for evaluation
    policies (or uses ``eval_policy_loss`` where the paper gives the evaluation policy its own
    objective, as for AWAC).
    """

    name: str
    strength_name: str  # "alpha", "lambda", "eta" or "beta": what the constraint knob is called
    target_strength: float
    # Which way of the strength relaxes the constraint: "larger" (TD3BC's alpha, DQL's eta,
    # IQL's beta) or "smaller" (AWAC's lambda, CRR's beta).
    milder: str
    init: Callable[[jax.Array, Spec], State]
    # update(state, batch, key, step): one critic step and, when due, one target-policy step.
    # ``step`` is the global update index, the same for every vmapped seed, so a delayed
    # policy step stays a real ``lax.cond`` under vmap instead of becoming a select.
    update: Callable[[State, Batch, jax.Array, jax.Array], tuple[State, Metrics]]
    init_actor: Callable[[jax.Array, Spec], Params]
    actor_optimizer: optax.GradientTransformation
    policy_loss: Callable[..., tuple[jax.Array, Metrics]]
    # Is a policy step due at global update index ``step`` (policy delay)?
    policy_update_due: Callable[[jax.Array], jax.Array]
    target_actor: Callable[[State], Params]
    # Parameters a deployed policy needs: an actor plus, e.g., the critic for Q-based selection.
    deploy_params: Callable[[State, Params], Params]
    # act(deploy_params, obs (B, obs_dim), key) -> actions (B, act_dim); deterministic ones
    # ignore the key.
    act: Callable[[Params, jax.Array, jax.Array], jax.Array]
    eval_policy_loss: Callable[..., tuple[jax.Array, Metrics]] | None = None
    # policy_context(state, batch): the part of ``policy_loss`` that depends on neither the actor
    # nor the strength (IQL's advantage Q - V, CRR's Q of the data actions), which policy_loss
    # then takes as a sixth argument instead of computing it. The plug-in computes it once per
    # update, next to the base's own, for all evaluation policies; only for algorithms whose
    # policy steps every update (it is computed whether or not a step is due).
    policy_context: Callable[[State, Batch], Any] | None = None
    # Evaluation policies start from the target policy's initial weights (AWAC's code does).
    eval_init_from_target: bool = False
    uses_state_normalization: bool = False
    # False for algorithms without a critic to train evaluation policies against (BC), or
    # whose actor has no policy constraint to relax (CQL): the registry refuses
    # "<name>-mcep" for them.
    supports_mcep: bool = True
    # Locomotion reward scaling r * 1000 / (max - min episode return), as the authors' code
    # (built on jaxrl) does for TD3BC and AWAC; DQL's public code does not.
    scales_rewards: bool = False
    # The actor optimiser at another learning rate (for --eval-actor-lr): keeps, e.g., DQL's
    # gradient clip.
    make_actor_optimizer: Callable[[float], optax.GradientTransformation] = optax.adam
    # For inference-time action selection (argmax / softmax over candidate actions) and Q
    # diagnostics: the critic's parameters out of a base state, and
    # q_value(critic_params, obs (B, obs_dim), actions (B, act_dim)) -> (B,), the pessimistic
    # (min over the ensemble) value. None for algorithms without a critic (BC).
    critic_params: Callable[[State], Params] | None = None
    q_value: Callable[[Params, jax.Array, jax.Array], jax.Array] | None = None
    # sample(deploy_params, obs (B, obs_dim), key) -> actions (B, act_dim): one draw of a
    # stochastic policy per observation (candidates for action selection); None for
    # deterministic actors.
    sample: Callable[[Params, jax.Array, jax.Array], jax.Array] | None = None
    config: Any = None


def gradient_step(loss_fn, params: Params, optimizer, opt_state, *args):
    """One optimiser step on ``loss_fn(params, *args) -> (loss, info)``.

    Returns (new params, new optimiser state, info).
    """
    grads, info = jax.grad(loss_fn, has_aux=True)(params, *args)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, info


def init_actor_critic(key, spec: Spec, init_actor, critic_net, actor_opt, critic_opt) -> dict:
    """The fields every actor-critic state starts with: actor and critic from split keys (actor
    first), the critic's target a copy of it, and both optimiser states. Unpack into a state:
    ``State(**init_actor_critic(...), extra=...)``."""
    import jax.numpy as jnp

    k_actor, k_critic = jax.random.split(key)
    actor = init_actor(k_actor, spec)
    critic = critic_net.init(k_critic, jnp.zeros((1, spec.obs_dim)), jnp.zeros((1, spec.act_dim)))
    return {
        "critic": critic,
        "critic_target": critic,
        "critic_opt": critic_opt.init(critic),
        "actor": actor,
        "actor_opt": actor_opt.init(actor),
    }


def soft_update(target: Params, online: Params, tau: float) -> Params:
    """Polyak averaging: target <- (1 - tau) target + tau online."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def every_step(step: jax.Array) -> jax.Array:
    """``policy_update_due`` of algorithms without a policy delay (elementwise on step arrays)."""
    return step >= 0
