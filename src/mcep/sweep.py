"""``mcep sweep``: a grid of training runs from one TOML file, split across machines.

A sweep file fixes some ``mcep train`` settings and lists values for others; every combination
of the listed values is one *job*, one run directory under ``out``::

    out = "runs/sweeps/td3bc-alpha"   # job directories go here

    [train]                           # every job: the algorithm and any of its settings
    algo = "td3bc-mcep"
    steps = 1_000_000
    seeds = [0, 1, 2, 3, 4]           # seeds stay one vectorised job
    alpha_eval = [5, 10, 20, 50, 100] # and so does the evaluation-strength stack

    [grid]                            # one job per combination, in this order
    dataset = ["data/hopper-medium-v5.hdf5", "data/walker2d-medium-v5.hdf5"]
    alpha_target = [2.5, 10]

The settings are the flat fields of a run's ``config.json`` (``mcep.config``): the run options
and the fields of the algorithm's own config; one that the job's algorithm does not have is an
error. Several ``[[grid]]`` tables instead of one ``[grid]`` add up their jobs (e.g. plain TD3BC at
many alphas, then TD3BC-MCEP at one). A job's directory is named by its grid values
(``dataset=hopper-medium-v5__alpha_target=2.5``).

An optional ``[resources]`` table says what one job needs when the sweep runs on Ray
(``--ray``, see :mod:`mcep.sweep_ray`)::

    [resources]
    cpus = 1          # cores per job (XLA on CPU is pinned to that many)
    gpus = 0.25       # a quarter of a GPU: four jobs share one
    max_retries = 3   # a job whose worker or node dies is started again this often

Without ``--ray`` the jobs run one after the other in this process. Either way a job that is
done is skipped; one that was interrupted continues from its checkpoint, exactly (``mcep train
--resume``); one whose file asks for more steps is extended. The run directory's claim
(``mcep.rundir.RunClaim``) keeps two processes off the same job. ``--commands`` prints each
job as an ``mcep train`` command instead, for a scheduler of your own. A job whose seeds
diverged is reported, and the sweep exits non-zero at the end.
"""

from __future__ import annotations

import itertools
import json
import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from mcep.errors import UserError


@dataclass
class SweepConfig:
    """Run a grid of training runs described by a TOML sweep file, here or on a Ray cluster."""

    spec: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SWEEP_FILE")]
    """The sweep file (TOML): out, [train] fixed settings, [grid] lists of values,
    [resources] per job on Ray."""
    ray: bool = False
    """Run each job as a Ray task (the file's [resources] per job, retries, a live view)
    instead of one after the other in this process."""
    address: str | None = None
    """With --ray: 'auto' or HOST:PORT of a running cluster (`ray start --head`); default: a
    Ray instance started on this machine for the sweep."""
    ray_cpus: int | None = None
    """With --ray and no --address: CPUs of the local Ray instance (default: every core)."""
    refresh: float = 5.0
    """With --ray: seconds between redraws of the live view."""
    list: bool = False
    """List every job with its status (pending, at step X, done) and run nothing."""
    commands: bool = False
    """Print the `mcep train` command of each job and run nothing."""
    report: bool = False
    """Print a table of every job's last evaluation (mean +- standard error over seeds) and
    run nothing."""
    out: str | None = None
    """With --report: also write the table and the command that made it to this markdown
    file."""
    progress: bool = True
    """Show progress bars while training."""


@dataclass(frozen=True)
class Resources:
    """What one job of a sweep asks of a Ray node (the sweep file's [resources])."""

    cpus: float = 1.0
    gpus: float = 0.0
    max_retries: int = 3


@dataclass(frozen=True)
class Job:
    index: int
    name: str  # directory name under the sweep's out
    values: dict[str, Any]  # this job's grid values
    config: Any  # TrainConfig


# ----------------------------------------------------------------------------------------------
# the sweep file


def _label(value: Any) -> str:
    if isinstance(value, str):
        text = Path(value.rstrip("/")).name
        for suffix in (".hdf5", ".h5"):
            text = text.removesuffix(suffix)
    elif isinstance(value, (list, tuple)):
        text = "-".join(_label(v) for v in value)
    else:
        text = format(value, "g") if isinstance(value, float) else str(value)
    return re.sub(r"[^A-Za-z0-9._+-]", "_", text)


def _read_spec(path: Path) -> dict:
    import tomllib

    try:
        spec = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: no such sweep file") from None
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not valid TOML ({err})") from None
    unknown = set(spec) - {"out", "train", "grid", "resources"}
    if unknown:
        raise UserError(
            f"{path}: unknown top-level key(s) {sorted(unknown)}; expected out, [train], [grid], "
            "[resources]"
        )
    return spec


def load_resources(path: str | Path) -> Resources:
    """The per-job [resources] of a sweep file (defaults where it has none)."""
    path = Path(path)
    table = _read_spec(path).get("resources", {})
    if not isinstance(table, dict):
        raise UserError(f"{path}: [resources] must be a table (cpus, gpus, max_retries)")
    unknown = set(table) - {"cpus", "gpus", "max_retries"}
    if unknown:
        raise UserError(
            f"{path} [resources]: unknown key(s) {sorted(unknown)}; expected cpus, gpus, "
            "max_retries"
        )
    for key in ("cpus", "gpus"):
        value = table.get(key, 0)
        if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
            raise UserError(f"{path} [resources]: {key} = {value!r}; expected a number >= 0")
    if table.get("cpus", 1) == 0:
        raise UserError(f"{path} [resources]: cpus = 0; a job needs some CPU (e.g. 1 or 0.5)")
    retries = table.get("max_retries", 3)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise UserError(
            f"{path} [resources]: max_retries = {retries!r}; expected a whole number >= 0"
        )
    return Resources(float(table.get("cpus", 1)), float(table.get("gpus", 0)), int(retries))


def load_sweep(path: str | Path) -> tuple[Path, list[Job]]:
    """(out directory, jobs) of a sweep file, every job's config checked."""
    from mcep.config import from_json

    path = Path(path)
    spec = _read_spec(path)
    if not isinstance(spec.get("out"), str) or not spec["out"]:
        raise UserError(f"{path}: 'out' (the directory for the job directories) is required")
    out = Path(spec["out"])
    fixed = spec.get("train", {})
    grids = spec.get("grid", {})
    grids = grids if isinstance(grids, list) else [grids]  # [grid] or several [[grid]]
    if not isinstance(fixed, dict) or not all(isinstance(g, dict) for g in grids):
        raise UserError(f"{path}: [train] must be a table and [grid] a table or [[grid]] tables")
    if "out" in fixed or any("out" in g for g in grids):
        raise UserError(f"{path}: a job's 'out' is set by the sweep (out/<job name>)")
    for grid in grids:
        for key, values in grid.items():
            if not isinstance(values, list) or not values:
                raise UserError(f"{path} [grid]: {key!r} must be a non-empty list of values")
            if len({json.dumps(v) for v in values}) != len(values):
                raise UserError(f"{path} [grid]: {key!r} lists a value twice")

    jobs, names = [], set()
    for grid in grids:
        keys = list(grid)
        # A job's directory name shows its grid values, except a single value that is itself
        # a list (a fixed stack such as alpha_eval = [[5.0, 10.0, 20.0]]).
        named = [k for k in keys if len(grid[k]) > 1 or not isinstance(grid[k][0], list)]
        for combo in itertools.product(*(grid[k] for k in keys)):
            index = len(jobs)
            values = dict(zip(keys, combo, strict=True))
            name = "__".join(f"{k}={_label(values[k])}" for k in named) or "job"
            if name in names:
                raise UserError(f"{path}: two jobs would share the directory name {name!r}")
            names.add(name)
            settings = {**fixed, **values, "out": str(out / name)}
            if not settings.get("dataset"):
                raise UserError(f"{path}: no dataset; set [train] dataset or a [grid] dataset list")
            cfg = from_json(settings, where=f"{path}: job {index} ({name})")
            jobs.append(Job(index, name, values, cfg))
    return out, jobs


# ----------------------------------------------------------------------------------------------
# job state


def job_status(job: Job) -> tuple[str, int]:
    """("pending" | "running" | "partial" | "done", latest checkpoint step)."""
    from mcep import checkpoint as ckpt
    from mcep.rundir import claim_owner, owner_alive

    out = Path(job.config.run.out)
    found = ckpt.list_checkpoints(out / "checkpoints")
    step = found[-1][0] if found else 0
    owner = claim_owner(out)
    if owner is not None and owner_alive(owner):
        return "running", step
    if step >= job.config.run.steps:
        return "done", step
    if step > 0 or (out / "config.json").exists():
        return "partial", step
    return "pending", 0


def _check_same_config(job: Job) -> None:
    """A job directory from an earlier sweep file must have the same settings (but steps)."""
    from mcep.config import differing_settings, to_json
    from mcep.rundir import load_run_config

    path = Path(job.config.run.out)
    if not (path / "config.json").is_file():
        return
    old, new = to_json(load_run_config(path)), to_json(job.config)
    differing = differing_settings(old, new)
    if differing:
        key = differing[0]
        raise UserError(
            f"{path}/config.json: {key} is {old.get(key)!r} but the sweep file now says "
            f"{new.get(key)!r}; move that directory away or change the sweep's out"
        )


def train_command(job: Job) -> str:
    """The `mcep train` command line that runs ``job`` on its own."""
    from mcep.config import flags_of

    return " ".join(["mcep", "train", *(shlex.quote(a) for a in flags_of(job.config))])


def run_job(job: Job, progress: bool, force: bool = False) -> tuple[bool, str]:
    """Train, continue or extend one job: (ok, what happened). Its run directory is claimed
    for the time (mcep.rundir.RunClaim): a job that another process is writing is skipped;
    ``force`` takes over a claim that is known to be stale (see mcep.sweep_ray)."""
    from mcep.rundir import Claimed
    from mcep.train import Diverged, train

    status, step = job_status(job)
    if status == "done":
        return True, f"done already (step {step})"
    _check_same_config(job)
    out = Path(job.config.run.out)
    try:
        train(job.config, resume=(out / "config.json").exists(), progress=progress, force=force)
    except Claimed as err:
        return True, f"skipped: {err}"
    except Diverged as err:
        return False, str(err)
    steps = job.config.run.steps
    return True, f"trained to step {steps}" + (f" (from step {step})" if step else "")


# ----------------------------------------------------------------------------------------------
# the command


def _offline_choice(run: Path, step: int) -> tuple[str, float] | None:
    """(policy, strength) that ``mcep choose`` picked for this run's checkpoint at ``step``."""
    path = run / "choose.json"
    if not path.is_file():
        return None
    try:
        result = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    if result.get("checkpoint_step") != step:
        return None  # chosen at another checkpoint: not this row's policy
    return result["chosen"]["policy"], float(result["chosen"]["strength"])


def report_rows(jobs: list[Job]) -> tuple[list[str], list[list[str]], str]:
    from mcep.report import read_metrics, score_summary

    keys = list(dict.fromkeys(k for j in jobs for k in j.values))  # over every [[grid]]
    header = ["job", *keys, "policy", "strength", "last score", "step", "seeds", "offline choice"]
    rows, metrics, refs = [], set(), set()
    for job in jobs:
        shown = [_label(job.values[k]) if k in job.values else "-" for k in keys]
        path = Path(job.config.run.out) / "metrics.jsonl"
        summary = score_summary(read_metrics(path)) if path.is_file() else []
        if not summary:
            rows.append([str(job.index), *shown, "-", "-", "-", "-", "-", ""])
            continue
        chosen = _offline_choice(Path(job.config.run.out), summary[0]["step"])
        for s in summary:
            metrics.add(s["metric"])
            refs.add(s["reference_scores"] or "none (raw returns)")
            rows.append(
                [
                    str(job.index),
                    *shown,
                    s["policy"],
                    f"{s['strength_name']}={s['strength']:g}",
                    f"{s['last'][0]:.1f} +- {s['last'][1]:.1f}",
                    str(s["step"]),
                    str(s["seeds"]),
                    "chosen" if chosen == (s["policy"], s["strength"]) else "",
                ]
            )
    what = "normalised score" if metrics == {"normalized_score"} else "return or score"
    notes = (
        f"*last score*: {what} of the last evaluation, mean +- standard error over the job's "
        f"seeds; reference scores: {'; '.join(sorted(refs)) or '-'}. Jobs without an "
        "evaluation yet show '-'. *offline choice*: the policy `mcep choose` picked from the "
        "same checkpoint (FQE, no environment steps), where it has been run."
    )
    return header, rows, notes


def main(argv: list[str]) -> int:
    from mcep.report import format_table, markdown_table, write_made_by

    args = tyro.cli(SweepConfig, args=argv, prog="mcep sweep")
    out, jobs = load_sweep(args.spec)
    resources = load_resources(args.spec)
    if args.list:
        rows = []
        for j in jobs:
            status, step = job_status(j)
            shown = (
                f"{status} (step {step}/{j.config.run.steps})" if status != "pending" else status
            )
            rows.append([j.index, j.name, shown])
        print(f"{args.spec}: {len(jobs)} jobs under {out}")
        print(format_table(["job", "name", "status"], rows))
        return 0
    if args.commands:
        for j in jobs:
            print(train_command(j))
        return 0
    if args.report:
        header, rows, notes = report_rows(jobs)
        text = markdown_table(header, rows) + "\n\n" + notes + "\n"
        print(text, end="")
        if args.out:
            write_made_by(args.out, f"Sweep {args.spec}", "mcep sweep", argv, text)
        return 0
    if args.address is not None and not args.ray:
        raise UserError("--address needs --ray (it names the Ray cluster to run the jobs on)")
    if args.ray:
        from mcep.sweep_ray import run_on_ray

        return run_on_ray(args, out, jobs, resources)
    print(f"{args.spec}: {len(jobs)} jobs")
    failed = []
    for j in jobs:
        print(f"[job {j.index}] {j.name}: starting", flush=True)
        ok, what = run_job(j, args.progress)
        print(f"[job {j.index}] {j.name}: {what}", flush=True)
        if not ok:
            failed.append(j)
    if failed:
        names = ", ".join(f"{j.index} ({j.name})" for j in failed)
        print(f"mcep sweep: {len(failed)} job(s) diverged: {names}", file=sys.stderr)
        return 1
    return 0
