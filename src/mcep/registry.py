"""Algorithm names -> agents. ``X-mcep`` is always the MCEP plug-in around base ``X``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mcep.algos.base import Algorithm
from mcep.mcep import Agent, with_mcep


def _td3bc(cfg: Any) -> Algorithm:
    from mcep.algos.td3bc import make_td3bc

    alpha = 2.5 if cfg.alpha_target is None else cfg.alpha_target
    return make_td3bc(cfg.td3bc, alpha_target=alpha)


def _awac(cfg: Any) -> Algorithm:
    from mcep.algos.awac import make_awac

    lmbda = 1.0 if cfg.lambda_target is None else cfg.lambda_target
    return make_awac(cfg.awac, lambda_target=lmbda)


def _dql(cfg: Any) -> Algorithm:
    from dataclasses import replace

    from mcep.algos.dql import grad_norm_for, make_dql

    dql = cfg.dql
    if dql.grad_norm is None:  # the public code's per-task value
        dql = replace(dql, grad_norm=grad_norm_for(getattr(cfg, "dataset", "") or ""))
    eta = 1.0 if cfg.eta_target is None else cfg.eta_target
    return make_dql(dql, eta_target=eta)


# base name -> (builder from the train config, name of that config's eval-strength field)
BASES: dict[str, tuple[Callable[[Any], Algorithm], str]] = {
    "td3bc": (_td3bc, "alpha_eval"),
    "awac": (_awac, "lambda_eval"),
    "dql": (_dql, "eta_eval"),
}


def algorithm_names() -> list[str]:
    return [n for base in BASES for n in (base, f"{base}-mcep")]


def build_agent(name: str, cfg: Any) -> Agent:
    """The agent for ``name`` ("td3bc", "td3bc-mcep", ...) with hyper-parameters from ``cfg``."""
    from mcep.errors import UserError

    base_name, mcep = (name[: -len("-mcep")], True) if name.endswith("-mcep") else (name, False)
    if base_name not in BASES:
        raise UserError(f"unknown algorithm {name!r}; expected one of {algorithm_names()}")
    builder, strength_field = BASES[base_name]
    base = builder(cfg)
    strengths: tuple[float, ...] = ()
    if mcep:
        given = getattr(cfg, strength_field, None)
        strengths = tuple(given) if given else (base.default_eval_strength,)
    return with_mcep(base, strengths, eval_actor_lr=getattr(cfg, "eval_actor_lr", None), name=name)
