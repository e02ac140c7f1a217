"""The MCEP plug-in: evaluation policies trained against a base algorithm's critic.

``with_mcep(base, strengths)`` wraps any :class:`~mcep.algos.base.Algorithm`. Its update runs
the base update untouched (critic + target policy), then, whenever the base takes a policy
step, one step of every evaluation policy against the *updated* critic with the milder
constraint strengths. Evaluation policies never enter the TD target, so K strengths share one
critic and one run yields a whole strength sweep (Algorithm 1 of the paper).

The base's random stream never depends on the evaluation policies: they draw their keys from
``fold_in(key, EVAL_STREAM)``. With that, the base's critic and target policy evolve bitwise
as in a run of the base alone (tested).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from mcep.algos.base import Algorithm, Batch, Params, Spec, gradient_step
from mcep.errors import McepWarning

EVAL_STREAM = 0x3CE9  # fold-in constant separating the evaluation policies' key stream


class StricterEvaluationWarning(McepWarning):
    """An evaluation strength constrains more than the target policy's."""


class AgentState(NamedTuple):
    base: Any
    eval_actors: Params  # leading axis: one entry per evaluation strength (may be empty)
    eval_opt: Any


class PolicySlot(NamedTuple):
    role: str  # "target" or "evaluation"
    strength: float  # its constraint value (alpha, lambda or eta)


@dataclass(frozen=True)
class Agent:
    """A base algorithm plus zero or more evaluation policies; the training loop's unit."""

    name: str
    base: Algorithm
    eval_strengths: tuple[float, ...]
    eval_optimizer: optax.GradientTransformation

    @property
    def slots(self) -> tuple[PolicySlot, ...]:
        """Every deployable policy of the run, target first."""
        target = PolicySlot("target", float(self.base.target_strength))
        return (target, *(PolicySlot("evaluation", float(s)) for s in self.eval_strengths))

    @property
    def num_eval(self) -> int:
        return len(self.eval_strengths)

    def init(self, key: jax.Array, spec: Spec) -> AgentState:
        base_state = self.base.init(key, spec)
        k = max(self.num_eval, 1)
        if self.base.eval_init_from_target:
            actor = self.base.target_actor(base_state)
            actors = jax.tree.map(lambda x: jnp.stack([x] * k), actor)
        else:
            keys = jax.random.split(jax.random.fold_in(key, EVAL_STREAM), k)
            actors = jax.vmap(lambda kk: self.base.init_actor(kk, spec))(keys)
        opt = jax.vmap(self.eval_optimizer.init)(actors)
        if self.num_eval == 0:  # keep the pytree shape uniform but empty
            actors = jax.tree.map(lambda x: x[:0], actors)
            opt = jax.tree.map(lambda x: x[:0], opt)
        return AgentState(base_state, actors, opt)

    def update(self, state: AgentState, batch: Batch, key: jax.Array, step: jax.Array):
        base_state, metrics = self.base.update(state.base, batch, key, step)
        if self.num_eval == 0:
            return AgentState(base_state, state.eval_actors, state.eval_opt), metrics

        loss_fn = self.base.eval_policy_loss or self.base.policy_loss
        strengths = jnp.asarray(self.eval_strengths, jnp.float32)
        keys = jax.random.split(jax.random.fold_in(key, EVAL_STREAM), self.num_eval)
        context = ()
        if self.base.eval_policy_loss is None and self.base.policy_context is not None:
            # Out here rather than in the evaluation step's cond: the same computation as the
            # one in the base update's policy step, which XLA then computes once for both.
            context = (self.base.policy_context(base_state, batch),)

        def one(actor, opt_state, k, strength):
            actor, opt_state, info = gradient_step(
                loss_fn,
                actor,
                self.eval_optimizer,
                opt_state,
                base_state,
                batch,
                k,
                strength,
                *context,
            )
            return actor, opt_state, info["actor_loss"]

        def step_all(operand):
            actors, opt_state = operand
            return jax.vmap(one)(actors, opt_state, keys, strengths)

        def skip(operand):
            actors, opt_state = operand
            return actors, opt_state, jnp.zeros((self.num_eval,), jnp.float32)

        actors, opt_state, eval_loss = jax.lax.cond(
            self.base.policy_update_due(step), step_all, skip, (state.eval_actors, state.eval_opt)
        )
        return AgentState(base_state, actors, opt_state), {**metrics, "eval_actor_loss": eval_loss}

    def deploy_params(self, state: AgentState) -> Params:
        """Parameters of every slot, stacked on a leading axis in ``slots`` order."""
        target = self.base.deploy_params(state.base, self.base.target_actor(state.base))
        if self.num_eval == 0:
            return jax.tree.map(lambda x: x[None], target)
        evals = jax.vmap(lambda a: self.base.deploy_params(state.base, a))(state.eval_actors)
        return jax.tree.map(lambda t, e: jnp.concatenate([t[None], e]), target, evals)


def with_mcep(
    base: Algorithm,
    eval_strengths: Sequence[float] = (),
    eval_actor_lr: float | None = None,
    name: str | None = None,
    warn_stricter: bool = True,
) -> Agent:
    """Wrap ``base`` with evaluation policies at ``eval_strengths`` (none: the plain base).

    An evaluation strength that is *stricter* than the target's gets a warning, not an error:
    ablations (the paper's Figure 7) train such policies on purpose (``warn_stricter=False``
    when a trained run is only being loaded).
    """
    sign = {"larger": 1.0, "smaller": -1.0}[base.milder]
    stricter = [s for s in eval_strengths if sign * (float(s) - base.target_strength) < 0]
    if stricter and warn_stricter:
        warnings.warn(
            f"{base.name}: evaluation {base.strength_name} {', '.join(f'{s:g}' for s in stricter)}"
            f" constrains more than the target's {base.target_strength:g} ({base.milder} "
            f"{base.strength_name} is milder); the evaluation policy is then no milder",
            StricterEvaluationWarning,
            stacklevel=2,
        )
    opt = (
        base.actor_optimizer if eval_actor_lr is None else base.make_actor_optimizer(eval_actor_lr)
    )
    strengths = tuple(float(s) for s in eval_strengths)
    return Agent(name or base.name + ("-mcep" if strengths else ""), base, strengths, opt)
