"""Choosing the strength offline (`mcep choose`): episode starts, rank correlation, FQE values
against a hand-computed MDP, and the command on a tiny run."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from mcep.choose import FQEConfig, fit_fqe, policy_values, rank_correlation
from mcep.data.dataset import Dataset
from mcep.data.filters import episode_starts


def test_episode_starts_finds_terminals_and_time_limit_cuts():
    # Three episodes: rows 0-2 (terminal at 2), 3-4 (cut by a time limit: row 5 does not
    # continue row 4), 5-6. Choose values the policies from these rows.
    obs = np.arange(7, dtype=np.float32)[:, None]
    next_obs = obs + 1
    next_obs[4] = 99.0  # the time-limited episode's last next-observation is not row 5's
    dones = np.array([0, 0, 1, 0, 0, 0, 0], np.float32)

    def dataset(rows):
        zeros = np.zeros(len(obs[rows]), np.float32)
        return Dataset(obs[rows], obs[rows], zeros, next_obs[rows], dones[rows], np.zeros(0))

    np.testing.assert_array_equal(episode_starts(dataset(slice(None))), [0, 3, 5])
    assert episode_starts(dataset(slice(0))).size == 0


def test_rank_correlation_against_hand_values():
    assert rank_correlation([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert rank_correlation([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (1,2,3) vs (1,3,2): 1 - 6 * (0 + 1 + 1) / (3 * 8) = 0.5
    assert rank_correlation([1, 2, 3], [5, 9, 7]) == pytest.approx(0.5)
    assert rank_correlation([1, 2], [2, 1]) is None  # too few to rank
    assert rank_correlation([1, 1, 1], [1, 2, 3]) is None  # no spread


def test_fqe_recovers_the_values_of_a_hand_solved_mdp():
    """s, s' ~ U(-0.5, 0.5) independent of the action, r = -(a - s)^2 and no terminals. The
    policy pi_c(s) = s + c earns -c^2 every step, so V_pi(s) = -c^2 / (1 - discount) for
    every s: 0, -0.08 and -0.32 for c = 0, 0.2, 0.4 at discount 0.5. The data's actions are
    s + N(0, 0.3^2), so every policy's actions are covered."""
    rng = np.random.default_rng(0)
    n, discount = 20_000, 0.5
    s = rng.uniform(-0.5, 0.5, (n, 1)).astype(np.float32)
    s_next = rng.uniform(-0.5, 0.5, (n, 1)).astype(np.float32)
    a = (s + rng.normal(0, 0.3, (n, 1))).astype(np.float32)
    r = (-((a - s) ** 2)[:, 0]).astype(np.float32)
    data = (s, a, r, s_next, np.zeros(n, np.float32))
    offsets = jnp.array([[0.0], [0.2], [0.4]])

    def act(c, obs, key):
        return obs + c

    cfg = FQEConfig(steps=3000, hidden=(64, 64), lr=1e-3, tau=0.02)
    states, value, losses, trace = fit_fqe(
        act, offsets, data, cfg, discount, jax_key(0), trace_obs=s[:500]
    )
    v = policy_values(value, states, offsets, s[:2000], jax_key(1))
    np.testing.assert_allclose(v, [0.0, -0.08, -0.32], atol=0.03)
    assert np.all(np.diff(v) < 0)  # the ranking is right
    assert losses.shape == (3, 3) and trace.shape == (3, 3)
    np.testing.assert_allclose(
        trace[-1], policy_values(value, states, offsets, s[:500], jax_key(2)), rtol=1e-5, atol=1e-6
    )


def jax_key(i):
    import jax

    return jax.random.PRNGKey(i)


def test_mcep_choose_on_a_tiny_run(hopper_random, tmp_path, capsys):
    from helpers import train_config

    from mcep.cli import main
    from mcep.train import train

    cfg = train_config(
        "td3bc-mcep",
        hopper_random,
        env="Hopper-v5",
        seeds=[0, 1],
        steps=20,
        eval_every=20,
        log_every=20,
        eval_episodes=2,
        batch_size=16,
        alpha_eval=[10.0, 40.0],
        hidden=[8],
        progress=False,
        out=str(tmp_path / "run"),
    )
    out = train(cfg)
    capsys.readouterr()
    flags = [
        "--fqe.steps",
        "200",
        "--fqe.tau",
        "0.005",
        "--fqe.hidden",
        "16",
        "16",
        "--no-progress",
    ]
    assert main(["choose", str(out), *flags, "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    saved = json.loads((out / "choose.json").read_text())
    assert printed == saved
    assert (out / "choose.png").stat().st_size > 0
    trace = saved["fqe_trace"]
    assert trace["updates"] == [200] and trace["averaged_chunks"] == 1
    assert [(p["policy"], p["strength"]) for p in saved["policies"]] == [
        ("target", 2.5),
        ("evaluation", 10.0),
        ("evaluation", 40.0),
    ]
    values = [p["fqe_value"] for p in saved["policies"]]
    best = int(np.argmax(values))
    assert saved["chosen"] == {
        "policy": saved["policies"][best]["policy"],
        "strength": saved["policies"][best]["strength"],
    }
    for p in saved["policies"]:
        assert len(p["fqe_value_per_seed"]) == 2
        assert p["fqe_value"] == pytest.approx(np.mean(p["fqe_value_per_seed"]))
    for p, curve in zip(saved["policies"], trace["values"], strict=True):
        assert p["fqe_value"] == pytest.approx(curve[-1])
        assert p["online_score"] is not None and p["online_episodes"] == 2
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    online = np.mean(
        [r["normalized_score"] for r in rows if r.get("policy") == "target" and r["step"] == 20]
    )
    # The tiny random file carries no reference scores of its own: D4RL v2 hopper's.
    assert saved["online_score_kind"] == "normalized_score"
    assert saved["reference_scores"].startswith("D4RL v2")
    assert saved["policies"][0]["online_score"] == pytest.approx(online)
    assert saved["checkpoint_step"] == 20 and saved["seeds"] == [0, 1]

    # The same seed gives the same choice and values; the table names the chosen policy.
    md = tmp_path / "choice.md"
    again_flags = ["--out", str(tmp_path / "again.json"), "--markdown", str(md)]
    assert main(["choose", str(out), *flags, *again_flags]) == 0
    table = capsys.readouterr().out
    assert "Made by `mcep choose" in md.read_text() and "<- chosen" in md.read_text()
    again = json.loads((tmp_path / "again.json").read_text())
    assert [p["fqe_value"] for p in again["policies"]] == values
    assert "<- chosen" in table and "chosen offline:" in table

    assert main(["choose", str(tmp_path / "nothing")]) == 2
    assert "config.json" in capsys.readouterr().err


def test_window_drift_against_hand_values():
    from mcep.choose import window_drift

    # a line 100 -> 106 over the window: +6% of the mean 103
    assert window_drift([100.0, 102.0, 104.0, 106.0]) == pytest.approx(6.0 / 103.0)
    assert window_drift([50.0, 50.0, 50.0]) == pytest.approx(0.0)
    assert window_drift([10.0, 9.0, 8.0]) == pytest.approx(-2.0 / 9.0)
    assert window_drift([1.0, 2.0]) is None  # too short to fit a line


def test_pick_skips_unconverged_policies_and_falls_back_to_the_target():
    from mcep.choose import pick

    def pol(value, ok):
        return {"fqe_value": value, "fqe_converged": ok}

    best, why = pick([pol(240, True), pol(300, True), pol(380, False), pol(480, False)])
    assert best == 1 and "converged" in why
    best, why = pick([pol(240, False), pol(300, False)])
    assert best == 0 and "kept the target policy" in why
    assert pick([pol(240, True), pol(300, True)])[0] == 1
