"""D4RL reader (transition view, variants, metadata) and writer."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest

from mcep.data import Dataset, load_d4rl, load_dataset, write_d4rl
from mcep.data.episodes import flagged_episode_bounds
from mcep.errors import UserError

N = 10
# rows: 0 1 2 | 3 4 5 | 6 7 | 8 9
# row 2 terminal, row 5 timeout, row 7 terminal AND timeout, rows 8-9 cut off (no flag)
TERMINALS = np.array([0, 0, 1, 0, 0, 0, 0, 1, 0, 0], dtype=bool)
TIMEOUTS = np.array([0, 0, 0, 0, 0, 1, 0, 1, 0, 0], dtype=bool)
KEPT = [0, 1, 2, 3, 4, 6, 7, 8]  # row 5 (timeout) and row 9 (last) dropped
RETURNS = [1 + 2 + 3, 4 + 5 + 6, 7 + 8, 9 + 10]


def test_flagged_episodes_end_at_terminals_and_timeouts_and_keep_a_trailing_run():
    starts, stops = flagged_episode_bounds(TERMINALS | TIMEOUTS)
    assert (starts.tolist(), stops.tolist()) == ([0, 3, 6, 8], [3, 6, 8, 10])
    starts, stops = flagged_episode_bounds(TERMINALS[:8])
    assert (starts.tolist(), stops.tolist()) == ([0, 3], [3, 8])
    assert all(b.size == 0 for b in flagged_episode_bounds(np.zeros(0, bool)))


def rows(dtype=np.float32, column=False, timeouts=True, next_obs=False) -> dict:
    i = np.arange(N, dtype=np.float64)
    arrays = {
        "observations": np.stack([i, 10 + i], axis=1).astype(dtype),
        "actions": np.stack([i / 10, -i / 10], axis=1).astype(dtype),
        "rewards": (i + 1).astype(dtype),
        "terminals": TERMINALS.astype(dtype),
    }
    if timeouts:
        arrays["timeouts"] = TIMEOUTS.astype(dtype)
    if next_obs:
        arrays["next_observations"] = arrays["observations"] + 100
    if column:
        for k in ("rewards", "terminals", "timeouts"):
            if k in arrays:
                arrays[k] = arrays[k][:, None]
    return arrays


def write_raw(path, arrays, attrs=None):
    """Write with plain h5py (not our writer), as third-party files are."""
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    return str(path)


def obs_row(i):
    return [float(i), 10.0 + i]


def check_standard_view(ds: Dataset):
    assert len(ds) == 8
    np.testing.assert_array_equal(ds.observations, [obs_row(i) for i in KEPT])
    np.testing.assert_array_equal(ds.next_observations, [obs_row(i + 1) for i in KEPT])
    np.testing.assert_array_equal(ds.rewards, [i + 1 for i in KEPT])
    np.testing.assert_array_equal(ds.dones, [0, 0, 1, 0, 0, 0, 1, 0])
    np.testing.assert_allclose(ds.actions[:, 0], np.array(KEPT) / 10, rtol=1e-6)
    np.testing.assert_array_equal(ds.episode_returns, RETURNS)
    assert ds.num_episodes == 4
    for a in (ds.observations, ds.actions, ds.rewards, ds.next_observations, ds.dones):
        assert a.dtype == np.float32
    assert ds.rewards.shape == (8,) and ds.dones.shape == (8,)
    assert ds.obs_dim == 2 and ds.act_dim == 2


def test_transition_view(tmp_path):
    ds = load_d4rl(write_raw(tmp_path / "x.hdf5", rows()))
    check_standard_view(ds)
    assert ds.env_id is None and ds.ref_min_score is None and ds.metadata == {}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("column", [False, True])
def test_dtype_and_shape_variants(tmp_path, dtype, column):
    check_standard_view(load_d4rl(write_raw(tmp_path / "x.hdf5", rows(dtype, column))))


def test_bool_flags(tmp_path):
    arrays = rows()
    arrays["terminals"] = TERMINALS
    arrays["timeouts"] = TIMEOUTS
    check_standard_view(load_d4rl(write_raw(tmp_path / "x.hdf5", arrays)))


def test_next_observations_key_ignored_by_default(tmp_path):
    ds = load_d4rl(write_raw(tmp_path / "x.hdf5", rows(next_obs=True)))
    check_standard_view(ds)  # observations[i+1], not the key's +100 values


def test_next_observations_key_option(tmp_path):
    ds = load_d4rl(write_raw(tmp_path / "x.hdf5", rows(next_obs=True)), next_obs="key")
    kept = KEPT + [9]  # the last row is kept: its next observation is known
    assert len(ds) == 9
    np.testing.assert_array_equal(ds.next_observations, [[i + 100, i + 110] for i in kept])
    np.testing.assert_array_equal(ds.dones, [0, 0, 1, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(ds.episode_returns, RETURNS)


def test_shift_view_does_not_read_the_next_observations_key(tmp_path):
    # The shift view never uses the key (it is as large as the observations), so a bad one is
    # no reason to refuse the file; the key view still checks it.
    arrays = rows(next_obs=True)
    arrays["next_observations"] = arrays["next_observations"][:, :1]  # wrong width
    path = write_raw(tmp_path / "x.hdf5", arrays)
    check_standard_view(load_d4rl(path))
    with pytest.raises(UserError, match="next_observations.*same width"):
        load_d4rl(path, next_obs="key")


def test_next_obs_key_option_needs_key(tmp_path):
    with pytest.raises(UserError, match="next_observations"):
        load_d4rl(write_raw(tmp_path / "x.hdf5", rows()), next_obs="key")


def test_no_timeouts(tmp_path):
    ds = load_d4rl(write_raw(tmp_path / "x.hdf5", rows(timeouts=False)))
    assert len(ds) == 9  # only the last row dropped
    np.testing.assert_array_equal(ds.observations[:, 0], np.arange(9))
    np.testing.assert_array_equal(ds.next_observations[:, 0], np.arange(1, 10))
    np.testing.assert_array_equal(ds.dones, [0, 0, 1, 0, 0, 0, 0, 1, 0])
    # episodes end at terminals only: 0-2, 3-7, 8-9
    np.testing.assert_array_equal(ds.episode_returns, [6, 4 + 5 + 6 + 7 + 8, 19])


def test_file_ending_on_a_flag_has_no_extra_episode(tmp_path):
    arrays = rows()
    arrays["timeouts"] = arrays["timeouts"].copy()
    arrays["timeouts"][9] = 1
    ds = load_d4rl(write_raw(tmp_path / "x.hdf5", arrays))
    np.testing.assert_array_equal(ds.episode_returns, RETURNS)  # 8-9 is one episode
    assert len(ds) == 8


def test_attributes_and_metadata(tmp_path):
    path = write_raw(tmp_path / "x.hdf5", rows(), {"ref_min_score": -20.5, "ref_max_score": 3234.3})
    with h5py.File(path, "a") as f:
        f["metadata/algorithm"] = np.bytes_(b"SAC")
        f["metadata/iteration"] = np.int64(42)
        f["metadata/env_id"] = "Hopper-v5"
        f["metadata/policy/fc0/weight"] = np.zeros((256, 17), np.float32)
        f["metadata/policy/fc0/bias"] = np.array([1.0, 2.0])
    ds = load_d4rl(path)
    assert ds.ref_min_score == -20.5 and ds.ref_max_score == 3234.3
    assert ds.env_id == "Hopper-v5"
    assert ds.metadata["algorithm"] == "SAC"
    assert ds.metadata["iteration"] == 42
    assert ds.metadata["policy/fc0/weight"] == "array (256, 17) float32"
    assert ds.metadata["policy/fc0/bias"] == [1.0, 2.0]
    assert ds.source == path


def test_env_id_attribute_wins(tmp_path):
    path = write_raw(tmp_path / "x.hdf5", rows(), {"env_id": "Walker2d-v5"})
    with h5py.File(path, "a") as f:
        f["metadata/env_id"] = "Hopper-v5"
    assert load_d4rl(path).env_id == "Walker2d-v5"


def test_actions_within_rounding_are_clipped(tmp_path):
    arrays = rows()
    arrays["actions"][0, 0] = 1.00005
    ds = load_d4rl(write_raw(tmp_path / "x.hdf5", arrays))
    assert ds.actions.max() == 1.0


def test_write_d4rl_round_trip(tmp_path):
    path = str(tmp_path / "sub" / "out.hdf5")
    arrays = rows(np.float64, column=True, next_obs=True)
    arrays["infos/qpos"] = np.arange(N * 3, dtype=np.float64).reshape(N, 3)
    meta = {
        "algorithm": "SAC",
        "training_step": 100000,
        "policy_return": 1234.5,
        "env_id": "Hopper-v5",
        "policy": {"w": np.ones((100, 100))},
        "skipped": None,
    }
    assert write_d4rl(path, arrays, {"ref_min_score": 1.0, "ref_max_score": 2.0}, meta) == path
    assert os.listdir(tmp_path / "sub") == ["out.hdf5"]  # no temp file left behind
    with h5py.File(path, "r") as f:
        assert isinstance(f["infos"], h5py.Group)
        np.testing.assert_array_equal(f["infos/qpos"][()], arrays["infos/qpos"])
        for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
            np.testing.assert_array_equal(f[k][()], arrays[k])
            assert f[k].dtype == arrays[k].dtype and f[k].shape == arrays[k].shape
        assert f.attrs["ref_max_score"] == 2.0
        assert "skipped" not in f["metadata"]
    ds = load_dataset(path)
    check_standard_view(ds)
    assert ds.env_id == "Hopper-v5" and (ds.ref_min_score, ds.ref_max_score) == (1.0, 2.0)
    assert ds.metadata["algorithm"] == "SAC"
    assert ds.metadata["training_step"] == 100000
    assert ds.metadata["policy_return"] == 1234.5
    assert ds.metadata["policy/w"] == "array (100, 100) float64"


def test_write_d4rl_is_atomic(tmp_path):
    path = str(tmp_path / "out.hdf5")
    write_d4rl(path, rows(), {})
    before = open(path, "rb").read()
    bad = rows()
    bad["actions"] = bad["actions"] * 5  # rejected before anything is written
    with pytest.raises(UserError, match="outside"):
        write_d4rl(path, bad, {})
    # a failure half-way through writing leaves neither a temp file nor a changed file
    broken = dict(rows(), **{"infos/odd": np.array([{"a": 1}], dtype=object)})
    with pytest.raises(TypeError):
        write_d4rl(path, broken, {}, validate=False)
    assert os.listdir(tmp_path) == ["out.hdf5"]
    assert open(path, "rb").read() == before
