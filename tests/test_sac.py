"""SAC: losses by hand, learning on Pendulum, exact resume after a kill."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from mcep.algos import sac as S
from mcep.collect.sac_run import CollectConfig, list_snapshots, read_rows, train_sac

TINY = S.SACConfig(hidden=(32, 32), batch_size=32)


def _tiny_cfg(out: Path, **kw) -> CollectConfig:
    base = dict(
        env_id="Pendulum-v1",
        out=out,
        steps=900,
        start_steps=150,
        eval_every=300,
        eval_episodes=1,
        checkpoint_every=200,
        sac=TINY,
        progress=False,
    )
    return CollectConfig(**{**base, **kw})


def test_squash_log_prob_matches_change_of_variables():
    bounds = S.bounds_from_box(np.array([-2.0]), np.array([2.0]))
    mean, log_std, eps = jnp.array([[0.3]]), jnp.array([[-0.5]]), jnp.array([[0.7]])
    act, logp = S.squash(mean, log_std, eps, bounds)
    u = 0.3 + np.exp(-0.5) * 0.7
    gauss = -0.5 * 0.7**2 - 0.5 * np.log(2 * np.pi) + 0.5
    expected = gauss - np.log(1 - np.tanh(u) ** 2) - np.log(2.0)
    np.testing.assert_allclose(act[0, 0], 2 * np.tanh(u), rtol=1e-6)
    np.testing.assert_allclose(logp[0], expected, rtol=1e-5)


def test_numpy_policy_matches_jax_actor():
    sac = S.make_sac(TINY, 3, np.array([-2.0]), np.array([2.0]))
    state = S.init(sac, jax.random.PRNGKey(0))
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    pol = S.NumpyPolicy(S.actor_arrays(state.actor), np.array([-2.0]), np.array([2.0]))
    mean, log_std = sac.actor_net.apply(state.actor, obs)
    deterministic = np.tanh(mean) * np.asarray(sac.bounds.scale) + np.asarray(sac.bounds.bias)
    np.testing.assert_allclose(pol.act(obs), deterministic, atol=1e-5)
    eps = np.random.default_rng(1).normal(size=(5, 1)).astype(np.float32)
    a_j, lp_j = S.squash(mean, log_std, eps, sac.bounds)
    a_n, lp_n = pol.sample(obs, eps)
    np.testing.assert_allclose(a_n, a_j, atol=1e-5)
    np.testing.assert_allclose(lp_n, lp_j, atol=1e-4)


def test_update_is_finite_and_moves_targets_by_tau():
    sac = S.make_sac(TINY, 3, np.array([-2.0]), np.array([2.0]))
    state = S.init(sac, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = {
        "observations": rng.normal(size=(32, 3)).astype(np.float32),
        "actions": rng.uniform(-2, 2, size=(32, 1)).astype(np.float32),
        "rewards": rng.normal(size=32).astype(np.float32),
        "next_observations": rng.normal(size=(32, 3)).astype(np.float32),
        "terminals": np.zeros(32, np.float32),
    }
    old_target = jax.tree_util.tree_map(np.asarray, state.target_critic)
    new, info = S.update(sac, state, batch)
    assert all(np.isfinite(float(v)) for v in info.values())
    expect = jax.tree_util.tree_map(
        lambda t, c: (1 - TINY.tau) * t + TINY.tau * np.asarray(c), old_target, new.critic
    )
    for a, b in zip(jax.tree.leaves(expect), jax.tree.leaves(new.target_critic), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert int(new.step) == 1


@pytest.mark.slow
def test_sac_learns_pendulum(tmp_path):
    # Uniform-random actions score about -1200 on Pendulum-v1. SAC's deterministic policy
    # passes -400 within 5-7k steps (evaluations at that stage swing between ~-150 and
    # ~-800 as single episodes fail to swing up), and its training returns climb too.
    cfg = CollectConfig(
        env_id="Pendulum-v1",
        out=tmp_path / "run",
        steps=7000,
        start_steps=500,
        eval_every=1000,
        eval_episodes=5,
        checkpoint_every=7000,
        sac=S.SACConfig(hidden=(128, 128)),
        progress=False,
    )
    summary = train_sac(cfg)
    snaps = list_snapshots(cfg.out)
    assert snaps[0]["eval_return_mean"] < -1000  # the untrained policy is bad
    best_late = max(s["eval_return_mean"] for s in snaps if s["training_step"] >= 5000)
    assert best_late > -400, [round(s["eval_return_mean"]) for s in snaps]
    assert summary["recent_return"] > -600, summary


def _state_bytes(run: Path) -> bytes:
    return (run / "checkpoint" / "state.msgpack").read_bytes()


@pytest.mark.slow
@pytest.mark.parametrize("buffer_size", [1_000_000, 500])  # 500: the ring wraps
def test_resume_after_stop_is_exact(tmp_path, buffer_size):
    full = train_sac(_tiny_cfg(tmp_path / "a", buffer_size=buffer_size))
    # dies mid-run with no final save, then resumes from its last checkpoint (step 600)
    train_sac(_tiny_cfg(tmp_path / "b", buffer_size=buffer_size), stop_at=700)
    resumed = train_sac(_tiny_cfg(tmp_path / "b", buffer_size=buffer_size))
    assert serialization.to_bytes(full["state"]) == serialization.to_bytes(resumed["state"])
    ra, rb = read_rows(tmp_path / "a", 900), read_rows(tmp_path / "b", 900)
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k], err_msg=k)
    for p in sorted((tmp_path / "a" / "policies").glob("*.npz")):
        assert p.read_bytes() == (tmp_path / "b" / "policies" / p.name).read_bytes()
    # growing --steps continues the same run
    longer = train_sac(_tiny_cfg(tmp_path / "a", steps=1000, buffer_size=buffer_size))
    assert longer["step"] == 1000


@pytest.mark.slow
def test_resume_after_sigkill_is_exact(tmp_path):
    args = [
        "Pendulum-v1", "--steps", "900", "--start-steps", "150", "--eval-every", "300",
        "--eval-episodes", "1", "--checkpoint-every", "200", "--sac.hidden", "32", "32",
        "--sac.batch-size", "32", "--no-progress",
    ]  # fmt: skip
    code = "import sys; from mcep.cli import main; sys.exit(main(sys.argv[1:]))"
    cmd = [sys.executable, "-c", code, "data", "collect", *args]
    ref, run = tmp_path / "ref", tmp_path / "killed"
    subprocess.run([*cmd, "--out", str(ref)], check=True, capture_output=True)
    proc = subprocess.Popen([*cmd, "--out", str(run)], stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        meta = run / "checkpoint" / "meta.json"
        if meta.exists() and json.loads(meta.read_text())["step"] >= 400:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (run / "policies" / "step_000000900.npz").exists(), "killed too late"
    subprocess.run([*cmd, "--out", str(run)], check=True, capture_output=True)
    assert _state_bytes(ref) == _state_bytes(run)
    for p in sorted((ref / "policies").glob("*.npz")):
        assert p.read_bytes() == (run / "policies" / p.name).read_bytes()
    assert read_rows(ref, 900)["actions"].tobytes() == read_rows(run, 900)["actions"].tobytes()


@pytest.mark.slow
# Killed and resumed only in the ring case: its resume restores the wrapped buffer too, and
# test_resume_after_stop_is_exact / test_resume_after_sigkill_is_exact cover a plain buffer.
@pytest.mark.parametrize(
    "case, interrupted", [("hopper", False), ("hopper-ring", False), ("hopper-ring", True)]
)
def test_collection_equals_recorded(tmp_path, case, interrupted):
    # the online loop leaves the very bytes that the loop before the collection-speed work
    # left (tests/golden/sac_record.py): final state, replay rows, policy snapshots,
    # checkpoint and progress rows, also when killed mid-run and resumed
    from golden import own_recording
    from golden.sac_record import FIXTURE, machine, run_case

    # this CPU kind's own digests where recorded (tests/golden/cpu/<kind>/), else the first
    own = own_recording("sac_collect.json")
    recorded = json.loads((own[1] if own else FIXTURE).read_text())
    here = machine() | ({"cpu_kind": own[0]} if own else {})
    if recorded["versions"] != here:
        pytest.skip(f"digests recorded with {recorded['versions']}, here {here}")
    digest = run_case(case, tmp_path / case, interrupted=interrupted)
    expected = recorded["cases"][case]
    assert sorted(digest) == sorted(expected)
    assert [k for k in expected if digest[k] != expected[k]] == []
