"""``mcep demo``: make a small Hopper-v5 dataset, train TD3BC-MCEP briefly, print the scores.

Uses the built-in hopper-medium-v5 recipe when its committed behaviour policy is present,
otherwise uniform-random Hopper-v5 data. Everything goes under ``--out`` (default runs/demo);
a previous demo run there is replaced.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import tyro


@dataclass
class DemoConfig:
    """Make a small Hopper-v5 dataset, train TD3BC-MCEP on it, evaluate both policies."""

    out: str = "runs/demo"
    """Directory for the dataset and the run (a previous demo there is replaced)."""
    dataset_size: int = 50_000
    """Transitions in the made dataset."""
    steps: int = 10_000
    """Training updates."""
    eval_every: int = 5_000
    """Evaluate both policies every this many updates."""
    eval_episodes: int = 10
    """Episodes per policy per evaluation."""
    seed: int = 0
    """Seed of the dataset and of training."""
    progress: bool = True
    """Show progress bars."""


def pick_dataset() -> str:
    from mcep.collect.recipes import policy_stem

    medium = policy_stem("Hopper-v5", "medium")
    if medium.with_suffix(".npz").exists() and medium.with_suffix(".json").exists():
        return "hopper-medium-v5"
    return "hopper-random-v5"


def final_table(metrics_path: Path) -> tuple[str, list[dict]]:
    from mcep.report import format_table

    rows = [json.loads(ln) for ln in metrics_path.read_text().splitlines() if ln]
    evals = [r for r in rows if "policy" in r]
    last = max(r["step"] for r in evals)
    final = [r for r in evals if r["step"] == last]
    table = format_table(
        ["policy", "strength", "return (mean +- std)", "normalized score"],
        [
            [
                f"{r['policy']} policy",
                f"{r['strength_name']}={r['strength']:g}",
                f"{r['return_mean']:.1f} +- {r['return_std']:.1f}",
                "-" if r["normalized_score"] is None else f"{r['normalized_score']:.1f}",
            ]
            for r in final
        ],
    )
    return table, final


def main(argv: list[str]) -> int:
    from mcep.algos.td3bc import TD3BCMCEPConfig
    from mcep.collect import make_dataset
    from mcep.config import RunOptions, TrainConfig
    from mcep.train import train

    cfg = tyro.cli(DemoConfig, args=argv, prog="mcep demo")
    t0 = time.perf_counter()
    out = Path(cfg.out)
    name = pick_dataset()
    data_path = out / f"{name}-{cfg.dataset_size}-seed{cfg.seed}.hdf5"
    if not data_path.exists():
        print(f"making {name} ({cfg.dataset_size} transitions) -> {data_path}")
        made = make_dataset(name, size=cfg.dataset_size, seed=cfg.seed, progress=cfg.progress)
        made.write_d4rl(data_path)
    run_dir = out / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run = RunOptions(
        dataset=str(data_path),
        env="Hopper-v5",
        steps=cfg.steps,
        seeds=(cfg.seed,),
        eval_every=cfg.eval_every,
        eval_episodes=cfg.eval_episodes,
        out=str(run_dir),
        progress=cfg.progress,
    )
    train_cfg = TrainConfig("td3bc-mcep", run, TD3BCMCEPConfig())
    print(f"training td3bc-mcep for {cfg.steps} updates -> {run_dir}")
    train(train_cfg)
    table, final = final_table(run_dir / "metrics.jsonl")
    r0 = final[0]
    print()
    print(
        f"TD3BC-MCEP on {name} (Hopper-v5), seed {cfg.seed}, after {r0['step']} updates, "
        f"{r0['episodes']} episodes per policy:"
    )
    print(table)
    print(f"normalized with {r0['reference_scores']}")
    print("target policy: feeds the critic's TD target; evaluation policy: the deployed one.")
    print(f"demo finished in {time.perf_counter() - t0:.0f} s; run directory {run_dir}")
    return 0
