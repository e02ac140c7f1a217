"""results/run-jobs.sh: a sweep's jobs on a fresh machine, skipping the committed ones."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_runs_only_the_jobs_not_committed(hopper_random, tmp_path):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(
        f'out = "{tmp_path}/runs/tiny"\n[train]\nalgo = "bc"\ndataset = "{hopper_random}"\n'
        "steps = 20\neval_every = 20\neval_episodes = 1\nbatch_size = 16\nhidden = [8, 8]\n"
        "[grid]\nseeds = [[0], [1], [2], [3]]\n"
    )
    res = tmp_path / "results" / "tiny"
    (res / "seeds=0").mkdir(parents=True)
    (res / "seeds=0" / "metrics.jsonl").write_text("{}\n")  # committed: not to run again
    # seeds=2: claimed by a live process (another writer): skipped; seeds=3: claimed by a
    # process that is gone (a session that ended): run, train taking the claim over
    gone = subprocess.Popen(["true"])
    gone.wait()
    for seeds, pid in (("seeds=2", os.getpid()), ("seeds=3", gone.pid)):
        (tmp_path / "runs" / "tiny" / seeds).mkdir(parents=True)
        claim = {"pid": pid, "host": socket.gethostname(), "since": "t", "command": "x"}
        (tmp_path / "runs" / "tiny" / seeds / ".claim").write_text(json.dumps(claim))
    finish = tmp_path / "finish.sh"  # a finish script that records what it was given
    finish.write_text(f'echo "$MCEP $PY" >> {tmp_path}/finished\n')
    # the repository's own environment: the running interpreter's (its bin/mcep, bin/python)
    venv = tmp_path / "repo"
    venv.mkdir()
    (venv / ".venv").symlink_to(sys.prefix)
    env = {**os.environ, "CODE": str(ROOT)}
    r = subprocess.run(
        ["bash", str(ROOT / "results" / "run-jobs.sh"), str(sweep), str(res), str(finish)],
        cwd=venv, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "runs" / "tiny" / "seeds=0").exists()
    done = tmp_path / "runs" / "tiny" / "seeds=1"
    assert json.loads((done / "config.json").read_text())["seeds"] == [1]
    assert json.loads((done / "run.json").read_text())["action_bound"] == 1.0
    assert "start seeds=1" in r.stdout and "seeds=0" not in r.stdout
    assert "seeds=2" not in r.stdout and not (tmp_path / "runs/tiny/seeds=2/config.json").exists()
    assert "start seeds=3" in r.stdout and "taking over the claim" in r.stderr
    assert json.loads((tmp_path / "runs/tiny/seeds=3/config.json").read_text())["seeds"] == [3]
    lines = (tmp_path / "finished").read_text().splitlines()  # once after each job run
    assert len(lines) == 2
    (line,) = set(lines)  # the same wrapper both times
    wrapper = Path(line.split()[0])
    assert not wrapper.exists()  # removed at the end


def test_a_job_whose_dataset_another_process_makes_comes_after_the_others(hopper_random, tmp_path):
    """While another core makes a job's dataset (it holds the dataset's flock), this core runs
    the jobs after it and waits for that maker only when nothing else is left."""
    later = tmp_path / "d1" / "hopper-later.hdf5"  # missing: another process is making it
    later.parent.mkdir()
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(
        f'out = "{tmp_path}/runs/tiny"\n[train]\nalgo = "bc"\n'
        "steps = 20\neval_every = 20\neval_episodes = 1\nbatch_size = 16\nhidden = [8, 8]\n"
        f'[grid]\ndataset = ["{later}", "{hopper_random}"]\n'
    )
    res = tmp_path / "results" / "tiny"
    res.mkdir(parents=True)
    finish = tmp_path / "finish.sh"
    finish.write_text("true\n")
    repo = tmp_path / "repo"
    repo.mkdir()
    (repo / ".venv").symlink_to(sys.prefix)
    log = tmp_path / "log"
    with open(f"{later}.lock", "w") as lock, open(log, "w") as out:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the other maker
        p = subprocess.Popen(
            ["bash", str(ROOT / "results" / "run-jobs.sh"), str(sweep), str(res), str(finish)],
            cwd=repo, env={**os.environ, "CODE": str(ROOT)}, stdout=out,
            stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        deadline = time.monotonic() + 300
        while "waiting for the maker" not in log.read_text():
            assert p.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.5)
        ran = log.read_text()
        # the second job ran to its end while the first waited; nothing started the first
        assert (
            "hopper-later.hdf5 is being made by another process: dataset=hopper-later later" in ran
        )
        assert "start dataset=hopper-random" in ran and "start dataset=hopper-later" not in ran
        assert (tmp_path / "runs/tiny/dataset=hopper-random/metrics.jsonl").is_file()
        assert not (tmp_path / "runs/tiny/dataset=hopper-later").exists()
        shutil.copy(hopper_random, later)  # the maker's dataset, then its lock let go
        fcntl.flock(lock, fcntl.LOCK_UN)
        assert p.wait(timeout=300) == 0, log.read_text()
    ran = log.read_text()
    assert ran.index("start dataset=hopper-random") < ran.index("start dataset=hopper-later")
    assert ran.count("start ") == 2 and "make " not in ran  # each job once; this core made none
    cfg = json.loads((tmp_path / "runs/tiny/dataset=hopper-later/config.json").read_text())
    assert cfg["dataset"] == str(later)


def test_finish_leaves_a_job_whose_follow_ups_another_process_runs(tmp_path):
    """Both cores run finish.sh after their jobs; a job another finisher holds (its lock under
    runs/.locks/) is left to it, and done by the next run once that lock is free."""
    job = "dataset=hopper-medium-v5__seeds=0"
    run = tmp_path / "runs" / "table1-v5" / "td3bc-mcep" / job
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"seeds": [0], "steps": 20}))
    (run / "run.json").write_text("{}\n")
    (run / "metrics.jsonl").write_text('{"step": 20, "seed": 0}\n')
    (run / "checkpoints" / "step_000000020.npz").write_bytes(b"")  # finished
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "job_state.py").symlink_to(ROOT / "results" / "job_state.py")
    calls = tmp_path / "calls"
    fake = tmp_path / "mcep"  # records its calls; choose writes the files it is asked for
    fake.write_text(
        f'#!/bin/bash\necho "$1" >> {calls}\n'
        'if [ "$1" = choose ]; then d=$(dirname "$4"); touch "$4" "$6" "$d/choose.png"; '
        "else echo '{}'; fi\n"
    )
    fake.chmod(0o755)
    env = {**os.environ, "MCEP": str(fake), "PY": sys.executable}
    script = ["bash", str(ROOT / "results" / "table1-v5" / "finish.sh")]
    (tmp_path / "runs" / ".locks").mkdir()
    with open(tmp_path / "runs" / ".locks" / f"td3bc-mcep__{job}.finish", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another finisher at work on this job
        r = subprocess.run(script, cwd=tmp_path, env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert f"td3bc-mcep/{job}: finished by another process" in r.stdout
        assert not calls.exists() and not (tmp_path / "results" / "table1-v5").exists()
    r = subprocess.run(script, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert calls.read_text().split() == ["evaluate"] * 3 + ["choose"]
    small = tmp_path / "results" / "table1-v5" / "td3bc-mcep" / job
    assert sorted(p.name for p in small.iterdir()) == ["config.json", "metrics.jsonl", "run.json"]
    inference = tmp_path / "results/table1-v5/inference/hopper-medium-v5__td3bc-mcep__seeds=0.jsonl"
    assert inference.read_text() == "{}\n" * 3
    assert (tmp_path / "results/choose/table1-v5/td3bc-mcep" / job / "choose.png").is_file()


def test_redo_stands_in_for_a_lost_run_only_when_it_is_that_run(hopper_random, tmp_path):
    """results/table1-v5/redo.sh re-runs a committed job whose run directory was lost: its
    follow-ups run only when the re-run read the same dataset copy and logged the committed
    metrics.jsonl byte for byte; a re-run that differs is moved aside and nothing reads it."""
    repo = tmp_path / "repo"
    repo.mkdir()
    (repo / ".venv").symlink_to(sys.prefix)
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(
        'out = "runs/table1-v5/bc-mcep"\n[train]\nalgo = "bc"\n'
        "steps = 40\neval_every = 20\nlog_every = 10\neval_episodes = 1\nbatch_size = 16\n"
        f'hidden = [8, 8]\n[grid]\ndataset = ["{hopper_random}"]\nseeds = [[0], [1]]\n'
    )
    job = "dataset=hopper-random__seeds=0"
    run = repo / "runs" / "table1-v5" / "bc-mcep" / job
    # the job as it once ran: its small files committed, its run directory then lost
    cmd = [str(Path(sys.prefix) / "bin" / "mcep"), "train", "bc", "--dataset", str(hopper_random)]
    cmd += ["--steps", "40", "--eval-every", "20", "--log-every", "10", "--eval-episodes", "1"]
    cmd += ["--batch-size", "16", "--hidden", "8", "8", "--seeds", "0", "--out", str(run)]
    cmd += ["--no-progress"]
    env = {**os.environ, "PJRT_NPROC": "1", "PYTHONPATH": str(ROOT / "src")}
    subprocess.run(cmd, cwd=repo, env=env, check=True, capture_output=True, timeout=600)
    committed = repo / "results" / "table1-v5" / "bc-mcep" / job
    committed.mkdir(parents=True)
    for name in ("config.json", "run.json", "metrics.jsonl"):
        shutil.copy(run / name, committed / name)
    good = (committed / "metrics.jsonl").read_text()
    assert good.count("\n") >= 4
    shutil.rmtree(run)
    calls = tmp_path / "calls"
    fake = tmp_path / "mcep"  # the follow-ups: records its calls, writes what choose is asked for
    fake.write_text(
        f'#!/bin/bash\necho "$1 $2" >> {calls}\n'
        'if [ "$1" = choose ]; then d=$(dirname "$4"); touch "$4" "$6" "$d/choose.png"; '
        "else echo '{}'; fi\n"
    )
    fake.chmod(0o755)
    env = {**os.environ, "CODE": str(ROOT), "SWEEPS": str(sweep), "MCEP": str(fake)}
    env["REDO_POLL_S"] = "1"
    script = ["bash", str(ROOT / "results" / "table1-v5" / "redo.sh"), "bc-mcep", job]
    choose = repo / "results" / "choose" / "table1-v5" / "bc-mcep" / job
    choose.mkdir(parents=True)
    (choose / "choose.json.missing").write_text("lost\n")

    # a committed file that this code does not give (one logged number off): stopped, aside
    lines = good.splitlines(keepends=True)
    lines[2] = lines[2].replace('"seed": 0', '"seed": 0, "x": 1')
    assert "".join(lines) != good
    (committed / "metrics.jsonl").write_text("".join(lines))
    r = subprocess.run(script, cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "metrics.jsonl differs from the committed file: stopped" in r.stdout
    assert not run.exists() and (repo / "runs/redo-failed/bc-mcep" / job / "config.json").is_file()
    assert not calls.exists() and (choose / "choose.json.missing").is_file()
    assert not (repo / "results/table1-v5/redo").exists()

    # the committed file as the job wrote it: the re-run is that run, and the follow-ups run
    (committed / "metrics.jsonl").write_text(good)
    r = subprocess.run(script, cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (run / "metrics.jsonl").read_text() == good
    assert calls.read_text().split("\n")[:-1] == [f"evaluate {run.relative_to(repo)}"] * 3 + [
        f"choose {run.relative_to(repo)}"
    ]
    assert (choose / "choose.json").is_file() and not (choose / "choose.json.missing").exists()
    inference = repo / "results/table1-v5/inference/hopper-random__bc-mcep__seeds=0.jsonl"
    assert inference.read_text() == "{}\n" * 3
    record = (repo / "results/table1-v5/redo" / f"bc-mcep__{job}.txt").read_text()
    assert "byte-identical" in record and f"--out runs/table1-v5/bc-mcep/{job}" in record
