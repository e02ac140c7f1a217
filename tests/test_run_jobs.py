"""results/run-jobs.sh: a sweep's jobs on a fresh machine, skipping the committed ones."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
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
