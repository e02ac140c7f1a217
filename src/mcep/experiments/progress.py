"""``results/progress.md``: how far the long runs of issues 10 and 15 have come, from the sweep
files and the committed job folders (a job counts once its small files are under ``results/``).

A sweep's jobs write to ``runs/<X>/<job>``; the finish scripts copy a job that is over to
``results/<X>/<job>``. A committed job is *finished* when its last evaluation is at the sweep's
final step, *diverged* when the divergence guard stopped every seed (its records up to there
are its result), and *cut short* otherwise (which the finish scripts never copy). For the MCEP
families of issue 10 the follow-ups are protocol 3 (``mcep evaluate --select``) and ``mcep
choose``; for the Humanoid CRR jobs, CRR-Argmax (``mcep evaluate --select argmax``). A
follow-up that cannot be run any more (its job's final checkpoint is gone) is explained by a
committed text file beside where its output would be: ``<file>.missing`` (see ``why_missing``).
"""

from __future__ import annotations

from pathlib import Path

from mcep.experiments.table1 import final_step, inference_name
from mcep.report import every_seed_diverged, markdown_table, read_metrics

# (sweep file under configs/sweeps, what it is for)
SWEEPS = [
    ("table1-v5-td3bc.toml", "issue 10, protocol 1: TD3BC-MCEP, five evaluation strengths"),
    ("table1-v5-awac.toml", "issue 10, protocol 2: AWAC-MCEP, three evaluation strengths"),
    (
        "table1-v5-stable-q.toml",
        "issue 10, protocol 4: plain TD3BC at 10 / 30 / 100 (2.5: protocol 1)",
    ),
    ("humanoid-v5.toml", "issue 15: the Humanoid comparison"),
]


def committed_state(folder: Path, steps: int, seeds) -> str:
    """ "finished" | "diverged" | "cut short" | "not yet" for one committed job folder."""
    if not (folder / "metrics.jsonl").is_file():
        return "not yet"
    rows = read_metrics(folder / "metrics.jsonl")
    if every_seed_diverged(rows, seeds):
        return "diverged"
    return "finished" if final_step(rows) == steps else "cut short"


def follow_up_files(results: Path, out: Path, job) -> list[Path]:
    """The files that a finished job's follow-ups write (none for most jobs)."""
    run = job.config.run
    family, name = out.name, job.name
    if out.parent.name == "table1-v5" and family.endswith("-mcep"):
        return [
            results
            / "table1-v5"
            / "inference"
            / inference_name(Path(run.dataset).stem, family, run.seeds),
            results / "choose" / "table1-v5" / family / name / "choose.json",
        ]
    if out.name == "humanoid-v5" and job.config.algo == "crr":
        return [results / "humanoid-v5" / "inference" / f"{name}.jsonl"]
    return []


def why_missing(path: Path) -> str:
    """Why the follow-up file ``path`` is absent: the text of ``<path>.missing`` when committed,
    else that it has not run yet."""
    note = path.with_name(path.name + ".missing")
    if note.is_file():
        return " ".join(note.read_text().split())
    return "not run yet"


def sweep_progress(results: Path, sweep_file: Path) -> dict:
    from mcep.sweep import load_sweep

    out, jobs = load_sweep(sweep_file)
    here = results / out.relative_to("runs")
    counts = {"finished": 0, "diverged": 0, "cut short": 0, "not yet": 0}
    waiting, follow_done, follow_due, missing = [], 0, 0, []
    for job in jobs:
        state = committed_state(here / job.name, job.config.run.steps, job.config.run.seeds)
        counts[state] += 1
        if state == "not yet":
            waiting.append(job.name)
        files = follow_up_files(results, out, job)
        if state == "finished" and files:
            follow_due += 1
            follow_done += all(f.is_file() for f in files)
            missing += [(job.name, f, why_missing(f)) for f in files if not f.is_file()]
    return {
        "jobs": len(jobs),
        **counts,
        "waiting": waiting,
        "follow_done": follow_done,
        "follow_due": follow_due,
        "missing": missing,
        "folder": str(here.relative_to(results)),
    }


def write_progress(results: Path, sweeps_dir: Path) -> Path | None:
    found = [(sweeps_dir / f, what) for f, what in SWEEPS if (sweeps_dir / f).is_file()]
    if not found:
        return None
    header = ["sweep", "what", "jobs", "finished", "diverged", "not yet", "follow-ups done"]
    rows, lists, gaps = [], [], []
    for path, what in found:
        p = sweep_progress(results, path)
        follow = f"{p['follow_done']} of {p['follow_due']}" if p["follow_due"] else "-"
        cut = f" (+{p['cut short']} cut short)" if p["cut short"] else ""
        rows.append(
            [
                f"`configs/sweeps/{path.name}`",
                what,
                p["jobs"],
                f"{p['finished']}{cut}",
                p["diverged"],
                p["not yet"],
                follow,
            ]
        )
        names = "\n".join(f"- `{n}`" for n in p["waiting"]) or "- none"
        lists.append(f"### `{path.name}` (into `results/{p['folder']}/`)\n\n{names}")
        gaps += [f"- `{name}`: `{f.relative_to(results)}`: {why}" for name, f, why in p["missing"]]
    text = "\n\n".join(
        [
            "# How far the long runs have come (issues 10 and 15)",
            "Written by `make results` from the sweep files and the job folders committed under "
            "`results/`; a job counts once its small files are committed (the finish scripts copy "
            "a job that is over). *Diverged*: the divergence guard stopped every seed, and its "
            "records up to there are its result. *Follow-ups*: protocol 3 and `mcep choose` on "
            "a finished MCEP job of issue 10; CRR-Argmax on a finished Humanoid CRR job.",
            markdown_table(header, rows),
            "## Finished jobs whose follow-ups are missing",
            "\n".join(gaps) or "- none",
            "## Jobs not committed yet, in the order their sweep runs them",
            *lists,
        ]
    )
    path = results / "progress.md"
    path.write_text(text + "\n")
    return path
