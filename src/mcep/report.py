"""Tables (plain text, markdown) and summary statistics for reports."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro


def mean_stderr(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (sample std / sqrt(n); 0 for a single value)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan")
    se = float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else 0.0
    return float(v.mean()), se


def format_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """An aligned plain-text table."""
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    out = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(map(str, r)) + " |" for r in rows]
    return "\n".join(out)


def write_made_by(path: str | Path, title: str, command: str, argv: Sequence[str], body: str):
    """Write ``body`` under ``# title`` with the exact command that made it, atomically."""
    import shlex

    from mcep.checkpoint import atomic_write_bytes

    made_by = " ".join([command, *(shlex.quote(a) for a in argv)])
    text = f"# {title}\n\nMade by `{made_by}`.\n\n{body}"
    atomic_write_bytes(Path(path), lambda f: f.write(text.encode()))


# ----------------------------------------------------------------------------------------------
# run reports: score tables over seeds and training curves, from metrics.jsonl


def read_metrics(path) -> list[dict]:
    import json

    from mcep.errors import UserError

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such metrics file (expected a run directory of mcep train)")
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            raise UserError(f"{path}:{i}: not a JSON line") from None
    return rows


def diverged_seeds(rows: list[dict]) -> dict[int, dict]:
    """seed -> its "diverged" event row (mcep train's divergence guard)."""
    return {r["seed"]: r for r in rows if r.get("event") == "diverged"}


def reason_text(row: dict) -> str:
    """A diverged row's reason, as a reader should see it. Runs before the guard printed
    enough digits recorded "|q_mean| 6.96e+03 exceeds the bound 6.96e+03" (Q and bound equal
    to 3 digits): that reads "|q_mean| just past the bound 6.96e+03"."""
    reason = str(row.get("reason", ""))
    m = re.fullmatch(r"\|q_mean\| (\S+) exceeds the bound (\S+)", reason)
    if m and m[1] == m[2]:
        return f"|q_mean| just past the bound {m[2]}"
    return reason


def every_seed_diverged(rows: list[dict], seeds) -> bool:
    """Whether the divergence guard stopped every one of ``seeds`` (a run that is then over,
    with no healthy final policy); False for no seeds."""
    seeds = {int(s) for s in seeds}
    return bool(seeds) and seeds <= set(diverged_seeds(rows))


def diverged_note(rows: list[dict]) -> str:
    found = diverged_seeds(rows)
    if not found:
        return ""
    parts = [f"seed {s} at step {r['step']} ({reason_text(r)})" for s, r in sorted(found.items())]
    return "Diverged, left out of every mean: " + "; ".join(parts) + "."


def episodes_phrase(rows: list[dict]) -> str:
    """ "10 episodes per evaluation" (or "1-10 ..." where runs differ), read from the rows."""
    found = sorted({r["episodes"] for r in rows if "policy" in r and "episodes" in r})
    if not found:
        return "episodes per evaluation: not recorded"
    if found == [1]:
        return "1 episode per evaluation"
    return f"{span_phrase(found)} episodes per evaluation"


def span_phrase(values) -> str:
    """ "3" when every value is 3, "1-3" when they range from 1 to 3, "-" when there are none."""
    found = sorted(set(values))
    if not found:
        return "-"
    return str(found[0]) if len(found) == 1 else f"{found[0]}-{found[-1]}"


def steps_phrase(steps) -> str:
    """ "update 300000" or "updates 100000, 300000" (the final steps of the runs), "-" if none."""
    found = sorted(set(steps))
    if not found:
        return "-"
    return ("update " if len(found) == 1 else "updates ") + ", ".join(str(s) for s in found)


def reference_sources(rows: list[dict]) -> list[str]:
    """The distinct reference-score sources the evaluation rows name, sorted."""
    return sorted({str(r["reference_scores"]) for r in rows if r.get("reference_scores")})


def score_summary(rows: list[dict]) -> list[dict]:
    """Per policy (role, strength): mean +- standard error over seeds of the last evaluation's
    normalised score (or return, without reference scores), and of each seed's best one.
    Seeds that diverged are left out (``diverged``: their seeds)."""
    gone = diverged_seeds(rows)
    evals = [r for r in rows if "policy" in r and r["seed"] not in gone]
    if not evals:
        return []
    key = "normalized_score" if evals[0].get("normalized_score") is not None else "return_mean"
    last_step = max(r["step"] for r in evals)
    slots = sorted({(r["policy"] != "target", r["strength"], r["policy"]) for r in evals})
    out = []
    for _, strength, role in slots:
        mine = [r for r in evals if r["policy"] == role and r["strength"] == strength]
        seeds = sorted({r["seed"] for r in mine})
        last = [r[key] for r in mine if r["step"] == last_step]
        best = [max(r[key] for r in mine if r["seed"] == s) for s in seeds]
        out.append(
            {
                "policy": role,
                "strength": strength,
                "strength_name": mine[0].get("strength_name", "strength"),
                "metric": key,
                "step": last_step,
                "seeds": len(seeds),
                "episodes": mine[0].get("episodes"),
                "last": mean_stderr(last),
                "best": mean_stderr(best),
                "reference_scores": mine[0].get("reference_scores"),
                "env_id": mine[0].get("env_id"),
                "diverged": sorted(gone),
                # each seed's own value, for aggregates over (dataset, seed) (mcep.aggregate)
                "per_seed": {
                    "last": {r["seed"]: r[key] for r in mine if r["step"] == last_step},
                    "best": dict(zip(seeds, best, strict=True)),
                },
            }
        )
    return out


def summary_markdown(summary: list[dict], title: str) -> str:
    if not summary:
        return f"# {title}\n\nNo evaluation rows yet.\n"
    s0 = summary[0]
    what = "normalised score" if s0["metric"] == "normalized_score" else "return"
    rows = [
        [
            s["policy"],
            f"{s['strength_name']}={s['strength']:g}",
            f"{s['last'][0]:.1f} +- {s['last'][1]:.1f}",
            f"{s['best'][0]:.1f} +- {s['best'][1]:.1f}",
        ]
        for s in summary
    ]
    table = markdown_table(["policy", "strength", f"last {what}", f"best {what}"], rows)
    return (
        f"# {title}\n\n{table}\n\n{what.capitalize()} on {s0['env_id']}, mean +- standard error "
        f"over {s0['seeds']} seeds, {s0['episodes']} episodes per evaluation; *last* = the "
        f"evaluation at step {s0['step']}, *best* = each seed's best evaluation (optimistic). "
        f"Reference scores: {s0['reference_scores'] or 'none (raw returns)'}.\n"
    )


def plot_curves(rows: list[dict], path) -> None:
    """Evaluation curves (mean +- standard error over seeds) of every policy, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gone = diverged_seeds(rows)
    evals = [r for r in rows if "policy" in r and r["seed"] not in gone]
    key = (
        "normalized_score"
        if evals and evals[0].get("normalized_score") is not None
        else "return_mean"
    )
    has_gap = any(r.get("q_gap") is not None for r in evals)
    fig, axes = plt.subplots(1, 2 if has_gap else 1, figsize=(11 if has_gap else 6, 4))
    axes = np.atleast_1d(axes)
    panels = [(axes[0], key)] + ([(axes[1], "q_gap")] if has_gap else [])
    for ax, metric in panels:
        for role, strength in sorted({(r["policy"], r["strength"]) for r in evals}):
            mine = [r for r in evals if r["policy"] == role and r["strength"] == strength]
            steps = sorted({r["step"] for r in mine})
            stats = [mean_stderr([r[metric] for r in mine if r["step"] == s]) for s in steps]
            m = np.array([x[0] for x in stats])
            se = np.array([x[1] for x in stats])
            label = f"{role} ({mine[0].get('strength_name', 'strength')}={strength:g})"
            ax.plot(steps, m, marker="o", label=label, ls="-" if role == "evaluation" else "--")
            ax.fill_between(steps, m - se, m + se, alpha=0.2)
        ax.set_xlabel("updates")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("normalised score" if key == "normalized_score" else "return")
    axes[0].legend(fontsize=8)
    if has_gap:
        axes[1].set_ylabel("Q(s, pi(s)) - Q(s, a_data)")
        axes[1].set_title("critic's Q gap on 2048 dataset states", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@dataclass
class ReportConfig:
    """Summarise a training run: score table over seeds and evaluation curves."""

    run: Annotated[str, tyro.conf.Positional]
    """Run directory written by mcep train."""
    out: str | None = None
    """Where to write summary.md and curves.png (default: the run directory)."""


def write_report(rows: list[dict], out: Path, title: str) -> str:
    """``out/summary.md`` (the score table, diverged seeds named) and, once there are
    evaluations, ``out/curves.png``; returns the table's text."""
    out.mkdir(parents=True, exist_ok=True)
    text = summary_markdown(score_summary(rows), title)
    note = diverged_note(rows)
    if note:
        text += "\n" + note + "\n"
    (out / "summary.md").write_text(text)
    if any("policy" in r for r in rows):
        plot_curves(rows, out / "curves.png")
    return text


def main(argv: list[str]) -> int:
    """``mcep report RUN_DIR``: score table (markdown) and training curves of a run."""
    cfg = tyro.cli(ReportConfig, args=argv, prog="mcep report")
    run = Path(cfg.run)
    out = Path(cfg.out) if cfg.out else run
    text = write_report(read_metrics(run / "metrics.jsonl"), out, run.name)
    print(text)
    print(f"wrote {out / 'summary.md'} and {out / 'curves.png'}")
    return 0


# ----------------------------------------------------------------------------------------------
# comparison tables over several runs (the paper's Table 1 layout: datasets x algorithms)


def _run_facts(run: Path) -> tuple[str, str, list[dict]]:
    """(dataset label, algorithm name, score summary) of one run directory."""
    import json

    from mcep.errors import UserError

    cfg_path, facts_path = run / "config.json", run / "run.json"
    if not cfg_path.is_file() or not facts_path.is_file():
        raise UserError(f"{run}: no config.json/run.json; expected a run directory of mcep train")
    cfg, facts = json.loads(cfg_path.read_text()), json.loads(facts_path.read_text())
    source = (facts.get("dataset") or {}).get("source") or cfg.get("dataset") or run.name
    label = Path(str(source).rstrip("/")).name
    for suffix in (".hdf5", ".h5"):
        label = label.removesuffix(suffix)
    return label, cfg.get("algo", "?"), score_summary(read_metrics(run / "metrics.jsonl"))


def compare_runs(
    runs: Sequence[Path], which: str = "last", per_seed: dict | None = None
) -> tuple[list[str], list[list[str]], str]:
    """(header, rows, notes) of a datasets x policies table of ``which`` (last/best) scores.

    A column is one algorithm's policy: ``td3bc`` for a plain run, ``td3bc-mcep target`` and
    ``td3bc-mcep eval (alpha=10)`` for the slots of an MCEP run. The last row averages each
    column over the datasets it has a value for (and says over how many). ``per_seed``, if
    given, is filled with ``{(dataset, column): {seed: score}}``.
    """
    from mcep.errors import UserError

    if which not in ("last", "best"):
        raise UserError(f"--which {which!r}: expected last or best")
    cells: dict[tuple[str, str], tuple[float, float]] = {}
    datasets: list[str] = []
    columns: list[str] = []
    notes: list[str] = []
    metrics: set[str] = set()
    for run in runs:
        label, algo, summary = _run_facts(Path(run))
        if not summary:
            notes.append(f"- `{run}`: no evaluation yet (left out)")
            continue
        if label not in datasets:
            datasets.append(label)
        for s in summary:
            if algo.endswith("-mcep"):
                role = "target" if s["policy"] == "target" else "eval"
                col = f"{algo} {role} ({s['strength_name']}={s['strength']:g})"
            else:
                col = algo
            if col not in columns:
                columns.append(col)
            if (label, col) in cells:
                raise UserError(f"{run}: a second run of {col} on {label}; give one run each")
            cells[(label, col)] = s[which]
            if per_seed is not None:
                per_seed[(label, col)] = s["per_seed"][which]
            metrics.add(s["metric"])
        s0 = summary[0]
        notes.append(
            f"- `{run}`: {algo} on {label} ({s0['env_id']}), step {s0['step']}, {s0['seeds']} "
            f"seeds, {s0['episodes']} episodes per evaluation, reference scores: "
            f"{s0['reference_scores'] or 'none (raw returns)'}"
            + (f"; diverged seeds left out: {s0['diverged']}" if s0["diverged"] else "")
        )
    if not cells:
        raise UserError("no run has an evaluation yet")
    rows = []
    for d in datasets:
        row = [d]
        for c in columns:
            m_se = cells.get((d, c))
            row.append("-" if m_se is None else f"{m_se[0]:.1f} +- {m_se[1]:.1f}")
        rows.append(row)
    avg = ["average"]
    for c in columns:
        vals = [cells[(d, c)][0] for d in datasets if (d, c) in cells]
        avg.append(f"{np.mean(vals):.1f} ({len(vals)})")
    rows.append(avg)
    what = "normalised score" if metrics == {"normalized_score"} else "score (see notes)"
    if metrics == {"return_mean"}:
        what = "return"
    desc = "the last evaluation" if which == "last" else "each seed's best evaluation (optimistic)"
    head = (
        f"Cells: {what} of {desc}, mean +- standard error over seeds; *average*: the mean over "
        "the datasets a column has (their count in brackets)."
    )
    return ["dataset", *columns], rows, head + "\n\nRuns:\n" + "\n".join(notes) + "\n"


@dataclass
class TableConfig:
    """Compare several training runs in one datasets x algorithms table (as the paper's
    Table 1): mean +- standard error over seeds of each policy's last (or best) score; then,
    with rliable, each policy's IQM over every (dataset, seed) score with a stratified-bootstrap
    95% interval, and the probability that each evaluation policy improves on its target."""

    runs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """Run directories written by mcep train (one per dataset and algorithm)."""
    which: Literal["last", "best"] = "last"
    """last: each seed's final evaluation (what the paper reports); best: each seed's best."""
    out: str | None = None
    """Also write the table, its notes and the command that made it to this markdown file."""
    json: bool = False
    """Print one JSON object (cells, aggregates) instead of the markdown table."""
    plot: str | None = None
    """Also draw rliable's interval plot (IQM, 95% CI) and performance profile to this PNG."""
    reps: int = 5000
    """Bootstrap resamples of the 95% intervals."""
    bootstrap_seed: int = 0
    """Seed of the bootstrap (the same seed, the same intervals)."""


def table_main(argv: list[str]) -> int:
    """``mcep table RUN...``: one comparison table over runs, and its aggregates."""
    import json

    from mcep.aggregate import aggregates, aggregates_markdown, have_rliable, plot_aggregates
    from mcep.errors import UserError

    cfg = tyro.cli(TableConfig, args=argv, prog="mcep table")
    if cfg.reps < 1:
        raise UserError(f"--reps must be positive, got {cfg.reps}")
    per_seed: dict = {}
    header, rows, notes = compare_runs([Path(r) for r in cfg.runs], cfg.which, per_seed)
    datasets, columns = [r[0] for r in rows[:-1]], header[1:]
    what = "normalised score" if "normalised score" in notes.split("\n", 1)[0] else "score"
    agg = None
    if have_rliable():
        agg = aggregates(per_seed, datasets, columns, cfg.reps, cfg.bootstrap_seed)
    elif cfg.plot or cfg.json:
        aggregates(per_seed, datasets, columns)  # the error that names the missing package
    text = markdown_table(header, rows) + "\n\n" + notes
    text += "\n" + (
        aggregates_markdown(agg, what)
        if agg
        else "IQM and probability of improvement: install rliable (pip install 'mcep[rliable]').\n"
    )
    if cfg.json:
        record = {
            "which": cfg.which,
            "datasets": datasets,
            "policies": columns,
            "cells": [
                {"dataset": d, "policy": c, "mean": m, "stderr": se,
                 "seeds": {str(k): v for k, v in sorted(per_seed[(d, c)].items())}}
                for d in datasets for c in columns if (d, c) in per_seed
                for m, se in [mean_stderr(list(per_seed[(d, c)].values()))]
            ],
            **agg,
        }  # fmt: skip
        print(json.dumps(record, indent=2))
    else:
        print(text, end="")
    if cfg.out:
        write_made_by(cfg.out, "Scores", "mcep table", argv, text)
    if cfg.plot:
        plot_aggregates(per_seed, datasets, columns, agg, cfg.plot, what)
    return 0
