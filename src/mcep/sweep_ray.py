"""``mcep sweep FILE --ray``: each job of a sweep is one Ray task.

Without ``--address`` a Ray instance is started on this machine for the sweep and stopped at
the end; ``--address auto`` or ``HOST:PORT`` joins a cluster started with ``ray start``. Every
node must have mcep installed (the same version) and see the datasets at the paths the sweep
file names; the run directories are written where ``out`` points on the node that runs them.

Per task (the file's ``[resources]``):

- ``cpus`` CPUs are reserved, and on CPU the task's XLA runs on ``max(1, floor(cpus))`` cores
  that no other task on the node holds (:mod:`mcep.cores`), so N one-core jobs fill N cores
  instead of fighting over them. Each task runs in a fresh worker process (``max_calls=1``):
  the pinning is done before JAX is imported, and the worker exits afterwards, freeing its
  cores and its GPU memory.
- ``gpus`` below 1 shares a GPU: JAX does not preallocate and is capped at that fraction of
  the GPU's memory (``XLA_PYTHON_CLIENT_PREALLOCATE=false``,
  ``XLA_PYTHON_CLIENT_MEM_FRACTION``), so ``gpus = 0.25`` packs four jobs on one GPU.
- ``max_retries``: a task whose worker process dies or whose node is lost (a *system* failure)
  is submitted again up to this many times. The retries are the sweep's own, not Ray's
  (``max_retries=0`` there), so that the driver knows which attempt died: see below. An error
  raised by the job itself (bad dataset, a diverged seed) is not retried; it fails the job.

A retried task resumes the job from its last checkpoint (``mcep train --resume``), so its
records end identical to an uninterrupted run. The job's run directory still has the claim of
the attempt that died (``mcep.rundir.RunClaim``). On the same host the claim's process is
visibly gone and is taken over as always. On another host (a lost node) no process can tell;
but each attempt writes ``OUT/.ray/JOB.json`` (host, pid, node) when it starts, and Ray has
told the driver that this attempt failed, so the retry is given that (host, pid) and takes
over the claim only if it is still exactly that one. A claim held by anyone else (another
sweep, an ``mcep train`` by hand) is respected: the job is skipped, as without Ray. (A node
that Ray declares dead while its worker still runs, cut off by the network but not from the
shared file system, could write once more before Ray's raylet there exits; Ray kills the
workers of a node it has declared dead as soon as it can reach it again.)

The live view (redrawn every ``--refresh`` seconds on a terminal, one line per change
otherwise) reads each job's state from Ray (submitted, finished, failed) and its node and
step from the files under ``out``; without a shared file system only jobs on this machine
show a node and a step, the others show ``submitted`` until they finish.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcep.errors import UserError
from mcep.sweep import Job, Resources

STATUS_DIR = ".ray"  # under the sweep's out: one JOB.json per job, written by its attempt


def task_threads(resources: Resources) -> int:
    """Cores that one task's XLA runs on, from its CPU share."""
    return max(1, math.floor(resources.cpus))


def task_env(resources: Resources) -> dict[str, str]:
    """Environment variables of a task's worker process, set before it imports JAX."""
    from mcep.cores import one_thread_flags

    env = {}
    if task_threads(resources) == 1:
        env["XLA_FLAGS"] = one_thread_flags(os.environ.get("XLA_FLAGS", ""))
    if 0 < resources.gpus < 1:
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
        # A little under the share: CUDA's own context lives outside JAX's allocator.
        env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = f"{0.95 * resources.gpus:.3f}"
    return env


def status_path(out: Path, job: Job) -> Path:
    return out / STATUS_DIR / f"{job.name}.json"


def _job_task(
    job: Job, threads: int, cwd: str, status_file: str, token: str, stale: dict | None
) -> tuple[bool, str]:
    """One attempt at one job, in its own Ray worker process."""
    from mcep.cores import limit_cores

    cores = limit_cores(threads)  # first: JAX is not imported yet in this fresh worker
    import ray

    # The sweep file's relative paths (out, datasets) mean the same on every node as where
    # the sweep was started, and config.json records them as a run without Ray would.
    if not os.path.isdir(cwd):
        raise UserError(
            f"{socket.gethostname()}: no directory {cwd} (where the sweep was started; its "
            "relative paths are relative to it)"
        )
    os.chdir(cwd)

    from mcep.rundir import claim_owner, write_json
    from mcep.sweep import run_job

    record = {
        "token": token,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "node": ray.get_runtime_context().get_node_id(),
        "cores": cores,
        "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    Path(status_file).parent.mkdir(parents=True, exist_ok=True)
    write_json(Path(status_file), record)
    force = is_stale_claim(claim_owner(Path(job.config.run.out)), stale)
    return run_job(job, progress=False, force=force)


def is_stale_claim(owner: dict | None, stale: dict | None) -> bool:
    """Is the run directory's claim ``owner`` exactly the one of an attempt that Ray reported
    dead (``stale``: its host and pid)?"""
    if owner is None or stale is None or stale.get("pid") is None:
        return False
    return (owner.get("host"), owner.get("pid")) == (stale.get("host"), stale.get("pid"))


# ----------------------------------------------------------------------------------------------
# the cluster


def _check_reachable(address: str) -> None:
    if address == "auto":
        return  # ray.init finds the local cluster's address file, or says there is none
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise UserError(f"--address {address!r}: expected 'auto' or HOST:PORT, e.g. 10.0.0.1:6379")
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as err:
        raise UserError(
            f"--address {address}: no Ray cluster reachable there ({err.strerror or err}); "
            "start one with `ray start --head`"
        ) from None


def connect(address: str | None, cpus: int | None) -> bool:
    """Connect to Ray (a cluster, or a new local instance); True if the instance is ours."""
    import logging

    try:
        import ray
    except ImportError:
        raise UserError('--ray needs Ray: pip install "mcep[ray]"') from None
    if address is None:
        if cpus is not None and cpus <= 0:
            raise UserError(f"--ray-cpus must be positive, got {cpus}")
        ray.init(
            num_cpus=cpus or os.cpu_count(),
            object_store_memory=200 * 2**20,  # tasks pass only configs and one-line results
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.WARNING,
        )
        return True
    if cpus is not None:
        raise UserError("--ray-cpus is for a local Ray instance; a cluster has its own CPUs")
    _check_reachable(address)
    try:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise UserError(f"--address {address}: cannot join the Ray cluster ({first})") from None
    return False


def check_fits(resources: Resources) -> None:
    """A job that no node can hold would wait forever: say so now."""
    import ray

    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if not any(
        n.get("CPU", 0) >= resources.cpus and n.get("GPU", 0) >= resources.gpus for n in nodes
    ):
        most = max(((n.get("CPU", 0), n.get("GPU", 0)) for n in nodes), default=(0, 0))
        raise UserError(
            f"[resources] cpus = {resources.cpus:g}, gpus = {resources.gpus:g}: no node of the "
            f"Ray cluster has that much (the largest has {most[0]:g} CPUs, {most[1]:g} GPUs)"
        )


# ----------------------------------------------------------------------------------------------
# the live view


@dataclass
class JobView:
    job: Job
    state: str = "pending"  # submitted | running | done | skipped | failed
    token: str | None = None
    retries: int = 0
    node: str = ""
    step: int = 0
    note: str = ""
    stale: dict | None = field(default=None, repr=False)


def _last_step(run: Path) -> int:
    """The latest step a run directory records: its last checkpoint or metrics row."""
    from mcep import checkpoint as ckpt

    found = ckpt.list_checkpoints(run / "checkpoints")
    step = found[-1][0] if found else 0
    try:
        with open(run / "metrics.jsonl", "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
            lines = f.read().splitlines()
    except OSError:
        return step
    for line in reversed(lines):
        try:
            return max(step, int(json.loads(line)["step"]))
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short, or cut at the front by the seek
    return step


def _read_status(path: Path) -> dict | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return record if isinstance(record, dict) else None


def refresh(views: list[JobView], out: Path) -> None:
    for v in views:
        if v.state not in ("submitted", "running"):
            continue
        record = _read_status(status_path(out, v.job))
        if record is not None and record.get("token") == v.token:
            v.state, v.node = "running", str(record.get("host", "?"))
        v.step = max(v.step, _last_step(Path(v.job.config.run.out)))


def _row(v: JobView) -> list[str]:
    where = f"running on {v.node}" if v.state == "running" else v.state
    return [
        str(v.job.index),
        v.job.name,
        where,
        f"{v.step}/{v.job.config.run.steps}",
        str(v.retries),
        v.note,
    ]


HEADER = ["job", "name", "state", "step", "retries", "note"]


class LiveView:
    """A table redrawn in place on a terminal; a line per change of a job otherwise."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self.drawn = 0
        self.seen: dict[int, tuple] = {}

    def draw(self, views: list[JobView]) -> None:
        from mcep.report import format_table

        if self.tty:
            counts = {s: sum(v.state == s for v in views) for s in ("running", "done", "failed")}
            head = f"{len(views)} jobs: " + ", ".join(f"{n} {s}" for s, n in counts.items())
            text = head + "\n" + format_table(HEADER, [_row(v) for v in views]) + "\n"
            if self.drawn:
                self.stream.write(f"\x1b[{self.drawn}F\x1b[J")
            self.stream.write(text)
            self.drawn = text.count("\n")
        else:
            for v in views:
                key = (v.state, v.node, v.retries, v.note)
                if self.seen.get(v.job.index) != key:
                    self.seen[v.job.index] = key
                    row = _row(v)
                    note = f" ({row[5]})" if row[5] else ""
                    self.stream.write(
                        f"[job {row[0]}] {row[1]}: {row[2]}, step {row[3]}, "
                        f"retries {row[4]}{note}\n"
                    )
        self.stream.flush()


# ----------------------------------------------------------------------------------------------
# the sweep


def _one_line(text: str, limit: int = 200) -> str:
    line = next((ln.strip() for ln in str(text).splitlines() if ln.strip()), "")
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _task_error(err: Any) -> str:
    cause = getattr(err, "cause", None)
    if isinstance(cause, UserError):
        return _one_line(str(cause))
    if cause is not None:
        return _one_line(f"{type(cause).__name__}: {cause}")
    return _one_line(str(err))


def run_on_ray(args: Any, out: Path, jobs: list[Job], resources: Resources) -> int:
    """Run every job that is not done as a Ray task; the --report table at the end."""
    from mcep.report import markdown_table
    from mcep.sweep import _check_same_config, job_status, report_rows

    for job in jobs:
        _check_same_config(job)  # before anything runs, as the jobs would each refuse
    ours = connect(args.address, args.ray_cpus)
    import ray

    try:
        check_fits(resources)
        threads = task_threads(resources)
        remote = ray.remote(max_calls=1, max_retries=0)(_job_task).options(
            num_cpus=resources.cpus,
            num_gpus=resources.gpus,
            runtime_env={"env_vars": task_env(resources)},
        )
        views = [JobView(job) for job in jobs]
        running: dict[Any, JobView] = {}

        def submit(v: JobView) -> None:
            v.token, v.state, v.node = uuid.uuid4().hex, "submitted", ""
            path = str(status_path(out, v.job).absolute())
            running[remote.remote(v.job, threads, os.getcwd(), path, v.token, v.stale)] = v

        for v in views:
            status, v.step = job_status(v.job)
            if status == "done":
                v.state, v.note = "done", "done already"
            else:
                submit(v)
        print(
            f"{args.spec}: {len(jobs)} jobs, {len(running)} to run on Ray "
            f"({resources.cpus:g} CPU, {resources.gpus:g} GPU each, {threads} XLA thread(s) "
            f"on CPU, up to {resources.max_retries} retries)",
            flush=True,
        )
        view = LiveView()
        view.draw(views)
        while running:
            ready, _ = ray.wait(list(running), num_returns=len(running), timeout=args.refresh)
            for ref in ready:
                v = running.pop(ref)
                try:
                    ok, what = ray.get(ref)
                    skipped = what.startswith("skipped")
                    v.state = "failed" if not ok else "skipped" if skipped else "done"
                    v.note = what
                except (ray.exceptions.RayTaskError, ray.exceptions.TaskCancelledError) as err:
                    v.state, v.note = "failed", _task_error(err)
                except ray.exceptions.RayError as err:  # the worker or its node died
                    record = _read_status(status_path(out, v.job))
                    if record is not None and record.get("token") == v.token:
                        v.stale = {"host": record.get("host"), "pid": record.get("pid")}
                    if v.retries < resources.max_retries:
                        v.retries += 1
                        v.note = f"retried after: {_one_line(str(err), 100)}"
                        submit(v)
                    else:
                        v.state, v.note = "failed", _one_line(str(err))
                v.step = max(v.step, _last_step(Path(v.job.config.run.out)))
            refresh(views, out)
            view.draw(views)
    finally:
        if ours:
            ray.shutdown()

    header, rows, notes = report_rows(jobs)
    print("\n" + markdown_table(header, rows) + "\n\n" + notes)
    failed = [v for v in views if v.state == "failed"]
    for v in failed:
        print(f"mcep sweep: job {v.job.index} ({v.job.name}) failed: {v.note}", file=sys.stderr)
    if failed:
        print(f"mcep sweep: {len(failed)} of {len(jobs)} job(s) failed", file=sys.stderr)
        return 1
    return 0
