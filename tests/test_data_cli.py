"""``mcep data info``: output, and every bad input as one line on stderr with exit 2."""

from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest

from mcep.cli import main
from mcep.data import write_d4rl

N = 10
TERMINALS = np.array([0, 0, 1, 0, 0, 0, 0, 1, 0, 0], dtype=np.float32)
TIMEOUTS = np.array([0, 0, 0, 0, 0, 1, 0, 1, 0, 0], dtype=np.float32)


def rows() -> dict:
    i = np.arange(N, dtype=np.float32)
    return {
        "observations": np.stack([i, 10 + i, -i], axis=1),
        "actions": np.stack([i / 10, -i / 10], axis=1),
        "rewards": i + 1,  # episode returns 6, 15, 15, 19
        "terminals": TERMINALS.copy(),
        "timeouts": TIMEOUTS.copy(),
    }


def raw_file(path, arrays) -> str:
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    return str(path)


CARD = {"algorithm": "SAC", "training_step": 300000, "policy_return": 1100.5, "env_id": "Hopper-v5"}


def test_info_json(tmp_path, capsys):
    path = write_d4rl(
        tmp_path / "d.hdf5", rows(), {"ref_min_score": 0.0, "ref_max_score": 20.0}, CARD
    )
    assert main(["data", "info", path, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    expected = {
        "transitions": 8,
        "episodes": 4,
        "obs_dim": 3,
        "act_dim": 2,
        "return_mean": 13.75,
        "return_min": 6.0,
        "return_max": 19.0,
        "env_id": "Hopper-v5",
        "ref_min_score": 0.0,
        "ref_max_score": 20.0,
        "normalized_return_mean": 68.75,
        "source": path,
        "format": "d4rl",
    }
    for key, value in expected.items():
        assert out[key] == value, key
    assert out["card"] == CARD
    assert list(out["card"])[:4] == ["env_id", "algorithm", "training_step", "policy_return"]


def test_info_table(tmp_path, capsys):
    path = raw_file(tmp_path / "d.h5", rows())
    assert main(["data", "info", path]) == 0
    lines = capsys.readouterr().out.splitlines()
    table = dict(line.split(None, 1) for line in lines)
    assert table["transitions"] == "8" and table["episodes"] == "4"
    assert table["return_mean"] == "13.75" and table["env_id"] == "-"
    starts = {len(line) - len(line.split(None, 1)[1]) for line in lines}
    assert len(starts) == 1  # values aligned in one column


def test_info_minari(tmp_path, capsys, monkeypatch):
    pytest.importorskip("minari")
    from mcep.data import write_minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ep = {
        "observations": np.zeros((4, 2)),
        "actions": np.zeros((3, 1)),
        "rewards": np.array([1.0, 2.0, 3.0]),
        "terminations": [False, False, True],
        "truncations": [False] * 3,
    }
    write_minari("ns/toy-v0", [ep, ep], None, ref_min_score=0.0, ref_max_score=12.0)
    assert main(["data", "info", "ns/toy-v0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["transitions"], out["episodes"], out["obs_dim"], out["act_dim"]) == (6, 2, 2, 1)
    assert (out["return_mean"], out["format"], out["ref_max_score"]) == (6.0, "minari", 12.0)
    assert out["normalized_return_mean"] == 50.0


def _bad(tmp_path, case):
    """Make the bad input for ``case``; return (argument, words the message must contain)."""
    p = tmp_path / "bad.hdf5"
    a = rows()
    if case == "missing_file":
        return str(tmp_path / "nope.hdf5"), ["no such file"]
    if case == "not_hdf5":
        p.write_text("observations,actions\n1,2\n")
        return str(p), ["not an HDF5 file"]
    if case == "truncated":
        raw_file(p, a)
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])
        return str(p), ["truncated"]
    if case.startswith("missing_"):
        key = case[len("missing_") :]
        del a[key]
        return raw_file(p, a), [f"'{key}'", "missing"]
    if case == "unequal":
        a["actions"] = a["actions"][:-1]
        return raw_file(p, a), ["'actions'", "9 rows", "10"]
    if case == "nan_obs":
        a["observations"][3, 1] = np.nan
        return raw_file(p, a), ["'observations'", "non-finite", "row 3"]
    if case == "inf_rewards":
        a["rewards"][7] = np.inf
        return raw_file(p, a), ["'rewards'", "non-finite", "row 7"]
    if case == "nan_timeouts":
        a["timeouts"][0] = np.nan
        return raw_file(p, a), ["'timeouts'", "non-finite"]
    if case == "actions_range":
        a["actions"][4, 0] = 1.001
        return raw_file(p, a), ["'actions'", "outside [-1, 1]", "row 4"]
    if case == "bad_shape":
        a["rewards"] = np.ones((N, 2), np.float32)
        return raw_file(p, a), ["'rewards'", "(10, 2)"]
    if case == "minari_id":
        return "mujoco/nothing/here-v0", ["'mujoco/nothing/here-v0'", "not found", str(tmp_path)]
    if case == "not_minari_dir":
        (tmp_path / "empty").mkdir()
        return str(tmp_path / "empty"), ["not a Minari dataset directory"]
    raise AssertionError(case)


CASES = [
    "missing_file",
    "not_hdf5",
    "truncated",
    "missing_observations",
    "missing_actions",
    "missing_rewards",
    "missing_terminals",
    "unequal",
    "nan_obs",
    "inf_rewards",
    "nan_timeouts",
    "actions_range",
    "bad_shape",
    "minari_id",
    "not_minari_dir",
]


@pytest.mark.parametrize("case", CASES)
def test_bad_input_one_line_exit_2(tmp_path, capsys, monkeypatch, case):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    arg, words = _bad(tmp_path, case)
    before = sorted(os.listdir(tmp_path))
    assert main(["data", "info", arg, "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("mcep: error: ")
    assert "Traceback" not in captured.err
    if case not in ("minari_id",):
        assert arg in lines[0]  # names the file
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert sorted(os.listdir(tmp_path)) == before  # nothing written


def test_action_rounding_tolerated(tmp_path, capsys):
    a = rows()
    a["actions"][4, 0] = 1.00005
    assert main(["data", "info", raw_file(tmp_path / "ok.hdf5", a)]) == 0


def test_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["data", "info", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "mcep data info" in out and "PATH_OR_ID" in out and "--json" in out
