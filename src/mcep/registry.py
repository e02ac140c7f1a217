"""Algorithm names -> their config class and builder. ``X-mcep`` is the MCEP plug-in around X.

Every hyper-parameter, strengths included, is a field of the name's config class, with its
default there; nothing is decided here.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mcep.algos.base import Algorithm
from mcep.mcep import Agent, with_mcep


@dataclass(frozen=True)
class Entry:
    """One ``mcep train`` algorithm."""

    config: type  # its config dataclass (frozen)
    build: Callable[[Any], Algorithm]  # config -> the base algorithm
    target_field: str | None  # the config field of the target policy's strength
    eval_field: str | None  # X-mcep: the config field of the evaluation strengths
    summary: str  # one line for `mcep train --help`


@functools.cache
def entries() -> dict[str, Entry]:
    from mcep.algos import awac, bc, cql, crr, dql, eql, iql, td3bc

    def pair(name, cfg, mcep_cfg, build, strength, what):
        return {
            name: Entry(cfg, build, f"{strength}_target", None, what),
            f"{name}-mcep": Entry(
                mcep_cfg,
                build,
                f"{strength}_target",
                f"{strength}_eval",
                f"{what} + MCEP evaluation policies",
            ),
        }

    return {
        **pair("td3bc", td3bc.TD3BCConfig, td3bc.TD3BCMCEPConfig, td3bc.make_td3bc, "alpha",
               "TD3+BC"),
        **pair("awac", awac.AWACConfig, awac.AWACMCEPConfig, awac.make_awac, "lambda",
               "AWAC"),
        **pair("dql", dql.DQLConfig, dql.DQLMCEPConfig, dql.make_dql, "eta",
               "Diffusion-QL"),
        **pair("iql", iql.IQLConfig, iql.IQLMCEPConfig, iql.make_iql, "beta",
               "Implicit Q-Learning"),
        **pair("eql", eql.EQLConfig, eql.EQLMCEPConfig, eql.make_eql, "beta",
               "Extreme Q-Learning"),
        **pair("crr", crr.CRRConfig, crr.CRRMCEPConfig, crr.make_crr, "beta",
               "Critic Regularized Regression"),
        "cql": Entry(cql.CQLConfig, cql.make_cql, "min_q_weight", None,
                     "Conservative Q-Learning (no MCEP variant)"),
        "bc": Entry(bc.BCConfig, functools.partial(bc.make_bc, name="bc"), None, None,
                    "behaviour cloning"),
        "bc-10": Entry(bc.BC10Config, functools.partial(bc.make_bc, name="bc-10"), None, None,
                       "behaviour cloning on the top 10% of episodes by return"),
    }  # fmt: skip


def algorithm_names() -> list[str]:
    return list(entries())


def entry(name: str) -> Entry:
    from mcep.errors import UserError

    found = entries().get(name)
    base = name.removesuffix("-mcep")
    if found is None and name != base and base in entries():
        raise UserError(
            f"algorithm {name!r}: {base} has no MCEP variant (no policy constraint to relax, or "
            f"no critic); use {base}. MCEP variants: "
            + ", ".join(n for n in entries() if n.endswith("-mcep"))
        )
    if found is None:
        raise UserError(f"unknown algorithm {name!r}; expected one of {', '.join(entries())}")
    return found


def default_config(name: str) -> Any:
    """The config of ``name`` with every default."""
    return entry(name).config()


def build_agent(name: str, params: Any, warn_stricter: bool = True) -> Agent:
    """The agent for ``name`` ("td3bc", "td3bc-mcep", ...) from its config ``params``."""
    e = entry(name)
    if not isinstance(params, e.config):
        raise TypeError(f"{name} takes a {e.config.__name__}, got {type(params).__name__}")
    base = e.build(params)
    strengths = tuple(getattr(params, e.eval_field)) if e.eval_field else ()
    # A resolved config always names the lr; make_actor_optimizer keeps the base's schedule and
    # clip (IQL's decay, DQL's clip), so at the base's own lr it is the base's optimiser.
    lr = getattr(params, "eval_actor_lr", None)
    return with_mcep(base, strengths, eval_actor_lr=lr, name=name, warn_stricter=warn_stricter)
