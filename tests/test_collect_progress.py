"""`mcep data runs`: the status of SAC runs comes from their progress.jsonl, not by hand."""

import json

import pytest

from mcep.cli import main
from mcep.collect.progress import summarize_run


def _run(tmp_path, evals, cut_tail=False):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(
        json.dumps({"env_id": "Toy-v0", "seed": 3, "eval_episodes": 5})
    )
    lines = [
        json.dumps(
            {
                "step": 10_000 * (i + 1),
                "eval_return": e,
                "eval_std": 1.0,
                "train_return_recent": e - 1,
                "episodes": i,
                "time": 100.0 * i,
            }
        )
        for i, e in enumerate(evals)
    ]
    text = "\n".join(lines) + "\n" + ('{"step": 999' if cut_tail else "")
    (run / "progress.jsonl").write_text(text)
    return run


def test_summary_values_from_progress(tmp_path):
    # last eval 90 -> medium threshold 30: the first row reaching it is step 30000 (eval 31)
    run = _run(tmp_path, [5.0, 20.0, 31.0, 120.0, 90.0], cut_tail=True)
    s = summarize_run(run, medium_fraction=1 / 3, speed_window=20_000)
    assert s["env_id"] == "Toy-v0" and s["seed"] == 3
    assert s["step"] == 50_000 and s["last_eval"] == 90.0
    assert (s["best_eval"], s["best_step"]) == (120.0, 40_000)
    assert (s["medium_step_now"], s["medium_eval_now"]) == (30_000, 31.0)
    # rows at steps 30k, 40k, 50k; times 200, 300, 400 -> 20000 steps / 200 s
    assert s["steps_per_s"] == pytest.approx(100.0)


def test_cli_writes_table_with_its_command(tmp_path, capsys):
    run = _run(tmp_path, [1.0, 3.0])
    out = tmp_path / "runs.md"
    assert main(["data", "runs", str(run), "--out", str(out)]) == 0
    text = out.read_text()
    assert f"mcep data runs {run} --out {out}" in text
    assert "| Toy-v0 | 3 | 20000 | 3 +- 1 | 3 (20000) | 10000 (1) |" in text
    assert "| Toy-v0 |" in capsys.readouterr().out


def test_missing_progress_is_a_one_line_error(tmp_path, capsys):
    assert main(["data", "runs", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "progress.jsonl: not found" in err and err.count("\n") == 1
