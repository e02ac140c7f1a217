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


# README.md's block between these lines is written by `mcep results`, from the verdicts that
# the generated claim pages state (a README without them is left alone)
README_BEGIN = (
    "<!-- begin: written by `make results` from the pages it links; edit their generators "
    "(src/mcep/results.py), not this block -->"
)
README_END = "<!-- end: written by `make results` -->"


def _sections(text: str) -> dict[str, list[str]]:
    """A generated page's level-2 headings -> the lines under each, up to the next one."""
    found: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        if line.startswith("## "):
            current = found[line] = []
        elif current is not None:
            current.append(line)
    return found


def _budget(lines: list[str]) -> str:
    """A page's "Budget: ..." line as a clause: "budget: ...", without its full stop."""
    line = next(ln for ln in lines if ln.startswith("Budget:")).rstrip(".")
    return line[0].lower() + line[1:]


def readme_summary(root: Path) -> str:
    """What the paper claims and whether our runs support it so far: the verdict lines of
    results/table1-v5/claims.md and of results/humanoid-v5/comparison.md, with their budgets."""
    parts = ["### What our runs show so far", ""]
    claims = root / "table1-v5" / "claims.md"
    if claims.is_file():
        text = claims.read_text()
        parts += [
            "**The paper's claims, on our v5 datasets of Hopper, HalfCheetah and Walker2d**"
            " ([`results/table1-v5/claims.md`](results/table1-v5/claims.md) has the numbers; "
            f"{_budget(text.splitlines())})",
            "",
        ]
        for heading, lines in _sections(text).items():
            if heading.startswith("## ("):
                verdicts = [v[2:].rstrip(".") for v in lines if v.startswith("- verdict")]
                parts.append(f"- {heading[3:]}: " + "; ".join(verdicts) + ".")
        parts.append("")
    comparison = root / "humanoid-v5" / "comparison.md"
    if comparison.is_file():
        sections = _sections(comparison.read_text())
        heading = next(h for h in sections if h.startswith("## The paper's finding"))
        lines = sections[heading]
        parts += [
            f"**{heading[3:]}, on our Humanoid-v5 datasets** ([`results/humanoid-v5/comparison.md`]"
            f"(results/humanoid-v5/comparison.md); normalised scores, {_budget(lines)})",
            "",
            *(ln for ln in lines if ln.startswith("- ")),
            "",
        ]
    return "\n".join(parts).rstrip("\n")


def write_readme_summary(readme: Path, root: Path) -> Path | None:
    """Rewrite README.md's generated block, if it has one."""
    if not readme.is_file():
        return None
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        return None
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    new = f"{head}{README_BEGIN}\n{readme_summary(root)}\n{README_END}{tail}"
    if new != text:  # whole or not at all: the rest of the file is written by hand
        from mcep.io_util import atomic_write_bytes

        atomic_write_bytes(readme, lambda f: f.write(new.encode()))
    return readme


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
    readme = write_readme_summary(root.parent / "README.md", root)
    if readme is not None:
        written.append(readme)
    return written


def main(argv: list[str]) -> int:
    cfg = tyro.cli(ResultsConfig, args=argv, prog="mcep results")
    for path in regenerate(Path(cfg.root)):
        print(path)
    return 0
