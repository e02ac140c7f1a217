"""``mcep data runs RUN_DIR...`` and ``mcep data policies``: where SAC collection runs stand and
which behaviour policies the package carries, read from their own files.

Every number comes from a run's ``progress.jsonl`` (one row per deterministic evaluation,
written by ``mcep data collect``), so a status table in results/ is remade by a command, never
typed. Reads only; writes the optional markdown and plot files atomically.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from mcep.errors import UserError


@dataclass
class RunsArgs:
    """Summarise `mcep data collect` runs: steps done, evaluation returns, the snapshot the
    medium rule would pick now, and speed. Prints a markdown table."""

    runs: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """Run directories written by `mcep data collect` (each has progress.jsonl)."""
    out: str | None = None
    """Also write the table (with the command that made it) to this markdown file."""
    plot: str | None = None
    """Also plot evaluation returns against steps, one panel per run, to this PNG file."""
    medium_fraction: float = 1 / 3
    """Medium = first snapshot whose evaluation return reaches this fraction of the latest's
    (the recipe uses the final one; before the end this is only a preview)."""
    speed_window: int = 50_000
    """Steps/s is measured over the last this many steps."""


def read_progress(run: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(config.json, progress rows) of one run; a cut last line is skipped."""
    cfg_path, prog_path = run / "config.json", run / "progress.jsonl"
    if not prog_path.is_file():
        raise UserError(f"{prog_path}: not found; expected a run dir of `mcep data collect`")
    cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    rows = []
    for line in prog_path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a line cut by a kill
    if not rows:
        raise UserError(f"{prog_path}: no evaluation rows yet")
    return cfg, rows


def summarize_run(
    run: Path, medium_fraction: float = 1 / 3, speed_window: int = 50_000
) -> dict[str, Any]:
    """The facts of one run as a dict (what the table shows)."""
    cfg, rows = read_progress(run)
    last = rows[-1]
    best = max(rows, key=lambda r: r["eval_return"])
    threshold = medium_fraction * last["eval_return"]
    medium = next((r for r in rows if r["eval_return"] >= threshold), None)
    recent = [r for r in rows if r["step"] >= last["step"] - speed_window]
    sps = None
    if len(recent) >= 2 and recent[-1]["time"] > recent[0]["time"]:
        sps = (recent[-1]["step"] - recent[0]["step"]) / (recent[-1]["time"] - recent[0]["time"])
    done = (run / "policies" / f"step_{last['step']:09d}.json").is_file()
    return {
        "run": str(run),
        "env_id": cfg.get("env_id", "?"),
        "seed": cfg.get("seed"),
        "step": last["step"],
        "episodes": last.get("episodes"),
        "last_eval": last["eval_return"],
        "last_eval_std": last.get("eval_std"),
        "best_eval": best["eval_return"],
        "best_step": best["step"],
        "medium_step_now": None if medium is None else medium["step"],
        "medium_eval_now": None if medium is None else medium["eval_return"],
        "steps_per_s": sps,
        "snapshot_saved": done,
        "eval_episodes": cfg.get("eval_episodes"),
    }


def _f(x: Any, digits: int = 0) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def markdown_table(summaries: list[dict[str, Any]], medium_fraction: float) -> str:
    head = (
        "| env | seed | steps done | last eval (+- std) | best eval (step) | "
        f"medium now: first >= {medium_fraction:.3g} x last (its eval) | steps/s (recent) |\n"
        "|---|---:|---:|---:|---:|---:|---:|\n"
    )
    rows = []
    for s in summaries:
        rows.append(
            f"| {s['env_id']} | {s['seed']} | {s['step']} | {_f(s['last_eval'])} +- "
            f"{_f(s['last_eval_std'])} | {_f(s['best_eval'])} ({s['best_step']}) | "
            f"{s['medium_step_now'] or '-'} ({_f(s['medium_eval_now'])}) | "
            f"{_f(s['steps_per_s'])} |"
        )
    eps = sorted({s["eval_episodes"] for s in summaries if s["eval_episodes"]})
    note = (
        "\nEvaluation returns: deterministic policy (tanh of the mean), "
        f"{'/'.join(map(str, eps)) or '?'} episodes per snapshot, on the run's own env "
        "(Gymnasium v5), raw (not normalised).\n"
    )
    return head + "\n".join(rows) + "\n" + note


def plot_runs(runs: list[Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mcep.checkpoint import atomic_write_bytes

    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 3.2), squeeze=False)
    for ax, run in zip(axes[0], runs, strict=True):
        cfg, rows = read_progress(run)
        steps = [r["step"] for r in rows]
        ax.plot(steps, [r["eval_return"] for r in rows], label="eval (deterministic)")
        ax.plot(steps, [r["train_return_recent"] for r in rows], alpha=0.6, label="train (recent)")
        ax.set_title(f"{cfg.get('env_id', run.name)} SAC seed {cfg.get('seed', '?')}")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    data = buf.getvalue()
    atomic_write_bytes(path, lambda f: f.write(data))


def runs_main(argv: list[str]) -> int:
    args = tyro.cli(RunsArgs, args=argv, prog="mcep data runs")
    runs = [Path(r) for r in args.runs]
    if not runs:
        raise UserError("give at least one RUN_DIR (written by `mcep data collect`)")
    summaries = [summarize_run(r, args.medium_fraction, args.speed_window) for r in runs]
    table = markdown_table(summaries, args.medium_fraction)
    print(table, end="")
    if args.out:
        from mcep.report import write_made_by

        write_made_by(args.out, "SAC collection runs", "mcep data runs", argv, table)
    if args.plot:
        plot_runs(runs, Path(args.plot))
    return 0


@dataclass
class PoliciesArgs:
    """List the behaviour policies the package carries (or another folder of them): for each
    env, the uniform-random reference return and the medium and expert SAC snapshots with
    their training step and measured return. Prints a markdown table."""

    dir: str | None = None
    """Folder of <env-slug>/{random.json, medium.*, expert.*}; default: the committed ones."""
    out: str | None = None
    """Also write the table (with the command that made it) to this markdown file."""


def policy_rows(folder: Path) -> list[dict[str, Any]]:
    """One row per env folder and role (random, medium, expert), from the .json files."""
    rows = []
    for env_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
        for role in ("random", "medium", "expert"):
            path = env_dir / f"{role}.json"
            if not path.is_file():
                continue
            info = json.loads(path.read_text())
            if role == "random":
                ret, episodes, step = info["ref_min_score"], info.get("ref_episodes"), None
            else:
                ret, episodes = info.get("policy_return"), info.get("policy_return_episodes")
                step = info.get("training_step")
            rows.append(
                {
                    "env_id": info.get("env_id", env_dir.name),
                    "role": role,
                    "algorithm": info.get("algorithm"),
                    "training_step": step,
                    "return": ret,
                    "episodes": episodes,
                    "provisional": bool(info.get("provisional", False)),
                    "weights_sha256": info.get("weights_sha256"),
                }
            )
    return rows


def policies_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| env | role | policy | SAC step | return (episodes) | weights sha256 |\n"
        "|---|---|---|---:|---:|---|\n"
    )
    lines = []
    for r in rows:
        flag = " **provisional**" if r["provisional"] else ""
        sha = (r["weights_sha256"] or "-")[:12]
        step = "-" if r["training_step"] is None else str(r["training_step"])
        lines.append(
            f"| {r['env_id']} | {r['role']}{flag} | {r['algorithm']} | {step} | "
            f"{_f(r['return'], 1)} ({r['episodes']}) | {sha} |"
        )
    note = (
        "\nReturns: mean undiscounted return on the Gymnasium v5 env; random = uniform actions "
        "(= ref_min_score), medium/expert = the deterministic policy (tanh of the mean); the "
        "expert's is ref_max_score.\n"
    )
    return head + "\n".join(lines) + "\n" + note


def policies_main(argv: list[str]) -> int:
    args = tyro.cli(PoliciesArgs, args=argv, prog="mcep data policies")
    if args.dir is None:
        from mcep.collect.policies import ASSETS as folder
    else:
        folder = Path(args.dir)
    if not Path(folder).is_dir():
        raise UserError(f"{folder}: not a folder of behaviour policies")
    table = policies_table(policy_rows(Path(folder)))
    print(table, end="")
    if args.out:
        from mcep.report import write_made_by

        write_made_by(args.out, "Behaviour policies", "mcep data policies", argv, table)
    return 0
