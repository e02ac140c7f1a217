"""Data making: SAC training (``mcep data collect``) and the D4RL recipes (``mcep data make``).

Submodules are imported lazily so ``mcep data make --help`` does not pay for JAX.
"""

from __future__ import annotations

from typing import Any

from mcep.errors import UserError


def collect_main(argv: list[str]) -> int:
    """``mcep data collect ENV_ID --steps N --out DIR``."""
    import tyro

    from mcep.collect.sac_run import CollectConfig, export_policies, train_sac

    cfg = tyro.cli(CollectConfig, args=argv, prog="mcep data collect")
    if cfg.export_only and cfg.export is None:
        raise UserError("--export-only needs --export DIR")
    if not cfg.export_only:
        summary = train_sac(cfg)
        print(
            f"{cfg.out}: {summary['step']} steps, {summary['episodes']} episodes, "
            f"recent return {summary['recent_return']}, last eval {summary['last_eval']}"
        )
    if cfg.export is not None:
        export_policies(cfg)
    return 0


def make_main(argv: list[str]) -> int:
    """``mcep data make NAME --out PATH``."""
    from mcep.collect.recipes import make_main as _make_main

    return _make_main(argv)


def make_dataset(name: str, size: int | None = None, seed: int = 0, **kwargs: Any):
    """Make a dataset in memory; see :func:`mcep.collect.recipes.make_dataset`."""
    from mcep.collect.recipes import make_dataset as _make_dataset

    return _make_dataset(name, size=size, seed=seed, **kwargs)
