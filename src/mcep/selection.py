"""Inference-time action selection with the run's critic (paper section 5.4 and appendix).

For each observation, N candidate actions are scored with the pessimistic critic value
``q_value`` (min over the critic ensemble) and one is kept:

- ``argmax``: the candidate of highest Q;
- ``softmax``: a candidate drawn with probability softmax(Q / temperature), the Critic Weighted
  Policy (CWP) of Wang et al. (2020, Critic Regularized Regression);
- ``none``: no selection, the policy's own ``act`` (what training-time evaluation deploys).

Candidates are either the policy's action plus Gaussian noise, clipped to the action bounds
(``noise``: what the paper does for TD3BC and TD3BC-MCEP), or N draws of a stochastic policy
(``sample``: what Diffusion-QL's own deployment does). ``auto`` takes ``sample`` where the base
algorithm has a sampler (AWAC, DQL) and ``noise`` otherwise. The critic is the algorithm's
``critic_params(state)``: the online critic for TD3BC and AWAC (the one their actors train
against; the paper does not say), the target critics for DQL (as its public code selects).

Everything here is a pure function of its inputs and jittable; nothing prints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import jax
import jax.numpy as jnp

from mcep.algos.base import Algorithm, Params

ACTION_BOUND = 1.0  # the default action bound: candidates are clipped to [-it, it]


@dataclass(frozen=True)
class SelectionConfig:
    """How a deployed policy picks its action among candidates scored by the critic."""

    method: Literal["none", "argmax", "softmax"] = "none"
    """none: the policy's own action; argmax: the highest-Q candidate; softmax: a candidate
    drawn with probability softmax(Q / temperature) (Critic Weighted Policy)."""
    num_candidates: int = 50
    """Candidate actions per observation (N; the paper tries 20, 50, 100; DQL uses 50)."""
    noise_std: float = 0.05
    """Std of the Gaussian noise added to the policy's action for ``noise`` candidates (the
    paper tries 0.01, 0.02, 0.05, 0.1)."""
    temperature: float = 1.0
    """Softmax temperature (Diffusion-QL's value, 1.0); -> 0 approaches argmax."""
    candidates: Literal["auto", "noise", "sample"] = "auto"
    """noise: policy action + Gaussian noise, clipped to [-1, 1]; sample: N draws of a
    stochastic policy (AWAC, DQL); auto: sample where the algorithm has a sampler, else noise."""


def _base(agent_or_base: Any) -> Algorithm:
    return agent_or_base if isinstance(agent_or_base, Algorithm) else agent_or_base.base


def candidate_mode(agent_or_base: Any, cfg: SelectionConfig) -> str:
    """ "noise" or "sample": ``cfg.candidates`` with ``auto`` resolved for this algorithm."""
    if cfg.candidates == "auto":
        return "noise" if _base(agent_or_base).sample is None else "sample"
    return cfg.candidates


def check_selection(agent_or_base: Any, cfg: SelectionConfig) -> None:
    """Raise ValueError, naming the setting, if ``cfg`` cannot run on this algorithm."""
    if cfg.method not in ("none", "argmax", "softmax"):
        raise ValueError(f"selection method {cfg.method!r}: expected none, argmax or softmax")
    if cfg.candidates not in ("auto", "noise", "sample"):
        raise ValueError(f"candidates {cfg.candidates!r}: expected auto, noise or sample")
    if cfg.method == "none":
        return
    base = _base(agent_or_base)
    if base.q_value is None or base.critic_params is None:
        raise ValueError(f"{base.name} has no critic: it supports only selection method none")
    if cfg.num_candidates < 1:
        raise ValueError(f"num_candidates must be >= 1, got {cfg.num_candidates}")
    if cfg.noise_std < 0:
        raise ValueError(f"noise_std must be >= 0, got {cfg.noise_std}")
    if cfg.method == "softmax" and not cfg.temperature > 0:
        raise ValueError(f"temperature must be > 0, got {cfg.temperature}")
    if cfg.candidates == "sample" and base.sample is None:
        raise ValueError(
            f"candidates 'sample': {base.name}'s policy is deterministic; use noise (or auto)"
        )


def candidate_actions(
    agent_or_base: Any,
    params: Params,
    obs: jax.Array,
    key: jax.Array,
    cfg: SelectionConfig,
    max_action: float = ACTION_BOUND,
) -> jax.Array:
    """(B, N, act_dim) candidate actions for observations ``obs`` (B, obs_dim); noise
    candidates are clipped to the action bound ``max_action`` (the run's)."""
    base, n = _base(agent_or_base), cfg.num_candidates
    batch = obs.shape[0]
    if candidate_mode(base, cfg) == "sample":
        # State b's N draws are rows b*N .. b*N + N - 1.
        flat = base.sample(params, jnp.repeat(obs, n, axis=0), key)
        return flat.reshape(batch, n, -1)
    k_act, k_noise = jax.random.split(key)
    action = base.act(params, obs, k_act)
    noise = cfg.noise_std * jax.random.normal(k_noise, (batch, n, action.shape[-1]))
    return jnp.clip(action[:, None] + noise, -max_action, max_action)


def choose(q: jax.Array, key: jax.Array, method: str, temperature: float = 1.0) -> jax.Array:
    """Index (B,) of the kept candidate per row of scores ``q`` (B, N)."""
    if method == "argmax":
        return jnp.argmax(q, axis=-1)
    if method == "softmax":
        return jax.random.categorical(key, q / temperature, axis=-1)
    raise ValueError(f"choose: method {method!r}, expected argmax or softmax")


def select_actions(
    agent_or_base: Any,
    params: Params,
    critic_params: Params,
    obs: jax.Array,
    key: jax.Array,
    cfg: SelectionConfig,
    max_action: float = ACTION_BOUND,
) -> jax.Array:
    """Actions (B, act_dim) for observations ``obs`` (B, obs_dim) under selection ``cfg``.

    ``agent_or_base``: an Agent or its base Algorithm. ``params``: one policy's deploy
    parameters (what ``act`` takes); ``critic_params``: the base state's
    ``critic_params(state)``. With method ``none`` this is exactly ``act(params, obs, key)``.
    """
    base = _base(agent_or_base)
    if cfg.method == "none":
        return base.act(params, obs, key)
    k_cand, k_pick = jax.random.split(key)
    cands = candidate_actions(base, params, obs, k_cand, cfg, max_action)
    batch, n, act_dim = cands.shape
    q = base.q_value(
        critic_params, jnp.repeat(obs, n, axis=0), cands.reshape(batch * n, act_dim)
    ).reshape(batch, n)
    idx = choose(q, k_pick, cfg.method, cfg.temperature)
    return cands[jnp.arange(batch), idx]


# ----------------------------------------------------------------------------------------------
# evaluation of every policy slot of a run (used by ``mcep evaluate``)


def selection_params(agent: Any, state: Any) -> dict[str, Params]:
    """One seed's ``{"deploy": every slot's deploy params, "critic": the critic per slot}``,
    both with a leading slot axis (every slot of a run shares its one critic)."""
    deploy = agent.deploy_params(state)
    n_slots = len(agent.slots)
    critic = agent.base.critic_params(state.base)
    critic = jax.tree.map(lambda x: jnp.broadcast_to(x, (n_slots, *x.shape)), critic)
    return {"deploy": deploy, "critic": critic}


def make_selecting_policy_fn(
    agent: Any, obs_mean, obs_std, cfg: SelectionConfig, max_action: float = ACTION_BOUND
):
    """jit(f)(stacked ``selection_params`` (P, ...), obs (P, E, obs_dim), key) -> (P, E, A).

    Observations are normalised as the policies and critic saw them in training; like
    ``mcep.train.make_policy_fn`` each policy gets its own key.
    """
    mean, std = jnp.asarray(obs_mean), jnp.asarray(obs_std)

    def act_all(params, obs, key):
        keys = jax.random.split(key, obs.shape[0])

        def one(deploy, critic, o, k):
            return select_actions(agent.base, deploy, critic, o, k, cfg, max_action)

        return jax.vmap(one)(params["deploy"], params["critic"], (obs - mean) / std, keys)

    return jax.jit(act_all)


def describe(agent_or_base: Any, cfg: SelectionConfig) -> str:
    """One line saying which action selection produced a set of numbers."""
    if cfg.method == "none":
        base = _base(agent_or_base)
        text = "none (each policy's own action"
        dql = base.config if base.name == "dql" else None
        if dql is not None and getattr(dql, "eval_selection", "sample") != "sample":
            text += (
                f": DQL's {dql.eval_selection} over {dql.eval_candidates} samples, "
                f"temperature {dql.eval_temperature:g}"
            )
        return text + ")"
    if candidate_mode(agent_or_base, cfg) == "noise":
        source = f"policy action + N(0, {cfg.noise_std:g}^2) noise, clipped to [-1, 1]"
    else:
        source = "samples of the policy"
    how = "argmax" if cfg.method == "argmax" else f"softmax, temperature {cfg.temperature:g}"
    return f"{how} of min-ensemble Q over {cfg.num_candidates} candidates ({source})"


def selection_record(agent_or_base: Any, cfg: SelectionConfig) -> dict[str, Any]:
    """The selection as a JSON-able dict (only the settings that were used)."""
    if cfg.method == "none":
        return {"method": "none"}
    rec: dict[str, Any] = {
        "method": cfg.method,
        "num_candidates": cfg.num_candidates,
        "candidates": candidate_mode(agent_or_base, cfg),
    }
    if rec["candidates"] == "noise":
        rec["noise_std"] = cfg.noise_std
    if cfg.method == "softmax":
        rec["temperature"] = cfg.temperature
    return rec
