"""mcep.envs: make_env, env_family, reference scores and normalisation."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

from mcep.envs import (
    SUPPORTED_MUJOCO_IDS,
    RefScores,
    env_family,
    make_env,
    normalized_score,
    quiet_mujoco_warnings,
    reference_scores,
)
from mcep.errors import UserError


@pytest.mark.parametrize(
    "env_id, obs_dim, act_dim",
    [("Hopper-v5", 11, 3), ("InvertedPendulum-v5", 4, 1), ("Pendulum-v1", 3, 1)],
)
def test_make_env_builds_registered_ids(env_id, obs_dim, act_dim):
    env = make_env(env_id)
    try:
        obs, _ = env.reset(seed=0)
        assert obs.shape == (obs_dim,)
        assert env.action_space.shape == (act_dim,)
    finally:
        env.close()


def test_make_env_passes_kwargs():
    env = make_env("Pendulum-v1", max_episode_steps=7, g=9.0)
    try:
        assert env.spec.max_episode_steps == 7
        assert env.unwrapped.g == 9.0
    finally:
        env.close()


def test_halfcheetah_settotalmass_warning_is_silenced(capfd):
    env = make_env("HalfCheetah-v5")
    env.close()
    captured = capfd.readouterr()
    assert "settotalmass" not in captured.err + captured.out


def test_other_mujoco_warnings_still_reach_stderr(capfd):
    import mujoco

    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint/><geom size='1'/></body></worldbody></mujoco>"
    )
    data = mujoco.MjData(model)
    data.qpos[0] = float("nan")
    with quiet_mujoco_warnings():
        mujoco.mj_checkPos(model, data)
    assert mujoco.get_mju_user_warning() is None  # handler restored
    assert "QPOS" in capfd.readouterr().err.upper()


@pytest.mark.parametrize("bad", ["Foo-v5", "hopper-medium-v2", "Hopper-v2", ""])
def test_make_env_unknown_id_is_one_line_user_error(bad):
    with pytest.raises(UserError) as info:
        make_env(bad)
    msg = str(info.value)
    assert "\n" not in msg
    assert repr(bad) in msg
    for env_id in SUPPORTED_MUJOCO_IDS:
        assert env_id in msg


def test_make_env_suggests_v5_id_for_dataset_name():
    with pytest.raises(UserError, match="did you mean 'Hopper-v5'"):
        make_env("hopper-medium-v2")


@pytest.mark.parametrize(
    "name, family",
    [
        ("Hopper-v5", "hopper"),
        ("hopper-medium-v5", "hopper"),
        ("hopper-medium-v2", "hopper"),
        ("mujoco/hopper/expert-v0", "hopper"),
        ("HalfCheetah-v5", "halfcheetah"),
        ("halfcheetah-medium-replay-v2", "halfcheetah"),
        ("half_cheetah", "halfcheetah"),
        ("Walker2d-v5", "walker2d"),
        ("walker2d-medium-expert-v2", "walker2d"),
        ("Ant-v5", "ant"),
        ("ant-expert-v2", "ant"),
        ("Humanoid-v5", "humanoid"),
        ("antmaze-umaze-v2", None),
        ("HumanoidStandup-v5", None),
        ("Pendulum-v1", None),
        ("InvertedPendulum-v5", None),
        ("", None),
        (None, None),
    ],
)
def test_env_family(name, family):
    assert env_family(name) == family


def test_reference_scores_prefer_dataset_values():
    ref = reference_scores("Hopper-v5", ref_min=-5.0, ref_max=195.0)
    assert ref == RefScores(-5.0, 195.0, "dataset attributes ref_min_score/ref_max_score")
    assert normalized_score(45.0, ref) == pytest.approx(25.0)  # 100 * 50 / 200


@pytest.mark.parametrize(
    "name, lo, hi",
    [
        ("hopper-medium-v2", -20.272305, 3234.3),
        ("HalfCheetah-v5", -280.178953, 12135.0),
        ("Walker2d-v5", 1.629008, 4592.3),
        ("ant-medium-v2", -325.6, 3879.7),
    ],
)
def test_reference_scores_fall_back_to_d4rl(name, lo, hi):
    ref = reference_scores(name)
    assert (ref.min, ref.max) == (lo, hi)
    assert ref.source == f"D4RL v2 reference scores ({env_family(name)})"
    # Only one dataset value present: not enough, fall back to D4RL as well.
    assert reference_scores(name, ref_min=0.0) == ref
    assert normalized_score(lo, ref) == pytest.approx(0.0, abs=1e-12)
    assert normalized_score(hi, ref) == pytest.approx(100.0)


def test_reference_scores_none_without_reference():
    assert reference_scores("Humanoid-v5") is None
    assert reference_scores("Pendulum-v1") is None
    assert reference_scores(None) is None
    assert normalized_score(123.0, None) is None


@pytest.mark.parametrize(
    "name, ret, expected",
    [
        # 100 * (1000 + 20.272305) / (3234.3 + 20.272305) = 100 * 1020.272305 / 3254.572305
        ("hopper", 1000.0, 31.34889040358868),
        # 100 * (5000 + 280.178953) / (12135 + 280.178953) = 100 * 5280.178953 / 12415.178953
        ("halfcheetah", 5000.0, 42.530026937099436),
        # 100 * (2500 - 1.629008) / (4592.3 - 1.629008) = 100 * 2498.370992 / 4590.670992
        ("walker2d", 2500.0, 54.42278473786997),
        # 100 * 325.6 / 4205.3
        ("ant", 0.0, 7.742610515302119),
    ],
)
def test_normalized_score_hand_computed(name, ret, expected):
    ref = reference_scores(name)
    out = normalized_score(ret, ref)
    assert isinstance(out, float)
    assert out == pytest.approx(expected, rel=1e-12)


def test_normalized_score_on_arrays():
    ref = RefScores(0.0, 200.0, "test")
    out = normalized_score(np.array([[0.0, 50.0], [200.0, 300.0]]), ref)
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [[0.0, 25.0], [100.0, 150.0]])


def test_ref_scores_frozen_and_validated():
    ref = RefScores(0.0, 1.0, "x")
    with pytest.raises(dataclasses.FrozenInstanceError):
        ref.min = 2.0
    with pytest.raises(UserError, match="max > min"):
        reference_scores("Hopper-v5", ref_min=3.0, ref_max=3.0)
    with pytest.raises(UserError):
        RefScores(0.0, float("nan"), "x")


def test_registry_has_the_supported_ids():
    for env_id in SUPPORTED_MUJOCO_IDS:
        assert env_id in gym.registry
