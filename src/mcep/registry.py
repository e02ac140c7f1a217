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


def _cql(cfg: Any) -> Algorithm:
    from mcep.algos.cql import make_cql

    weight = 5.0 if cfg.cql_min_q_weight is None else cfg.cql_min_q_weight
    return make_cql(cfg.cql, min_q_weight=weight)


def _crr(cfg: Any) -> Algorithm:
    from mcep.algos.crr import make_crr

    beta = 1.0 if cfg.crr_beta_target is None else cfg.crr_beta_target
    return make_crr(cfg.crr, beta_target=beta)


def _bc(cfg: Any) -> Algorithm:
    from mcep.algos.bc import make_bc

    return make_bc(cfg.bc, name="bc")


def _bc10(cfg: Any) -> Algorithm:
    from mcep.algos.bc import make_bc

    # The same learner; train.py keeps only the top --bc-top-fraction episodes for it.
    return make_bc(cfg.bc, name="bc-10")


def _iql(cfg: Any) -> Algorithm:
    from mcep.algos.iql import make_iql

    beta = 3.0 if cfg.beta_target is None else cfg.beta_target
    return make_iql(cfg.iql, beta_target=beta, run_steps=getattr(cfg, "steps", None))


def _eql(cfg: Any) -> Algorithm:
    from mcep.algos.eql import make_eql

    beta = 3.0 if cfg.beta_target is None else cfg.beta_target
    return make_eql(cfg.eql, beta_target=beta, run_steps=getattr(cfg, "steps", None))


# base name -> (builder from the train config, name of that config's eval-strength field;
# None for bases without an MCEP variant)
BASES: dict[str, tuple[Callable[[Any], Algorithm], str | None]] = {
    "td3bc": (_td3bc, "alpha_eval"),
    "awac": (_awac, "lambda_eval"),
    "dql": (_dql, "eta_eval"),
    "cql": (_cql, None),
    "crr": (_crr, "crr_beta_eval"),
    "bc": (_bc, None),
    "bc-10": (_bc10, None),
    "iql": (_iql, "beta_eval"),
    "eql": (_eql, "beta_eval"),
}


def algorithm_names() -> list[str]:
    return [
        n
        for base, (_, field) in BASES.items()
        for n in ((base, f"{base}-mcep") if field is not None else (base,))
    ]


def build_agent(name: str, cfg: Any) -> Agent:
    """The agent for ``name`` ("td3bc", "td3bc-mcep", ...) with hyper-parameters from ``cfg``."""
    from mcep.errors import UserError

    base_name, mcep = (name[: -len("-mcep")], True) if name.endswith("-mcep") else (name, False)
    if base_name not in BASES:
        raise UserError(f"unknown algorithm {name!r}; expected one of {algorithm_names()}")
    builder, strength_field = BASES[base_name]
    base = builder(cfg)
    strengths: tuple[float, ...] = ()
    if mcep and (not base.supports_mcep or strength_field is None):
        raise UserError(
            f"algorithm {name!r}: {base_name} has no MCEP variant; use --algo {base_name} "
            f"(MCEP variants: {', '.join(n for n in algorithm_names() if n.endswith('-mcep'))})"
        )
    if mcep:
        given = getattr(cfg, strength_field, None)
        strengths = tuple(given) if given else (base.default_eval_strength,)
    return with_mcep(base, strengths, eval_actor_lr=getattr(cfg, "eval_actor_lr", None), name=name)
