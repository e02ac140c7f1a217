"""One writer per run directory, the divergence guard, damaged checkpoints, and faults injected
on purpose (kill -9, failing writes): nothing half-written, nothing lost, exact resume."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from mcep.cli import main

TINY = ["--hidden", "16", "16", "--batch-size", "32", "--no-progress", "--eval-episodes", "1"]


def run_cli(args, capsys):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def strict_rows(path: Path) -> list[dict]:
    """Every line of a metrics file as strict JSON (NaN/Infinity refused)."""

    def refuse(name):
        raise ValueError(f"{path}: non-finite value {name}")

    return [json.loads(ln, parse_constant=refuse) for ln in path.read_text().splitlines()]


def td3bc_args(dataset, out, steps, *extra):
    return [
        "train", "td3bc", "--dataset", dataset, "--steps", steps, "--eval-every", "200",
        "--log-every", "100", "--out", out, "--seeds", "0", "1", "2", "3", *TINY, *extra,
    ]  # fmt: skip


# ----------------------------------------------------------------------------------------------
# the divergence guard


def test_a_critic_that_blows_up_is_caught_and_nothing_non_finite_is_written(
    hopper_random, tmp_path, capsys
):
    # TD3BC with a critic learning rate of 10: |Q| ~1e5 within two updates.
    out = tmp_path / "run"
    args = ["train", "td3bc", "--dataset", hopper_random, "--steps", "400", "--critic-lr", "10"]
    args += ["--eval-every", "200", "--log-every", "100", "--seeds", "0", "1", "--out", out]
    code, _, err = run_cli([*args, *TINY], capsys)
    assert code == 3 and err.count("\n") == 1
    assert "diverged: seed 0 at step" in err and "seed 1 at step" in err
    assert "no seed is left" in err
    rows = strict_rows(out / "metrics.jsonl")
    events = [r for r in rows if r.get("event") == "diverged"]
    assert sorted(r["seed"] for r in events) == [0, 1]
    assert all("exceeds the bound" in r["reason"] or "not finite" in r["reason"] for r in events)
    assert not [r for r in rows if "policy" in r]  # no evaluation row was written as a score
    record = json.loads((out / "config.json").read_text())
    assert record["q_bound"] > 0  # resolved from the data and recorded


def test_other_seeds_go_on_exactly_and_reports_leave_the_diverged_one_out(
    hopper_random, tmp_path, capsys
):
    guarded, plain = tmp_path / "guarded", tmp_path / "plain"
    common = ["--critic-lr", "0.3"]
    # With this bound seed 2 is caught at once (its first Q estimates are ~20), the others not.
    code, _, err = run_cli(td3bc_args(hopper_random, guarded, 400, *common, "--q-bound=18"), capsys)
    assert code == 3 and "seed 2 at step 2" in err and "the other 3 seed(s) trained" in err
    assert run_cli(td3bc_args(hopper_random, plain, 400, *common, "--q-bound", 0), capsys)[0] == 0
    got, ref = strict_rows(guarded / "metrics.jsonl"), strict_rows(plain / "metrics.jsonl")
    assert [r for r in got if r.get("event")] == [
        {"step": 2, "seed": 2, "event": "diverged", "reason": "|q_mean| 20.2 exceeds the bound 18"}
    ]
    # The healthy seeds' rows are the ones a run without the guard writes, bitwise.
    assert [r for r in got if not r.get("event")] == [r for r in ref if r["seed"] != 2]

    code, text, _ = run_cli(["report", guarded], capsys)
    assert code == 0 and "over 3 seeds" in text and "seed 2 at step 2" in text
    code, text, _ = run_cli(["table", guarded], capsys)
    assert code == 0 and "diverged seeds left out: [2]" in text

    # Resumed and extended, the diverged seed stays out (and the guard keeps watching).
    assert run_cli(["train", "--resume", guarded, "--steps", 600, "--no-progress"], capsys)[0] == 3
    assert run_cli(["train", "--resume", plain, "--steps", 600, "--no-progress"], capsys)[0] == 0
    got, ref = strict_rows(guarded / "metrics.jsonl"), strict_rows(plain / "metrics.jsonl")
    caught = {r["seed"]: r["step"] for r in got if r.get("event")}
    assert caught[2] == 2 and not [r for r in got if r["seed"] == 2 and not r.get("event")]
    kept = [r for r in got if not r.get("event")]
    assert all(r in ref for r in kept)  # every row written is the unguarded run's own
    for r in ref:  # and every row of a seed before it was caught is there
        if r["step"] < caught.get(r["seed"], 10**9) and r["seed"] != 2:
            assert r in kept, r


def test_the_last_healthy_checkpoint_of_a_diverged_seed_is_kept(hopper_random, tmp_path, capsys):
    out = tmp_path / "run"
    args = td3bc_args(hopper_random, out, 600, "--critic-lr", "0.3", "--q-bound", 14)
    code, _, err = run_cli([*args, "--keep-checkpoints", 1], capsys)
    assert code == 3 and "last healthy checkpoint: step 200" in err
    steps = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert "step_000000200.npz" in steps  # kept beyond --keep-checkpoints 1 for the diverged seeds


# ----------------------------------------------------------------------------------------------
# one writer per run directory


def wait_for(folder: Path, proc: subprocess.Popen, log: Path, timeout: float = 300.0) -> None:
    """Wait for ``proc`` to write a checkpoint into ``folder``. If it exits first, or has
    written none after ``timeout`` seconds (the first comes in ~10 s here), fail with its
    stderr; a process still running is sent SIGABRT first, so Python's fault handler adds
    every thread's stack."""
    t0 = time.time()
    while not any(folder.glob("step_*.npz")):  # no folder yet: nothing found
        running = proc.poll() is None
        if running and time.time() - t0 < timeout:
            time.sleep(0.2)
            continue
        what = "still running" if running else f"exited with {proc.returncode}"
        if running:
            proc.send_signal(signal.SIGABRT)
            proc.wait(timeout=60)
        raise AssertionError(
            f"no checkpoint in {folder} after {time.time() - t0:.0f} s; the writer {what}; "
            f"its stderr:\n{log.read_text(errors='replace')[-20000:]}"
        )


def test_a_diverged_q_reads_above_its_bound():
    from mcep.train import exceeds_phrase

    assert exceeds_phrase(20.24, 18.0) == "|q_mean| 20.2 exceeds the bound 18"
    # close to the bound: the digits it takes to tell them apart, not "6.96e+03 ... 6.96e+03"
    assert exceeds_phrase(6962.4, 6961.1) == "|q_mean| 6962 exceeds the bound 6961"
    assert exceeds_phrase(6960.04, 6960.01) == "|q_mean| 6960.04 exceeds the bound 6960.01"


def test_an_old_reason_with_equal_digits_reads_just_past_the_bound():
    from mcep.report import diverged_note, reason_text

    old = {"step": 9, "seed": 1, "event": "diverged",
           "reason": "|q_mean| 6.96e+03 exceeds the bound 6.96e+03"}  # fmt: skip
    assert reason_text(old) == "|q_mean| just past the bound 6.96e+03"
    new = dict(old, reason="|q_mean| 7.1e+03 exceeds the bound 6.96e+03")
    assert reason_text(new) == new["reason"]  # digits that differ stand as recorded
    assert reason_text(dict(old, reason="q_mean not finite")) == "q_mean not finite"
    assert diverged_note([old]) == (
        "Diverged, left out of every mean: "
        "seed 1 at step 9 (|q_mean| just past the bound 6.96e+03)."
    )


def test_a_saturated_policy_head_is_named_once_per_seed():
    from mcep.train import HEAD_SATURATED, saturated_heads

    warned: set[int] = set()
    rows = [{"step": 1000, "seed": 0, "head_mean_abs": 0.7},
            {"step": 1000, "seed": 1, "head_mean_abs": HEAD_SATURATED + 1.1}]  # fmt: skip
    (first,) = saturated_heads(rows, warned)
    assert first.startswith("seed 1: the target policy's pre-tanh |mean| reached 11.1 (")
    assert "by step 1000" in first and "--normalize-states" in first
    later = [{**rows[1], "step": 2000}, {"step": 2000, "seed": 0, "critic_loss": 1.0}]
    assert saturated_heads(later, warned) == []  # seed 1 once; a row without the head: nothing
    assert warned == {1}


def test_train_warns_of_a_saturated_head(hopper_random, tmp_path, capsys, monkeypatch):
    import mcep.train

    monkeypatch.setattr(mcep.train, "HEAD_SATURATED", -1.0)  # any logged head counts
    args = ["train", "crr", "--dataset", hopper_random, "--steps", 40, "--log-every", 20,
            "--eval-every", 40, "--out", tmp_path / "crr", "--seeds", 0, 1, *TINY]  # fmt: skip
    code, _, err = run_cli(args, capsys)
    assert code == 0, err
    lines = [ln for ln in err.splitlines() if "pre-tanh |mean| reached" in ln]
    assert [ln.split(": ")[3] for ln in lines] == ["seed 0", "seed 1"]  # once each, not per row
    rows = strict_rows(tmp_path / "crr" / "metrics.jsonl")
    assert all(r["head_std"] > 0 for r in rows if "critic_loss" in r)


def test_a_second_writer_is_refused_and_the_first_run_is_untouched(hopper_random, tmp_path):
    out = tmp_path / "run"
    args = [sys.executable, "-m", "mcep.cli", *map(str, td3bc_args(hopper_random, out, 10**6))]
    log = tmp_path / "first.stderr"
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    with log.open("w") as err:
        first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err, env=env)
    try:
        # Any checkpoint: the first (step 200) is pruned (--keep-checkpoints 2) within a second
        # on a fast machine, and two CI runs polled past it while the writer trained on.
        wait_for(out / "checkpoints", first, log)
        second = subprocess.run(
            [sys.executable, "-m", "mcep.cli", "train", "--resume", str(out), "--no-progress"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert first.poll() is None  # the first is still training
        assert second.returncode == 2 and second.stderr.count("\n") == 1
        assert f"being written by pid {first.pid} on {socket.gethostname()}" in second.stderr
    finally:
        first.kill()
        first.wait()
    rows = strict_rows(out / "metrics.jsonl")
    keys = [(r["step"], r["seed"], r.get("policy"), r.get("strength")) for r in rows]
    assert len(keys) == len(set(keys))  # every row once: the second wrote nothing
    assert json.loads((out / ".claim").read_text())["pid"] == first.pid  # left by the kill


def test_a_dead_claim_is_taken_over_and_another_hosts_is_not(hopper_random, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    claim = {"pid": dead.pid, "host": socket.gethostname(), "since": "then"}
    (out / ".claim").write_text(json.dumps(claim))
    code, _, err = run_cli(td3bc_args(hopper_random, out, 100), capsys)
    assert code == 0 and "mcep: warning:" in err and "its process is gone" in err
    assert not (out / ".claim").exists()

    (out / ".claim").write_text(json.dumps({"pid": 1, "host": "elsewhere", "since": "then"}))
    resume = ["train", "--resume", out, "--steps", 200, "--no-progress"]
    before = (out / "metrics.jsonl").read_text()
    code, _, err = run_cli(resume, capsys)
    assert code == 2 and "claimed by pid 1 on elsewhere" in err and "--force" in err
    assert (out / "metrics.jsonl").read_text() == before  # refused before writing anything
    code, _, err = run_cli([*resume, "--force"], capsys)
    assert code == 0 and "taking over the claim of pid 1 on elsewhere since then (--force)" in err


# ----------------------------------------------------------------------------------------------
# damaged checkpoints, kill -9, failing writes


def test_a_damaged_latest_checkpoint_falls_back_to_the_one_before(hopper_random, tmp_path, capsys):
    full, part = tmp_path / "full", tmp_path / "part"
    assert run_cli(td3bc_args(hopper_random, full, 600), capsys)[0] == 0
    assert run_cli(td3bc_args(hopper_random, part, 600), capsys)[0] == 0
    latest = part / "checkpoints" / "step_000000600.npz"
    latest.write_bytes(latest.read_bytes()[:1000])  # cut short
    code, _, err = run_cli(["train", "--resume", part, "--no-progress"], capsys)
    assert code == 0 and "damaged checkpoint" in err and "step_000000600.npz" in err
    assert (part / "metrics.jsonl").read_text() == (full / "metrics.jsonl").read_text()
    assert (part / "checkpoints" / "step_000000600.npz.damaged").exists()

    for path in (part / "checkpoints").glob("step_*.npz"):
        path.write_bytes(b"not a zip")
    code, _, err = run_cli(["train", "--resume", part, "--no-progress"], capsys)
    assert code == 2 and "no checkpoint can be read" in err


def assert_complete(run: Path) -> None:
    """Every file of a run directory that exists under its final name is whole."""
    from mcep import checkpoint as ckpt

    for name in ("config.json", "run.json"):
        if (run / name).exists():
            json.loads((run / name).read_text())
    if (run / "metrics.jsonl").exists():
        strict_rows(run / "metrics.jsonl")
    for _, path in ckpt.list_checkpoints(run / "checkpoints"):
        with np.load(path) as z:
            assert "__meta__" in z.files
    assert not list(run.rglob("*.tmp"))


@pytest.mark.slow
def test_kill_9_at_random_points_loses_nothing_and_resume_is_exact(hopper_random, tmp_path, capsys):
    full, part = tmp_path / "full", tmp_path / "part"
    assert run_cli(td3bc_args(hopper_random, full, 2000), capsys)[0] == 0
    rng = np.random.default_rng(0)
    cmd = [sys.executable, "-m", "mcep.cli", *map(str, td3bc_args(hopper_random, part, 2000))]
    resume = [sys.executable, "-m", "mcep.cli", "train", "--resume", str(part), "--no-progress"]
    for _ in range(3):
        # As a user would: the same command again while nothing is recorded, then --resume.
        again = resume if (part / "config.json").exists() else cmd
        proc = subprocess.Popen(again, stderr=subprocess.DEVNULL)
        time.sleep(float(rng.uniform(8.0, 30.0)))  # start-up (imports, compile) is ~10 s here
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert_complete(part)
    assert (part / "config.json").exists()  # at least one kill came after the run started
    code, _, err = run_cli(["train", "--resume", part, "--no-progress"], capsys)
    assert code == 0, err
    assert (part / "metrics.jsonl").read_text() == (full / "metrics.jsonl").read_text()


@pytest.mark.slow
def test_kill_9_during_data_make_leaves_no_half_written_dataset(tmp_path):
    from mcep.data import load_dataset

    rng = np.random.default_rng(1)
    for attempt in range(3):
        out = tmp_path / f"try{attempt}" / "hopper-random-v5.hdf5"
        out.parent.mkdir()
        cmd = [sys.executable, "-m", "mcep.cli", "data", "make", "hopper-random-v5"]
        cmd += ["--size", "20000", "--out", str(out), "--no-progress"]
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(float(rng.uniform(2.0, 14.0)))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        # Under its final name a dataset is whole or absent; temp files start with ".".
        if out.exists():  # every one of its 20000 rows (the transition view drops the last)
            with h5py.File(out) as f:
                assert f["observations"].shape[0] == 20000
            assert len(load_dataset(str(out))) >= 19999
        assert all(p.name.startswith(".") for p in out.parent.iterdir() if p != out)


def test_a_failing_write_is_one_error_and_leaves_the_previous_files(
    hopper_random, tmp_path, capsys, monkeypatch
):
    import errno

    out = tmp_path / "run"
    assert run_cli(td3bc_args(hopper_random, out, 200), capsys)[0] == 0
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    real_replace = os.replace

    def full_disk(src, dst, *a, **k):
        if "step_000000400" in str(dst):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(dst))
        return real_replace(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", full_disk)
    code, _, err = run_cli(["train", "--resume", out, "--steps", 400, "--no-progress"], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "step_000000400.npz: No space left on device" in err
    monkeypatch.setattr(os, "replace", real_replace)
    ckpts = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ckpts == ["step_000000200.npz"]  # no half-written checkpoint, the old one intact
    assert (out / "checkpoints" / "step_000000200.npz").read_bytes() == before["step_000000200.npz"]
    assert not (out / ".claim").exists()
