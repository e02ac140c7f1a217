"""Minari: read datasets written by the real minari package; write ones it loads."""

from __future__ import annotations

import os
import warnings

import h5py
import numpy as np
import pytest

from mcep.data import load_dataset, load_minari, write_minari
from mcep.errors import UserError

minari = pytest.importorskip("minari")
gym = pytest.importorskip("gymnasium")


class TerminateAt(gym.Wrapper):
    """Terminates the episode after ``terminate_at`` steps (None: never)."""

    def __init__(self, env):
        super().__init__(env)
        self.terminate_at = None
        self.t = 0

    def reset(self, **kw):
        self.t = 0
        return self.env.reset(**kw)

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.t += 1
        if self.terminate_at is not None and self.t >= self.terminate_at:
            term = True
        return obs, r, term, trunc, info


@pytest.fixture()
def root(tmp_path, monkeypatch):
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def collect_with_minari(dataset_id):
    """3 episodes via minari.DataCollector: terminated after 3 steps, truncated by the
    6-step time limit, unfinished after 4 steps. Returns what was seen, per episode."""
    inner = TerminateAt(gym.make("Pendulum-v1", max_episode_steps=6))
    env = minari.DataCollector(inner)
    rng = np.random.default_rng(0)
    seen = []
    for ep, (stop, steps) in enumerate([(3, 3), (None, 6), (None, 4)]):
        inner.terminate_at = stop
        obs, _ = env.reset(seed=ep)
        o, a, r, term, trunc = [obs], [], [], [], []
        for _ in range(steps):
            act = rng.uniform(-1, 1, size=(1,)).astype(np.float32)
            obs, rew, te, tr, _ = env.step(act)
            o.append(obs)
            a.append(act)
            r.append(rew)
            term.append(te)
            trunc.append(tr)
        seen.append(dict(obs=np.array(o), act=np.array(a), rew=np.array(r), term=term, trunc=trunc))
    assert seen[0]["term"][-1] and seen[1]["trunc"][-1] and not seen[2]["trunc"][-1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.create_dataset(
            dataset_id,
            algorithm_name="random",
            author="t",
            author_email="t@t",
            code_permalink="none",
            description="test",
        )
    return seen


def test_reads_dataset_written_by_minari(root):
    seen = collect_with_minari("test/pendulum/random-v0")
    ds = load_minari("test/pendulum/random-v0")
    assert len(ds) == 3 + 6 + 4
    assert ds.num_episodes == 3
    assert ds.env_id == "Pendulum-v1"
    assert ds.obs_dim == 3 and ds.act_dim == 1
    np.testing.assert_array_equal(ds.observations, np.concatenate([s["obs"][:-1] for s in seen]))
    np.testing.assert_array_equal(
        ds.next_observations, np.concatenate([s["obs"][1:] for s in seen])
    )
    np.testing.assert_array_equal(ds.actions, np.concatenate([s["act"] for s in seen]))
    np.testing.assert_allclose(ds.rewards, np.concatenate([s["rew"] for s in seen]), rtol=1e-6)
    expected_dones = np.zeros(13)
    expected_dones[2] = 1  # only the true termination; truncations are not dones
    np.testing.assert_array_equal(ds.dones, expected_dones)
    np.testing.assert_allclose(ds.episode_returns, [s["rew"].sum() for s in seen], rtol=1e-6)
    assert ds.ref_min_score is None and ds.ref_max_score is None
    assert ds.metadata["algorithm_name"] == "random"
    # the same dataset by directory, by its data/ directory, and through load_dataset
    for where in (root / "test/pendulum/random-v0", root / "test/pendulum/random-v0/data"):
        np.testing.assert_array_equal(load_minari(where).observations, ds.observations)
    np.testing.assert_array_equal(load_dataset("test/pendulum/random-v0").actions, ds.actions)
    np.testing.assert_array_equal(
        load_dataset(str(root / "test/pendulum/random-v0")).dones, ds.dones
    )
    # without -vN: the newest local version
    assert len(load_minari("test/pendulum/random")) == 13


def make_episodes(rng, lengths=(4, 2, 5), obs_dim=3, act_dim=2, last_terminal=(True, False, False)):
    eps = []
    for t, terminal in zip(lengths, last_terminal, strict=True):
        term = np.zeros(t, dtype=bool)
        trunc = np.zeros(t, dtype=bool)
        (term if terminal else trunc)[-1] = True
        eps.append(
            dict(
                observations=rng.normal(size=(t + 1, obs_dim)),
                actions=rng.uniform(-1, 1, size=(t, act_dim)).astype(np.float32),
                rewards=rng.normal(size=t),
                terminations=term,
                truncations=trunc,
            )
        )
    return eps


def test_write_minari_loads_with_minari(root):
    eps = make_episodes(np.random.default_rng(1))
    out = write_minari(
        "mcep/toy/medium-v0",
        eps,
        "Pendulum-v1",
        ref_min_score=-5.0,
        ref_max_score=7.5,
        metadata={"algorithm": "SAC", "training_step": np.int64(3000)},
    )
    assert out == str(root / "mcep/toy/medium-v0")
    assert sorted(os.listdir(root / "mcep/toy")) == ["medium-v0", "namespace_metadata.json"]
    mds = minari.load_dataset("mcep/toy/medium-v0")
    assert mds.total_episodes == 3 and mds.total_steps == 11
    for ep, src in zip(mds.iterate_episodes(), eps, strict=True):
        np.testing.assert_array_equal(ep.observations, src["observations"])
        np.testing.assert_array_equal(ep.actions, src["actions"])
        np.testing.assert_array_equal(ep.rewards, src["rewards"])
        np.testing.assert_array_equal(ep.terminations, src["terminations"])
        np.testing.assert_array_equal(ep.truncations, src["truncations"])
    assert mds.spec.env_spec is not None and mds.spec.env_spec.id == "Pendulum-v1"
    assert "mcep/toy/medium-v0" in minari.list_local_datasets()
    np.testing.assert_allclose(minari.get_normalized_score(mds, np.array([7.5])), [1.0])

    ds = load_minari("mcep/toy/medium-v0")
    assert len(ds) == 11 and ds.num_episodes == 3
    assert (ds.ref_min_score, ds.ref_max_score) == (-5.0, 7.5)
    assert ds.env_id == "Pendulum-v1"
    assert ds.metadata["algorithm"] == "SAC" and ds.metadata["training_step"] == 3000
    np.testing.assert_array_equal(ds.dones, [0, 0, 0, 1] + [0] * 7)
    np.testing.assert_allclose(ds.episode_returns, [e["rewards"].sum() for e in eps])
    np.testing.assert_allclose(ds.observations[4:6], eps[1]["observations"][:2], rtol=1e-6)
    np.testing.assert_allclose(ds.next_observations[4:6], eps[1]["observations"][1:], rtol=1e-6)

    with pytest.raises(UserError, match="already exists"):
        write_minari("mcep/toy/medium-v0", eps, None)
    write_minari("mcep/toy/medium-v0", eps[:1], None, overwrite=True)
    assert minari.load_dataset("mcep/toy/medium-v0").total_episodes == 1
    assert sorted(os.listdir(root / "mcep/toy")) == ["medium-v0", "namespace_metadata.json"]


def test_write_minari_unknown_env_and_explicit_root(tmp_path):
    eps = make_episodes(np.random.default_rng(2), lengths=(3,), last_terminal=(False,))
    out = write_minari("toy-v1", eps, "NoSuchEnv-v9", root=tmp_path)
    ds = load_minari(out)
    assert ds.env_id == "NoSuchEnv-v9" and len(ds) == 3 and ds.num_episodes == 1


def test_write_minari_rejects_bad_episodes(tmp_path):
    eps = make_episodes(np.random.default_rng(3))
    eps[1]["actions"] = eps[1]["actions"] * 3
    with pytest.raises(UserError, match="episode 1 actions"):
        write_minari("bad-v0", eps, None, root=tmp_path)
    with pytest.raises(UserError, match="malformed id"):
        write_minari("no version", make_episodes(np.random.default_rng(3)), None, root=tmp_path)
    assert os.listdir(tmp_path) == []


def test_missing_id_names_id_and_directory(root):
    with pytest.raises(UserError) as err:
        load_minari("mujoco/hopper/medium-v0")
    assert "'mujoco/hopper/medium-v0'" in str(err.value) and str(root) in str(err.value)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (
            lambda g: g["actions"].__setitem__(0, [1.5, 0.0]),
            "'episode_1/actions' has values outside",
        ),
        (lambda g: g["rewards"].__setitem__(1, np.nan), "'episode_1/rewards' has 1 non-finite"),
        (lambda g: g.__delitem__("truncations"), "missing key 'episode_1/truncations'"),
    ],
)
def test_bad_minari_data(tmp_path, mutate, match):
    out = write_minari("toy-v0", make_episodes(np.random.default_rng(4)), None, root=tmp_path)
    with h5py.File(os.path.join(out, "data", "main_data.hdf5"), "a") as f:
        mutate(f["episode_1"])
    with pytest.raises(UserError, match=match) as err:
        load_minari(out)
    assert "main_data.hdf5" in str(err.value)
