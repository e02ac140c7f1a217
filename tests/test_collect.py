"""`mcep data make`: D4RL layout read back by the loader, determinism, recipes, Minari."""

from __future__ import annotations

import json

import h5py
import jax
import numpy as np
import pytest

from mcep.algos import sac as S
from mcep.collect import make_dataset
from mcep.collect.policies import load_policy, save_policy
from mcep.collect.recipes import cut_at_last_episode, parse_name
from mcep.collect.sac_run import CollectConfig, export_policies, read_rows, train_sac
from mcep.data import load_dataset
from mcep.errors import UserError

D4RL_KEYS = (
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "next_observations",
    "infos/qpos",
    "infos/qvel",
    "infos/action_log_probs",
)


def _fake_policies(root, seed=0):
    """Untrained Hopper-v5 actors as 'medium' and 'expert' (shapes of the real ones)."""
    low, high = -np.ones(3, np.float32), np.ones(3, np.float32)
    for i, role in enumerate(("medium", "expert")):
        sac = S.make_sac(S.SACConfig(hidden=(32, 32)), 11, low, high)
        state = S.init(sac, jax.random.PRNGKey(seed + i))
        info = {
            "env_id": "Hopper-v5",
            "algorithm": "SAC",
            "training_step": 1000 * (i + 1),
            "eval_return_mean": 10.0 * (i + 1),
            "policy_return": 10.0 * (i + 1),
            "action_low": low.tolist(),
            "action_high": high.tolist(),
        }
        save_policy(root / "hopper-v5" / role, S.actor_arrays(state.actor), info)
    return root


def test_parse_name():
    assert parse_name("hopper-medium-replay-v5") == ("Hopper-v5", "medium-replay")
    assert parse_name("halfcheetah-medium-expert-v5") == ("HalfCheetah-v5", "medium-expert")
    with pytest.raises(UserError, match="unknown dataset name"):
        parse_name("hopper-medium-v2")


def test_random_file_reads_back_with_exact_counts(tmp_path):
    made = make_dataset("hopper-random-v5", size=3000, seed=3)
    path = made.write_d4rl(tmp_path / "hr.hdf5")
    with h5py.File(path) as f:
        for key in D4RL_KEYS:
            assert f[key].shape[0] == 3000, key
        assert f["observations"].dtype == np.float32 and f["terminals"].dtype == bool
        assert f["infos/qpos"].shape[1] == 6 and f["infos/qvel"].shape[1] == 6
        assert f.attrs["ref_min_score"] == pytest.approx(16.34, abs=0.01)  # cached random ref
        assert f["metadata/algorithm"][()].decode() == "uniform-random"
    a = made.arrays
    ds = load_dataset(str(path))
    ends = a["terminals"] | a["timeouts"]
    # d4rl qlearning view: drop timeout rows and the last row
    dropped = (a["timeouts"] & ~a["terminals"])[:-1].sum() + 1
    assert len(ds) == 3000 - dropped
    n_eps = ends.sum() + (0 if ends[-1] else 1)
    assert ds.num_episodes == n_eps == len(made.episode_returns)
    assert ds.env_id == "Hopper-v5"
    np.testing.assert_allclose(ds.episode_returns, made.episode_returns, rtol=1e-6)
    # next_observations is the true next state, equal to the next row inside an episode
    inside = ~ends[:-1]
    np.testing.assert_array_equal(
        a["next_observations"][:-1][inside], a["observations"][1:][inside]
    )
    assert np.all(a["actions"] >= -1) and np.all(a["actions"] <= 1)
    np.testing.assert_allclose(a["infos/action_log_probs"], -3 * np.log(2.0), rtol=1e-6)


def test_same_seed_same_bytes_other_seed_differs():
    a = make_dataset("hopper-random-v5", size=1500, seed=7).arrays
    b = make_dataset("hopper-random-v5", size=1500, seed=7).arrays
    c = make_dataset("hopper-random-v5", size=1500, seed=8).arrays
    for k in a:
        assert a[k].tobytes() == b[k].tobytes(), k
    assert a["actions"].tobytes() != c["actions"].tobytes()


def test_missing_policy_says_which_file_and_how(tmp_path):
    with pytest.raises(UserError, match=r"medium\.npz is missing.*mcep data collect Hopper-v5"):
        make_dataset("hopper-medium-v5", size=10, policies=tmp_path)


def test_medium_expert_is_medium_cut_then_expert(tmp_path):
    pol = _fake_policies(tmp_path / "pol")
    kw = dict(size=1200, seed=1, policies=pol, ref_episodes=2)
    med = make_dataset("hopper-medium-v5", **kw)
    exp = make_dataset("hopper-expert-v5", **kw)
    mix = make_dataset("hopper-medium-expert-v5", **kw)
    cut = cut_at_last_episode(med.arrays)
    assert 0 < len(cut["observations"]) <= 1200
    for k in mix.arrays:
        np.testing.assert_array_equal(mix.arrays[k], np.concatenate([cut[k], exp.arrays[k]]))
    # stochastic actions with their log-densities; metadata names the generating policy
    assert np.all(np.abs(med.arrays["actions"]) <= 1)
    assert np.isfinite(med.arrays["infos/action_log_probs"]).all()
    assert med.metadata["training_step"] == 1000 and exp.metadata["training_step"] == 2000
    assert "net.Dense_0.kernel" in med.metadata["policy_weights"]
    assert med.attrs["ref_max_score"] is not None  # measured from the (fake) expert
    path = mix.write_d4rl(tmp_path / "me.hdf5")
    ds = load_dataset(str(path))
    assert ds.ref_max_score == pytest.approx(mix.attrs["ref_max_score"])
    assert list(ds.metadata["training_step"]) == [1000, 2000]


def make_dataset_dtype(key: str) -> np.dtype:
    """The dtypes every made dataset uses, whatever the recipe."""
    if key in ("terminals", "timeouts"):
        return np.dtype(bool)
    return np.dtype(np.float64 if key.startswith("infos/q") else np.float32)


@pytest.mark.slow
def test_medium_replay_remade_by_rerunning_sac(tmp_path):
    cfg = CollectConfig(
        env_id="Hopper-v5",
        out=tmp_path / "run",
        steps=600,
        start_steps=200,
        eval_every=200,
        eval_episodes=1,
        checkpoint_every=200,
        sac=S.SACConfig(hidden=(32, 32), batch_size=32),
        progress=False,
        export=tmp_path / "pol",
        expert_return=-1e9,  # any snapshot counts as medium: the first, at step 200
    )
    train_sac(cfg)
    export_policies(cfg)
    _, info = load_policy(tmp_path / "pol" / "hopper-v5" / "medium")
    assert info["training_step"] == 200 and info["run_config"]["seed"] == 0
    # The XLA thread count, which changes the numbers, is recorded with the run and its policies.
    from mcep.cores import xla_threads

    recorded = json.loads((cfg.out / "config.json").read_text())["xla_threads"]
    assert info["xla_threads"] == xla_threads() == recorded
    from_run = make_dataset("hopper-medium-replay-v5", policies=tmp_path / "pol", run=cfg.out)
    remade = make_dataset(
        "hopper-medium-replay-v5", policies=tmp_path / "pol", run=tmp_path / "fresh"
    )
    rows = read_rows(cfg.out, 200)
    rows["terminals"] = rows["terminals"].astype(bool)
    assert len(from_run) == len(remade) == 200
    for k in rows:
        assert from_run.arrays[k].tobytes() == rows[k].tobytes() == remade.arrays[k].tobytes()
        assert from_run.arrays[k].dtype == make_dataset_dtype(k), k


@pytest.mark.slow
def test_minari_export_loads_with_minari(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    made = make_dataset("hopper-random-v5", size=800, seed=0)
    made.write_minari(tmp_path / "minari")
    ds = minari.load_dataset("mcep/hopper-random-v5")
    assert ds.total_steps == 800
    assert ds.total_episodes == len(made.episode_returns)
    ep = next(iter(ds.iterate_episodes([0])))
    first = made.episodes()[0]
    np.testing.assert_array_equal(ep.observations, first["observations"])
    np.testing.assert_array_equal(ep.actions, first["actions"])
    ours = load_dataset("mcep/hopper-random-v5")
    assert ours.ref_min_score == pytest.approx(made.attrs["ref_min_score"])


@pytest.mark.parametrize("slug", ["hopper-v5", "halfcheetah-v5", "walker2d-v5", "humanoid-v5"])
def test_committed_policies_reproduce_their_recorded_returns(slug):
    """The first evaluation episode of each committed policy, as its file records it; on a CPU
    kind with returns of its own (tests/golden/cpu/<kind>/policy_returns.json, golden.kind_names:
    rollouts round otherwise there and part ways), as that file records them."""

    from golden import own_recording

    from mcep.collect.policies import ASSETS, EVAL_SEED_BASE, episode_returns, numpy_policy

    own = own_recording("policy_returns.json")
    kind_returns = json.loads(own[1].read_text())["returns"].get(slug, {}) if own else {}

    found = [r for r in ("medium", "expert") if (ASSETS / slug / f"{r}.npz").exists()]
    if not found:
        pytest.skip(f"no committed policies for {slug} yet")
    for role in found:
        arrays, info = load_policy(ASSETS / slug / role)
        assert info["env_id"].lower() == slug and info["role"] == role
        for key in ("training_step", "policy_return", "run_config", "weights_sha256"):
            assert key in info, (role, key)
        rets, _ = episode_returns(info["env_id"], numpy_policy(arrays, info).act, 1, EVAL_SEED_BASE)
        # the snapshot's first eval episode
        assert rets[0] == kind_returns.get(role, info["eval_returns"][0]), role
    if "expert" in found:
        assert info["ref_max_score"] > info["ref_min_score"]
