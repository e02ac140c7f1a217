"""End-to-end: mcep train / evaluate on Hopper-v5, exact resume, bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcep.cli import main

TINY = ["--hidden", "32", "32", "--batch-size", "64", "--no-progress"]


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def rows(path):
    return [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]


def test_train_then_evaluate_hopper(hopper_random, tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "train",
        "td3bc-mcep",
        "--dataset",
        str(hopper_random),
        "--env",
        "Hopper-v5",
        "--steps",
        "400",
        "--seeds",
        "0",
        "1",
        "--eval-every",
        "200",
        "--log-every",
        "100",
        "--eval-episodes",
        "2",
        "--alpha-eval",
        "5",
        "10",
        "--out",
        str(out),
        *TINY,
    ]
    code, _, err = run_cli(args, capsys)
    assert code == 0, err
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["alpha_eval"] == [5.0, 10.0] and cfg["seeds"] == [0, 1]
    records = rows(out)
    train_rows = [r for r in records if "policy" not in r]
    eval_rows = [r for r in records if "policy" in r]
    assert [r["step"] for r in train_rows] == [100, 100, 200, 200, 300, 300, 400, 400]
    assert {"critic_loss", "actor_loss", "q_mean"} <= set(train_rows[0])
    # two evaluations x two seeds x (target + two evaluation policies)
    assert len(eval_rows) == 12
    assert {(r["policy"], r["strength"]) for r in eval_rows} == {
        ("target", 2.5),
        ("evaluation", 5.0),
        ("evaluation", 10.0),
    }
    for r in eval_rows:
        assert r["reference_scores"] == "D4RL v2 reference scores (hopper)"
        expected = 100 * (r["return_mean"] + 20.272305) / (3234.3 + 20.272305)
        assert r["normalized_score"] == pytest.approx(expected)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "step_000000200.npz",
        "step_000000400.npz",
    ]

    # Q diagnostics: recompute seed 1's alpha=10 evaluation policy's Q gap at step 400 from
    # the checkpoint, one slot at a time without vmap or jit.
    import jax
    import numpy as np

    from mcep.data import load_dataset
    from mcep.policy_eval import q_probe_rows
    from mcep.rundir import load_latest

    _, _, agent, states, obs_mean, obs_std, step = load_latest(out)
    assert step == 400
    ds = load_dataset(str(hopper_random))
    idx = q_probe_rows(len(ds))
    assert idx.size == min(2048, len(ds)) and idx[0] == 0 and idx[-1] == len(ds) - 1
    obs = ((ds.observations[idx] - obs_mean) / obs_std).astype(np.float32)
    act = ds.actions[idx].astype(np.float32)
    seed1 = jax.tree.map(lambda x: x[1], states)
    critic = agent.base.critic_params(seed1.base)
    actor = jax.tree.map(lambda x: x[1], seed1.eval_actors)  # second strength: alpha 10
    q_pi = np.asarray(agent.base.q_value(critic, obs, agent.base.act(actor, obs, None)))
    q_data = np.asarray(agent.base.q_value(critic, obs, act))
    (row,) = [r for r in eval_rows if r["step"] == 400 and r["seed"] == 1 and r["strength"] == 10.0]
    assert row["q_policy"] == pytest.approx(q_pi.mean(), rel=1e-4, abs=1e-5)
    assert row["q_gap"] == pytest.approx((q_pi - q_data).mean(), rel=1e-4, abs=1e-5)
    assert all(isinstance(r["q_gap"], float) for r in eval_rows)

    code, table, err = run_cli(["evaluate", str(out), "--episodes", "2"], capsys)
    assert code == 0, err
    assert "target" in table and "evaluation" in table and "D4RL v2" in table
    # The evaluation at the same state and start seeds as training gives the same returns.
    code, js, _ = run_cli(
        [
            "evaluate",
            str(out),
            "--episodes",
            "2",
            "--env-seed",
            "10000",
            "--json",
            "--policy",
            "evaluation:10",
        ],
        capsys,
    )
    got = [json.loads(line) for line in js.splitlines()]
    assert [g["strength"] for g in got] == [10.0, 10.0]
    last = {
        (r["seed"]): r["return_mean"]
        for r in eval_rows
        if r["step"] == 400 and r["strength"] == 10.0
    }
    assert {g["seed"]: g["return_mean"] for g in got} == pytest.approx(last)


def test_resume_is_exact(hopper_random, tmp_path, capsys):
    common = [
        "train",
        "td3bc-mcep",
        "--dataset",
        str(hopper_random),
        "--seeds",
        "0",
        "1",
        "--eval-every",
        "200",
        "--log-every",
        "100",
        "--eval-episodes",
        "1",
        *TINY,
    ]
    full, part = tmp_path / "full", tmp_path / "part"
    assert run_cli([*common, "--steps", "600", "--out", str(full)], capsys)[0] == 0
    # Stop early at a step that is not on the evaluation schedule, then extend.
    assert run_cli([*common, "--steps", "350", "--out", str(part)], capsys)[0] == 0
    assert (
        run_cli(["train", "--resume", str(part), "--steps", "600", "--no-progress"], capsys)[0] == 0
    )
    assert (part / "metrics.jsonl").read_text() == (full / "metrics.jsonl").read_text()
    # A run killed after writing rows but before its checkpoint: resume from the previous one.
    (part / "checkpoints" / "step_000000600.npz").unlink()
    with (part / "metrics.jsonl").open("a") as f:
        f.write('{"step": 650, "seed": 0, "critic_loss": 1.0}\n{"step": 700, "se')
    assert run_cli(["train", "--resume", str(part), "--no-progress"], capsys)[0] == 0
    assert (part / "metrics.jsonl").read_text() == (full / "metrics.jsonl").read_text()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--dataset", "/nonexistent/file.hdf5"], "/nonexistent/file.hdf5"),
        (["--alpha-eval", "5", "--lambda-eval", "0.5"], "--lambda-eval does not apply to td3bc"),
        (["--alpha-eval", "0"], "--alpha-eval 0: constraint strengths must be positive"),
        (["--eval-episodes", "0"], "--eval-episodes must be positive"),
        (["--steps", "0"], "--steps must be positive"),
        (["--env", "InvertedPendulum-v5"], "expects 4/1"),
        (["--seeds", "1", "1"], "seeds must differ"),
        (["--env", "Hopper-v9"], "Hopper-v9"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(hopper_random, tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    args = ["--dataset", str(hopper_random), "--steps", "10", "--out", str(out), *TINY]
    code, _, err = run_cli(["train", "td3bc-mcep", *args, *extra], capsys)
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("mcep: error:") and message in err
    assert not out.exists()


def test_refuses_to_overwrite_a_run(hopper_random, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.jsonl").write_text('{"step": 1, "seed": 0}\n')
    args = ["train", "td3bc", "--dataset", str(hopper_random), "--steps", "50", "--out", str(out)]
    args += TINY
    code, _, err = run_cli(args, capsys)
    assert code == 2 and "--resume" in err
    assert (out / "metrics.jsonl").read_text() == '{"step": 1, "seed": 0}\n'
    assert sorted(p.name for p in out.iterdir()) == ["metrics.jsonl"]


def test_bench_prints_one_json_line():
    # In a fresh process, as a user runs it (bench turns the compilation cache off). Its
    # vmapped init over seeds is what hung in CI before mcep.nets.unbatched_orthogonal.
    argv = ["bench", "--algo", "td3bc-mcep", "--steps", "20", "--chunk", "10"]
    argv += ["--transitions", "1000", "--json"]
    done = subprocess.run(
        [sys.executable, "-m", "mcep.cli", *argv], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    (line,) = done.stdout.splitlines()
    result = json.loads(line)
    assert result["algo"] == "td3bc-mcep" and result["num_eval_policies"] == 1
    assert result["updates_per_s"] > 0 and result["compile_s"] > 0
    assert result["compile_cached_s"] > 0  # the same program again, from the cache it wrote


def test_bench_compiles_into_its_own_cache_and_restores_the_settings(tmp_path):
    import jax

    from mcep.bench import fresh_compile_cache

    before = jax.config.jax_compilation_cache_dir
    with fresh_compile_cache() as folder:
        jax.jit(lambda x: x * 3.0 + 1.0).lower(np.float32(2.0)).compile()
        written = list(Path(folder).iterdir())
    assert written  # the program went into the bench's own, empty cache
    assert not Path(folder).exists() and jax.config.jax_compilation_cache_dir == before
