"""One configuration per algorithm: `mcep train ALGO`, only its own flags, every resolved value
recorded, re-creation from a record, old records still readable."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mcep.cli import main
from mcep.config import flag_names, from_json, from_legacy_json, is_legacy, to_json
from mcep.registry import entries

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--hidden", "16", "16", "--batch-size", "32", "--no-progress", "--eval-episodes", "1"]


def run_cli(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("algo", list(entries()))
def test_help_shows_only_the_algorithms_own_flags_in_under_100_lines(algo, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")  # the width of a plain terminal
    with pytest.raises(SystemExit) as done:
        main(["train", algo, "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert len(text.splitlines()) <= 100
    own = flag_names(entries()[algo].config)
    for other, e in entries().items():
        for flag in flag_names(e.config) - own:
            assert f"{flag} " not in text and f"{flag}\n" not in text, (algo, other, flag)
    assert "--dataset" in text and "--seeds" in text


@pytest.mark.parametrize(
    "algo, foreign, owner",
    [
        ("awac-mcep", "--alpha-eval", "td3bc-mcep"),
        ("td3bc", "--alpha-eval", "td3bc-mcep"),  # the strengths of X-mcep are not X's
        ("iql-mcep", "--lambda-target", "awac"),
        ("cql", "--top-fraction", "bc-10"),
    ],
)
def test_a_foreign_flag_is_one_error_and_nothing_is_written(
    algo, foreign, owner, hopper_random, tmp_path, capsys
):
    out = tmp_path / "run"
    args = ["train", algo, "--dataset", str(hopper_random), "--out", str(out), foreign, "5"]
    code, _, err = run_cli(args, capsys)
    assert code == 2 and err.count("\n") == 1
    assert f"{foreign} does not apply to {algo}" in err and owner in err
    assert not out.exists()


def test_an_unknown_flag_names_the_closest_one(hopper_random, capsys):
    code, _, err = run_cli(["train", "td3bc", "--dataset", "x", "--alpha-targe", "3"], capsys)
    assert code == 2 and "--alpha-targe" in err and "did you mean --alpha-target" in err


def test_old_command_form_is_refused_with_the_new_one(capsys):
    code, _, err = run_cli(["train", "--algo", "td3bc", "--dataset", "x"], capsys)
    assert code == 2 and "mcep train ALGO" in err


def test_config_records_every_resolved_value_and_recreates_the_run(hopper_random, tmp_path, capsys):
    first, again = tmp_path / "first", tmp_path / "again"
    args = ["train", "iql-mcep", "--dataset", str(hopper_random), "--steps", "60"]
    args += ["--eval-every", "30", "--log-every", "30", "--beta-eval", "6", *TINY]
    assert run_cli([*args, "--out", str(first)], capsys)[0] == 0
    record = json.loads((first / "config.json").read_text())
    assert [k for k, v in record.items() if v is None] == []
    assert record["algo"] == "iql-mcep" and record["mcep_version"]
    assert record["env"] == "Hopper-v5"  # the dataset's own env id, resolved
    assert record["decay_steps"] == 60  # the run's --steps, resolved and recorded
    assert record["eval_actor_lr"] == record["actor_lr"] == 3e-4
    assert record["beta_eval"] == [6.0] and record["beta_target"] == 3.0
    assert "lambda_eval" not in record and "td3bc" not in record

    cfg_path = first / "config.json"
    code = run_cli(["train", "--config", str(cfg_path), "--out", str(again)], capsys)[0]
    assert code == 0
    assert (again / "metrics.jsonl").read_text() == (first / "metrics.jsonl").read_text()
    again_record = json.loads((again / "config.json").read_text())
    assert {**again_record, "out": None} == {**record, "out": None}


def test_dql_clip_is_resolved_from_the_dataset_name_and_recorded(tmp_path):
    from mcep.config import resolve

    cfg = from_json({"algo": "dql", "dataset": "data/walker2d-medium-replay-v5.hdf5"})
    assert cfg.params.grad_norm is None
    resolved = resolve(cfg, "Walker2d-v5", act_dim=6)
    assert resolved.params.grad_norm == 4.0  # the public code's walker2d-medium-replay clip
    assert to_json(resolved)["grad_norm"] == 4.0
    cql = resolve(from_json({"algo": "cql", "dataset": "x.hdf5"}), "Hopper-v5", act_dim=3)
    assert cql.params.target_entropy == -3.0


def test_iql_extension_keeps_its_recorded_schedule_and_equals_a_fresh_run_with_it(
    hopper_random, tmp_path, capsys
):
    """--resume --steps M of IQL continues with the recorded decay horizon: the same records
    as a fresh M-step run told that horizon (and a note says so)."""
    short, full = tmp_path / "short", tmp_path / "full"
    common = ["--dataset", str(hopper_random), "--eval-every", "20", "--log-every", "20", *TINY]
    assert run_cli(["train", "iql", *common, "--steps", "40", "--out", str(short)], capsys)[0] == 0
    code, _, err = run_cli(
        ["train", "--resume", str(short), "--steps", "60", "--no-progress"], capsys
    )
    assert code == 0 and "decays to 0 over its recorded decay_steps 40" in err
    fresh = ["train", "iql", *common, "--steps", "60", "--decay-steps", "40", "--out", str(full)]
    assert run_cli(fresh, capsys)[0] == 0
    assert (short / "metrics.jsonl").read_text() == (full / "metrics.jsonl").read_text()


def test_a_stricter_evaluation_strength_is_warned_about_not_refused(
    hopper_random, tmp_path, capsys
):
    args = ["train", "awac-mcep", "--dataset", str(hopper_random), "--steps", "10"]
    args += ["--lambda-eval", "2", "0.5", "--eval-every", "10", "--log-every", "10"]
    code, _, err = run_cli([*args, *TINY, "--out", str(tmp_path / "r")], capsys)
    assert code == 0
    warning = [ln for ln in err.splitlines() if ln.startswith("mcep: warning:")]
    assert len(warning) == 1 and "lambda 2 constrains more than the target's 1" in warning[0]


@pytest.mark.parametrize(
    "run_dir",
    ["results/experiments/hopper-medium-td3bc-mcep-40k", "results/choose/hopper-medium-replay-60k"],
)
def test_committed_records_of_mcep_0_1_read_as_the_runs_they_describe(run_dir, tmp_path, capsys):
    old = json.loads((ROOT / run_dir / "config.json").read_text())
    assert is_legacy(old) and old["alpha_target"] is None  # null meant the registry's 2.5
    cfg = from_legacy_json(old)
    assert cfg.algo == "td3bc-mcep" and cfg.params.alpha_target == 2.5
    assert cfg.params.alpha_eval == tuple(old["alpha_eval"])
    assert cfg.params.hidden == tuple(old["td3bc"]["hidden"])
    assert cfg.run.seeds == tuple(old["seeds"]) and cfg.run.dataset == old["dataset"]
    # `mcep report` still reads the directory (its table: the runs' own last scores).
    code, text, err = run_cli(["report", str(ROOT / run_dir), "--out", str(tmp_path)], capsys)
    assert code == 0, err
    assert "alpha=2.5" in text and "alpha=10" in text


def test_every_committed_sweep_file_loads_with_todays_fields():
    from mcep.sweep import load_sweep

    files = sorted((ROOT / "configs" / "sweeps").glob("*.toml"))
    assert len(files) >= 8
    for path in files:
        _, jobs = load_sweep(path)
        assert jobs, path
        for job in jobs:
            assert job.config.algo in entries()


def test_run_options_and_algorithm_fields_never_share_a_name():
    from dataclasses import fields

    from mcep.config import RUN_FIELDS

    for name, e in entries().items():
        clash = set(RUN_FIELDS) & {f.name for f in fields(e.config)}
        assert not clash, (name, clash)


def test_a_new_default_applies_to_new_runs_only(tmp_path):
    """CRR's policy head became Acme's: a new run and a sweep job without the setting get it,
    a run recorded before the setting existed loads with the head it ran with."""
    import dataclasses
    import json

    from mcep.config import from_json
    from mcep.registry import default_config
    from mcep.rundir import load_run_config

    assert default_config("crr-mcep").policy_head == "acme"
    job = {"algo": "crr-mcep", "dataset": "data/x.hdf5", "beta_target": 1.0}
    assert from_json(job).params.policy_head == "acme"  # a sweep job's settings
    cfg = from_json(job)
    record = {"algo": "crr-mcep", **dataclasses.asdict(cfg.run), **dataclasses.asdict(cfg.params)}
    record = json.loads(json.dumps(record))
    (tmp_path / "config.json").write_text(json.dumps(record))
    assert load_run_config(tmp_path).params.policy_head == "acme"  # recorded: kept
    del record["policy_head"]
    (tmp_path / "config.json").write_text(json.dumps(record))
    assert load_run_config(tmp_path).params.policy_head == "clipped"  # recorded before
    # a family without the setting is left alone (from_json would refuse a foreign key)
    awac = from_json({"algo": "awac", "dataset": "data/x.hdf5"})
    record = {"algo": "awac", **dataclasses.asdict(awac.run), **dataclasses.asdict(awac.params)}
    (tmp_path / "config.json").write_text(json.dumps(record))
    assert load_run_config(tmp_path).params == awac.params


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("policy_head", "acmee", "policy_head = 'acmee': expected one of 'clipped', 'acme'"),
        ("eval_selection", "best", "expected one of 'softmax', 'argmax', 'sample'"),
        ("hidden", 256, "hidden = 256: expected a list"),
        ("hidden", [256, "x"], "hidden = [256, 'x']: expected a list of an integer"),
        ("max_action", "one", "max_action = 'one': expected a number"),
        ("env", 5, "env = 5: expected a string"),
    ],
)
def test_a_record_or_sweep_value_of_the_wrong_kind_is_one_error(key, value, message):
    """Values from a config.json or a sweep file skip the command line's parser; the same
    kinds are checked (a Literal's choices, lists, numbers, strings), and None where allowed."""
    from mcep.errors import UserError

    algo = "dql-mcep" if key == "eval_selection" else "crr-mcep"
    with pytest.raises(UserError) as err:
        from_json({"algo": algo, "dataset": "data/x.hdf5", key: value}, where="s.toml: job 0")
    assert message in str(err.value)
    assert str(err.value).startswith("s.toml: job 0: ") and "\n" not in str(err.value)
    ok = from_json({"algo": "crr-mcep", "dataset": "d", "max_action": None, "beta_target": 2})
    assert ok.run.max_action is None and ok.params.beta_target == 2
