"""`mcep sweep --ray`: a killed worker is retried and its job ends as if never interrupted;
per-task environment, core pinning, stale claims, bad addresses."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_sweep import write_spec

import mcep
from mcep.errors import UserError
from mcep.sweep import Resources, load_sweep

SRC = str(Path(mcep.__file__).parents[1])


def env_with_this_tree() -> dict[str, str]:
    """The environment for a subprocess, and the Ray workers it starts, to import this tree."""
    paths = [SRC, *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}


def test_task_environment():
    from mcep.sweep_ray import task_env, task_threads

    assert task_threads(Resources(cpus=0.5)) == 1 and task_threads(Resources(cpus=2.7)) == 2
    one = task_env(Resources(cpus=1))
    assert "--xla_cpu_multi_thread_eigen=false" in one["XLA_FLAGS"]
    assert "XLA_PYTHON_CLIENT_MEM_FRACTION" not in one
    shared = task_env(Resources(cpus=4, gpus=0.25))
    assert "XLA_FLAGS" not in shared  # four cores: Eigen may use them
    assert shared["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    assert shared["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.237"
    assert "XLA_PYTHON_CLIENT_MEM_FRACTION" not in task_env(Resources(gpus=1))


def test_only_the_dead_attempts_claim_is_taken_over():
    from mcep.sweep_ray import is_stale_claim

    dead = {"host": "node-3", "pid": 4242}
    assert is_stale_claim({"host": "node-3", "pid": 4242, "since": "t"}, dead)
    assert not is_stale_claim({"host": "node-3", "pid": 99, "since": "t"}, dead)
    assert not is_stale_claim({"host": "node-1", "pid": 4242, "since": "t"}, dead)
    assert not is_stale_claim({"host": "node-3", "pid": 4242}, None)  # no attempt died
    assert not is_stale_claim(None, dead)


def test_two_one_core_processes_get_different_cores(tmp_path):
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs two cores")
    # Their own lock folder: a Ray task or one-core bench of a test beside this one (another
    # test worker) holds cores in the shared one.
    env = {**env_with_this_tree(), "TMPDIR": str(tmp_path)}
    code = (
        "import json, os, sys, time; from mcep.cores import limit_cores; "
        "print(json.dumps(limit_cores(1)), os.environ['XLA_FLAGS'], flush=True); time.sleep(3)"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for _ in range(2)
    ]
    lines = [p.communicate(timeout=60)[0].split() for p in procs]
    cores = [json.loads(line[0]) for line in lines]
    assert all(len(c) == 1 for c in cores) and cores[0] != cores[1]
    assert all(line[1] == "--xla_cpu_multi_thread_eigen=false" for line in lines)


def test_bench_threads(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "mcep.cli", "bench", "--threads", "1", "--steps", "20"]
        + ["--chunk", "10", "--transitions", "1000", "--json"],
        capture_output=True,
        text=True,
        # its own core-lock folder (see test_two_one_core_processes_get_different_cores)
        env={**env_with_this_tree(), "MCEP_NO_COMPILE_CACHE": "1", "TMPDIR": str(tmp_path)},
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["threads"] == 1 and len(result["cores"]) == 1


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--ray", "--address", "127.0.0.1:1"], "--address 127.0.0.1:1: no Ray cluster reachable"),
        (["--ray", "--address", "nowhere"], "expected 'auto' or HOST:PORT"),
        (["--address", "auto"], "--address needs --ray"),
        (["--ray", "--ray-cpus", "2", "--address", "auto"], "--ray-cpus is for a local Ray"),
    ],
)
def test_bad_ray_flags_give_one_line_errors(tmp_path, capsys, flags, message):
    pytest.importorskip("ray")
    from mcep.cli import main

    spec = write_spec(tmp_path / "s.toml", "data/x.hdf5")
    assert main(["sweep", str(spec), *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not (tmp_path / "sweep").exists()


# Ten checkpoints: the kill comes after the first, and each chunk of 10 updates (with its
# evaluation and checkpoint) takes seconds, so nine remain to be redone after the retry.
STEPS = 100


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_its_job_ends_identical(hopper_random, tmp_path):
    """Two jobs on a local Ray of 2 CPUs; job 0's worker is killed after its first checkpoint.
    Both jobs' records end byte for byte as the same jobs trained directly."""
    pytest.importorskip("ray")
    from mcep import checkpoint as ckpt
    from mcep.train import train

    resources = "[resources]\ncpus = 1\nmax_retries = 2"
    spec = write_spec(tmp_path / "s.toml", hopper_random, steps=STEPS, resources=resources)
    out, jobs = load_sweep(spec)
    status, run0 = out / ".ray" / f"{jobs[0].name}.json", Path(jobs[0].config.run.out)
    sweep = subprocess.Popen(
        [sys.executable, "-m", "mcep.cli", "sweep", str(spec), "--ray", "--ray-cpus", "2"]
        + ["--refresh", "0.5"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env_with_this_tree(),
    )
    try:
        deadline = time.monotonic() + 420  # a busy 2-core machine: Ray, imports, compiles
        while time.monotonic() < deadline and sweep.poll() is None:
            found = ckpt.list_checkpoints(run0 / "checkpoints")
            if found and status.is_file():
                break
            time.sleep(0.05)
        else:
            pytest.fail("job 0 wrote no checkpoint in time")
        first = json.loads(status.read_text())
        assert json.loads((run0 / ".claim").read_text())["pid"] == first["pid"]
        assert found[-1][0] < STEPS, "job 0 finished before it could be killed"
        os.kill(first["pid"], signal.SIGKILL)
        printed, _ = sweep.communicate(timeout=420)
    finally:
        if sweep.poll() is None:
            sweep.kill()
    assert sweep.returncode == 0, printed
    assert f"[job 0] {jobs[0].name}: submitted, step" in printed
    assert "retries 1 (retried after:" in printed
    assert f"[job 0] {jobs[0].name}: done, step {STEPS}/{STEPS}, retries 1" in printed
    assert f"[job 1] {jobs[1].name}: done, step {STEPS}/{STEPS}, retries 0" in printed
    assert "| 1 | 5 | target | alpha=5 |" in printed  # the --report table at the end
    assert json.loads(status.read_text())["pid"] != first["pid"]
    assert not (run0 / ".claim").exists()

    for job in jobs:
        cfg = job.config
        direct = tmp_path / "direct" / job.name
        train(dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=str(direct))))
        got = (Path(cfg.run.out) / "metrics.jsonl").read_bytes()
        assert got == (direct / "metrics.jsonl").read_bytes(), job.name


def test_unknown_flag_combination_needs_no_ray(tmp_path):
    from mcep.sweep_ray import connect

    with pytest.raises(UserError, match="--ray-cpus must be positive"):
        connect(None, 0)


def test_live_view_redraws_in_place_on_a_terminal(tmp_path):
    import io

    from mcep.sweep_ray import JobView, LiveView

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    _, jobs = load_sweep(write_spec(tmp_path / "s.toml", "data/x.hdf5"))
    views = [JobView(j, state="submitted") for j in jobs]
    screen = Terminal()
    view = LiveView(screen)
    view.draw(views)
    views[0].state, views[0].node, views[0].step = "running", "node-2", 10
    views[1].state, views[1].note = "failed", "data/x.hdf5: no such file"
    view.draw(views)
    first, second = screen.getvalue().split("\x1b[", 1)
    assert first.startswith("2 jobs: 0 running, 0 done, 0 failed\n")
    lines = first.count("\n")
    assert second.startswith(f"{lines}F\x1b[J2 jobs: 1 running, 0 done, 1 failed")
    assert "running on node-2" in second and "10/20" in second
    assert "data/x.hdf5: no such file" in second


@pytest.mark.slow
def test_failed_jobs_are_listed_with_their_error_and_the_sweep_exits_non_zero(tmp_path):
    pytest.importorskip("ray")
    spec = write_spec(tmp_path / "s.toml", tmp_path / "nope.hdf5", resources="[resources]")
    done = subprocess.run(
        [sys.executable, "-m", "mcep.cli", "sweep", str(spec), "--ray", "--ray-cpus", "2"],
        capture_output=True,
        text=True,
        env=env_with_this_tree(),
        timeout=240,
    )
    assert done.returncode == 1, done.stderr
    for name in ("alpha_target=2.5", "alpha_target=5"):
        assert f"({name}) failed: {tmp_path / 'nope.hdf5'}: no such file" in done.stderr
    assert "2 of 2 job(s) failed" in done.stderr
    assert "retries 0" in done.stdout  # an error of the job itself is not retried
