"""mcep report: means and standard errors over seeds, last vs best, from a known metrics file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mcep.cli import main
from mcep.report import episodes_phrase, mean_stderr, score_summary, span_phrase, steps_phrase


def eval_row(step, seed, policy, strength, score):
    return {
        "step": step,
        "seed": seed,
        "policy": policy,
        "strength": strength,
        "strength_name": "alpha",
        "return_mean": 10 * score,
        "return_std": 0.0,
        "normalized_score": score,
        "reference_scores": "test refs",
        "episodes": 5,
        "env_id": "Hopper-v5",
        "q_policy": score / 5,
        "q_gap": score / 10,
    }


ROWS = [
    {"step": 10, "seed": 0, "critic_loss": 1.0, "actor_loss": 0.5, "q_mean": 2.0},
    eval_row(10, 0, "target", 2.5, 40.0),
    eval_row(10, 1, "target", 2.5, 60.0),
    eval_row(10, 0, "evaluation", 10.0, 70.0),
    eval_row(10, 1, "evaluation", 10.0, 50.0),
    eval_row(20, 0, "target", 2.5, 30.0),
    eval_row(20, 1, "target", 2.5, 50.0),
    eval_row(20, 0, "evaluation", 10.0, 80.0),
    eval_row(20, 1, "evaluation", 10.0, 90.0),
]


def test_mean_stderr_by_hand():
    m, se = mean_stderr([1.0, 2.0, 3.0, 6.0])
    assert m == 3.0
    assert se == pytest.approx(np.sqrt(((4 + 1 + 0 + 9) / 3) / 4))
    assert mean_stderr([5.0]) == (5.0, 0.0)


def test_score_summary_last_and_best():
    target, evaluation = score_summary(ROWS)
    assert (target["policy"], target["strength"]) == ("target", 2.5)
    assert target["last"] == (40.0, pytest.approx(10.0))
    assert target["best"] == (50.0, pytest.approx(10.0))  # seeds' bests: 40, 60
    assert evaluation["last"] == (85.0, pytest.approx(5.0))
    assert evaluation["best"] == (85.0, pytest.approx(5.0))  # 80, 90
    assert target["seeds"] == 2 and target["step"] == 20


def test_report_cli_writes_table_and_plot(tmp_path, capsys):
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ROWS))
    assert main(["report", str(tmp_path)]) == 0
    text = (tmp_path / "summary.md").read_text()
    assert "| evaluation | alpha=10 | 85.0 +- 5.0 | 85.0 +- 5.0 |" in text
    assert "over 2 seeds" in text and "test refs" in text
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "no such metrics file" in capsys.readouterr().err


def _fake_run(root, name, algo, dataset, rows):
    run = root / name
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": algo, "dataset": dataset}))
    (run / "run.json").write_text(json.dumps({"dataset": {"source": dataset}}))
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return run


def test_table_over_runs_datasets_by_policies(tmp_path, capsys):
    mcep_run = _fake_run(tmp_path, "a", "td3bc-mcep", "data/hopper-medium-v5.hdf5", ROWS)
    plain = [eval_row(20, 0, "target", 2.5, 20.0), eval_row(20, 1, "target", 2.5, 40.0)]
    plain_run = _fake_run(tmp_path, "b", "td3bc", "data/hopper-expert-v5.hdf5", plain)
    out = tmp_path / "t.md"
    assert main(["table", str(mcep_run), str(plain_run), "--out", str(out)]) == 0
    text = out.read_text()
    # last step 20: target (30, 50) -> 40 +- 10; evaluation (80, 90) -> 85 +- 5
    header = "| dataset | td3bc-mcep target (alpha=2.5) | td3bc-mcep eval (alpha=10) | td3bc |"
    assert header in text
    assert "| hopper-medium-v5 | 40.0 +- 10.0 | 85.0 +- 5.0 | - |" in text
    assert "| hopper-expert-v5 | - | - | 30.0 +- 10.0 |" in text
    assert "| average | 40.0 (1) | 85.0 (1) | 30.0 (1) |" in text
    assert "2 seeds, 5 episodes per evaluation, reference scores: test refs" in text
    assert f"mcep table {mcep_run} {plain_run} --out {out}" in text
    # best: each seed's best over steps -> target (40, 60), evaluation (80, 90)
    assert main(["table", str(mcep_run), "--which", "best"]) == 0
    assert "| hopper-medium-v5 | 50.0 +- 10.0 | 85.0 +- 5.0 |" in capsys.readouterr().out


def test_table_refuses_two_runs_of_one_cell(tmp_path, capsys):
    a = _fake_run(tmp_path, "a", "td3bc-mcep", "data/x.hdf5", ROWS)
    b = _fake_run(tmp_path, "b", "td3bc-mcep", "data/x.hdf5", ROWS)
    assert main(["table", str(a), str(b)]) == 2
    assert "a second run of" in capsys.readouterr().err


def test_budget_phrases_name_one_value_once():
    assert span_phrase([2, 2]) == "2"
    assert span_phrase([3, 1, 2]) == "1-3"
    assert span_phrase([]) == "-"
    assert steps_phrase([300000, 300000]) == "update 300000"
    assert steps_phrase([300000, 100000]) == "updates 100000, 300000"
    assert steps_phrase(set()) == "-"
    rows = [
        {"policy": "target", "episodes": 10},
        {"policy": "evaluation", "episodes": 5},
        {"step": 1},
    ]
    assert episodes_phrase(rows) == "5-10 episodes per evaluation"
    assert episodes_phrase(rows[:1]) == "10 episodes per evaluation"
