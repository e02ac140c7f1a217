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


def test_policies_table_from_their_json(tmp_path, capsys):
    env = tmp_path / "toy-v0"
    env.mkdir()
    (env / "random.json").write_text(
        json.dumps({"env_id": "Toy-v0", "ref_min_score": -1.25, "ref_episodes": 100})
    )
    (env / "expert.json").write_text(
        json.dumps(
            {
                "env_id": "Toy-v0",
                "algorithm": "SAC",
                "training_step": 5000,
                "policy_return": 42.04,
                "policy_return_episodes": 100,
                "provisional": True,
                "weights_sha256": "ab" * 32,
            }
        )
    )
    out = tmp_path / "p.md"
    assert main(["data", "policies", "--dir", str(tmp_path), "--out", str(out)]) == 0
    text = out.read_text()
    assert "| Toy-v0 | random | None | - | -1.2 (100) | - |" in text  # random row first
    assert "| Toy-v0 | expert **provisional** | SAC | 5000 | 42.0 (100) | abababababab |" in text
    assert text.index("| random") < text.index("| expert")
    assert f"mcep data policies --dir {tmp_path} --out {out}" in text


def test_committed_policies_listed():
    from mcep.collect.policies import ASSETS
    from mcep.collect.progress import policy_rows

    rows = {(r["env_id"], r["role"]): r for r in policy_rows(ASSETS)}
    medium = json.loads((ASSETS / "hopper-v5" / "medium.json").read_text())
    assert rows[("Hopper-v5", "medium")]["training_step"] == medium["training_step"]
    assert rows[("Hopper-v5", "medium")]["return"] == medium["policy_return"]
    assert ("Hopper-v5", "expert") in rows and ("Walker2d-v5", "random") in rows
