"""The README's table of bad inputs: each gets a one-line error naming the file, flag or value
and what was expected, exit status 2, and nothing written."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from mcep.cli import main


@pytest.fixture(scope="module")
def bad_files(hopper_random, tmp_path_factory):
    """Broken copies of the suite's random Hopper-v5 file, one fault each."""
    root = tmp_path_factory.mktemp("bad")
    with h5py.File(hopper_random) as src:
        arrays = {k: src[k][:] for k in ("observations", "actions", "rewards", "terminals")}
        arrays["timeouts"] = src["timeouts"][:]
        attrs = dict(src.attrs)

    def write(name, **changes):
        d = {**arrays, **changes}
        with h5py.File(root / name, "w") as f:
            for k, v in d.items():
                if v is not None:
                    f[k] = v
            f.attrs.update(attrs)
        return root / name

    nan_obs = arrays["observations"].copy()
    nan_obs[10, 2] = np.nan
    (root / "text.hdf5").write_text("not hdf5\n")
    return {
        "missing": root / "nope.hdf5",
        "text": root / "text.hdf5",
        "no_rewards": write("no_rewards.hdf5", rewards=None),
        "flat_obs": write("flat_obs.hdf5", observations=arrays["observations"][:, 0]),
        "short_actions": write("short_actions.hdf5", actions=arrays["actions"][:-5]),
        "nan": write("nan.hdf5", observations=nan_obs),
        "empty": write("empty.hdf5", **{k: v[:0] for k, v in arrays.items()}),
        "good": hopper_random,
    }


# (case, dataset file, extra flags, what the message must say) -- the README's table
CASES = [
    ("missing file", "missing", [], "nope.hdf5"),
    ("not HDF5", "text", [], "text.hdf5: not an HDF5 file"),
    ("missing key", "no_rewards", [], "missing required key(s) 'rewards'"),
    ("wrong shape", "flat_obs", [], "'observations' has shape (3000,); expected (N, dim)"),
    ("length mismatch", "short_actions", [], "'actions' has 2995 rows but 'observations' has"),
    ("NaN / inf", "nan", [], "1 non-finite value(s) (first at row 10: nan)"),
    ("empty dataset", "empty", [], "'observations' has 0 rows; expected at least one"),
    ("observation size vs env", "good", ["--env", "InvertedPendulum-v5"], "expects 4/1"),
    ("unknown env id", "good", ["--env", "Hopper-v9"], "Hopper-v9"),
    ("zero strength", "good", ["--alpha-target", "0"], "--alpha-target 0: constraint strengths"),
    ("negative strength", "good", ["--alpha-target", "-1"], "--alpha-target -1: constraint"),
    ("--steps 0", "good", ["--steps", "0"], "--steps must be positive, got 0"),
    ("--eval-episodes 0", "good", ["--eval-episodes", "0"], "--eval-episodes must be positive"),
    ("repeated seeds", "good", ["--seeds", "1", "1"], "--seeds 1 1: seeds must differ"),
    ("foreign flag", "good", ["--lambda-eval", "0.5"], "--lambda-eval does not apply to td3bc"),
]


@pytest.mark.parametrize("case, file, extra, message", CASES, ids=[c[0] for c in CASES])
def test_mcep_train_bad_input(case, file, extra, message, bad_files, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "td3bc", "--dataset", str(bad_files[file]), "--steps", "10"]
    code = main([*argv, *extra, "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2, (case, err)
    assert err.count("\n") == 1 and err.startswith("mcep: error:") and message in err, err
    assert not out.exists()


@pytest.mark.parametrize("file", ["missing", "text", "no_rewards", "nan", "empty"])
def test_mcep_data_info_bad_files(file, bad_files, capsys):
    code = main(["data", "info", str(bad_files[file])])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and str(bad_files[file].name) in err


def test_a_minari_id_that_is_not_installed(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    out = tmp_path / "run"
    code = main(["train", "td3bc", "--dataset", "mujoco/hopper/nothing-v0", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "Minari dataset 'mujoco/hopper/nothing-v0' not found" in err
    assert not out.exists()


def test_a_sweep_file_with_an_unknown_field(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text(
        f'out = "{tmp_path / "sw"}"\n[train]\nalgo = "td3bc"\ndataset = "d.hdf5"\n'
        "alpha_targt = 3.0\n[grid]\nseeds = [[0]]\n"
    )
    code = main(["sweep", str(spec)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "'alpha_targt' is not a setting of td3bc; did you mean 'alpha_target'?" in err
    assert not (tmp_path / "sw").exists()
