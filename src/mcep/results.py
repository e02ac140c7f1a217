"""``mcep results``: regenerate every committed table and figure under ``results/`` from the
committed raw files (what ``make results`` runs). Running it twice writes the same bytes."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

# The matplotlib that drew the committed figures: `make results` with another version draws
# the same figures in other PNG bytes (the tables do not depend on it).
FIGURES_MATPLOTLIB = "3.11.2"


@dataclass
class ResultsConfig:
    """Regenerate the tables and figures under results/ from the raw files committed there."""

    root: str = "results"
    """The results folder."""


def run_directories(root: Path) -> list[Path]:
    """Committed run directories (config.json, run.json, metrics.jsonl) outside table1-v5 and
    humanoid-v5, whose job folders feed their own tables instead."""
    found = []
    for cfg in sorted(root.rglob("config.json")):
        run = cfg.parent
        if (run / "run.json").is_file() and (run / "metrics.jsonl").is_file():
            if not {"table1-v5", "humanoid-v5"} & set(run.relative_to(root).parts):
                found.append(run)
    return found


def regenerate(root: Path) -> list[Path]:
    from mcep.collect.recipes import write_results_table
    from mcep.experiments.bench_tables import write_bench_tables
    from mcep.experiments.choose_tally import write_tally
    from mcep.experiments.humanoid import write_comparison, write_dataset_table
    from mcep.experiments.progress import write_progress
    from mcep.experiments.table1 import write_all
    from mcep.report import read_metrics, write_report

    written = []
    for run in run_directories(root):
        write_report(read_metrics(run / "metrics.jsonl"), run, run.name)
        written += [run / "summary.md", run / "curves.png"]
    if list((root / "datasets").glob("*-v5.json")):
        written.append(write_results_table(root / "datasets"))
        written += write_dataset_table(root / "datasets")
    if (root / "bench").is_dir():
        written += write_bench_tables(root / "bench")
    if (root / "table1-v5").is_dir():
        written += write_all(root / "table1-v5")
    if (root / "humanoid-v5").is_dir():
        written += write_comparison(root / "humanoid-v5")
    if (root / "choose" / "table1-v5").is_dir():
        written.append(write_tally(root / "choose" / "table1-v5", "results/choose/table1-v5"))
    progress = write_progress(root, root.resolve().parent / "configs" / "sweeps")
    if progress is not None:
        written.append(progress)
    return written


def main(argv: list[str]) -> int:
    cfg = tyro.cli(ResultsConfig, args=argv, prog="mcep results")
    for path in regenerate(Path(cfg.root)):
        print(path)
    return 0
