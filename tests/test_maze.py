"""The toy maze of the paper (section 5.1, Figure 3): MDP, dataset, solvers and the result."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mcep.envs.maze import (
    LEFT,
    N_ACTIONS,
    RIGHT,
    UP,
    TabularDataset,
    collect_dataset,
    make_maze,
    optimal_action_mask,
    policy_value,
    value_iteration,
)
from mcep.errors import UserError
from mcep.experiments.maze import (
    Config,
    behavior_policy,
    constrained_actor_critic,
    empirical_model,
    evaluate_on_data,
    kl_policy_improvement,
    main,
    run_maze,
)

SEEDS = range(5)


def kl_objective(pi: np.ndarray, q: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """``-E_{a~pi} q(a) + w KL(b || pi)`` along the last axis (inf where pi = 0 < b)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        kl = np.where(b > 0, b * (np.log(b) - np.log(pi)), 0.0)
    return -(pi * q).sum(axis=-1) + w * kl.sum(axis=-1)


def evaluate_on_data_iterative(model, pi: np.ndarray, gamma: float, tol: float = 1e-12):
    """evaluate_on_data's fixed point by repeated TD backups from Q = 0, to check its solve."""
    Q = np.zeros(model.counts.shape)
    for _ in range(100_000):
        V = (pi * Q).sum(axis=1)
        Q_new = model.reward + gamma * model.cont @ V
        if np.max(np.abs(Q_new - Q)) < tol:
            return Q_new
        Q = Q_new
    raise RuntimeError("TD evaluation did not converge")


# ---------------------------------------------------------------- exact solvers


def chain(p: float = 0.5):
    """3 states 0 -> 1 -> 2 (terminal). Action 0 stays; action 1 advances with probability p.
    Entering state 2 gives reward 1."""
    P = np.zeros((3, 2, 3))
    P[0, 0, 0] = P[1, 0, 1] = 1.0
    P[0, 1, 1], P[0, 1, 0] = p, 1 - p
    P[1, 1, 2], P[1, 1, 1] = p, 1 - p
    P[2, :, 2] = 1.0
    R = P[:, :, 2].copy()
    R[2] = 0.0
    return P, R, np.array([False, False, True])


def test_value_iteration_hand_solved_chain():
    # gamma g = 0.9, p = 1/2:  V(1) = p + (1-p) g V(1)          -> 10/11
    #                         V(0) = p g V(1) + (1-p) g V(0)   -> 90/121
    P, R, term = chain(0.5)
    V, Q = value_iteration(P, R, 0.9, term)
    np.testing.assert_allclose(V, [90 / 121, 10 / 11, 0.0], atol=1e-10)
    np.testing.assert_allclose(Q[1], [0.9 * 10 / 11, 10 / 11], atol=1e-10)
    np.testing.assert_allclose(Q[0], [0.9 * 90 / 121, 90 / 121], atol=1e-10)
    # exact evaluation of the optimal (always advance) policy gives the same values
    V_pi, Q_pi = policy_value(P, R, 0.9, np.tile([0.0, 1.0], (3, 1)), term)
    np.testing.assert_allclose(V_pi, V, atol=1e-10)
    np.testing.assert_allclose(Q_pi, Q, atol=1e-10)
    # always staying is worth nothing
    V_stay, _ = policy_value(P, R, 0.9, np.tile([1.0, 0.0], (3, 1)), term)
    np.testing.assert_allclose(V_stay, 0.0, atol=1e-12)


def test_maze_mdp():
    m = make_maze()
    assert m.shape == (7, 7) and m.n_actions == N_ACTIONS == 5
    assert m.cells[m.start] == (6, 0) and m.cells[m.goal] == (0, 0)
    np.testing.assert_allclose(m.P.sum(axis=2), 1.0)
    assert m.reachable().all()
    # in the middle of the bottom corridor: intended move 0.75 + 0.25/5, into a wall = stay
    s = m.cells.index((6, 3))
    assert m.P[s, RIGHT, m.cells.index((6, 4))] == pytest.approx(0.8)
    assert m.P[s, UP, s] == pytest.approx(0.8 + 0.05 * 2)  # up, down (walls) and stay stay
    assert m.R[m.cells.index((0, 1)), LEFT] == pytest.approx(10 * 0.8)
    V, Q = value_iteration(m.P, m.R, 0.99, m.terminal)
    opt = optimal_action_mask(Q)
    # the detour: the start is the lowest-value state; one clear optimal action everywhere
    live = ~m.terminal
    assert V[m.start] == V[live].min() and V[live].max() < 10
    assert (opt[live].sum(axis=1) == 1).all()
    top2 = np.sort(Q[live], axis=1)[:, -2:]
    assert (top2[:, 1] - top2[:, 0]).min() > 0.05  # no near-ties


# ---------------------------------------------------------------- dataset


def test_dataset_composition():
    m = make_maze()
    _, Q = value_iteration(m.P, m.R, 0.99, m.terminal)
    expert = Q.argmax(axis=1)
    d = collect_dataset(m, expert, n_random=99, n_expert=1, horizon=100, seed=3)
    assert d.n_episodes == 100
    ep_ids, starts = np.unique(d.episode, return_index=True)
    assert (ep_ids == np.arange(100)).all() and (d.states[starts] == m.start).all()
    lengths = np.bincount(d.episode)
    assert lengths.max() <= 100
    for e in range(100):
        rows = np.flatnonzero(d.episode == e)
        assert (np.diff(rows) == 1).all()
        assert (d.states[rows[1:]] == d.next_states[rows[:-1]]).all()
        assert not d.terminals[rows[:-1]].any()  # an episode ends at the goal or the horizon
        assert d.terminals[rows[-1]] or len(rows) == 100
        assert d.expert[rows].all() == (e == 99) and d.expert[rows].any() == (e == 99)
    # the expert acts optimally and reaches the goal; random actions are uniform
    ex = d.expert
    assert (d.actions[ex] == expert[d.states[ex]]).all() and d.terminals[ex][-1]
    share = np.bincount(d.actions[~ex], minlength=5) / (~ex).sum()
    assert np.abs(share - 0.2).max() < 0.02
    # rewards: 10 exactly on entering the goal; every transition is possible in the MDP
    np.testing.assert_array_equal(d.rewards, np.where(d.next_states == m.goal, 10.0, 0.0))
    np.testing.assert_array_equal(d.terminals, d.next_states == m.goal)
    assert (m.P[d.states, d.actions, d.next_states] > 0).all()
    # the slip shows up at about its rate: executed move != chosen move
    moved = m.next_cell[d.states, d.actions] != d.next_states
    assert 0.05 < moved.mean() < 0.25
    # a seed fixes the dataset
    d2 = collect_dataset(m, expert, seed=3)
    d3 = collect_dataset(m, expert, seed=4)
    assert all(
        np.array_equal(getattr(d, f), getattr(d2, f)) for f in TabularDataset.__dataclass_fields__
    )
    assert len(d3) != len(d) or not np.array_equal(d3.actions, d.actions)


# ---------------------------------------------------------------- KL policy improvement


def _simplex_grid(n_actions: int, k: int) -> np.ndarray:
    if n_actions == 2:
        t = (np.arange(1, k) / k)[:, None]
        return np.hstack([t, 1 - t])
    i, j = np.meshgrid(np.arange(1, k), np.arange(1, k), indexing="ij")
    keep = i + j < k
    p = np.stack([i[keep], j[keep], k - i[keep] - j[keep]], axis=1) / k
    return p


@pytest.mark.parametrize(
    "q,b,w",
    [
        ([1.0, 0.0], [0.5, 0.5], 1.0),
        ([0.3, 0.5], [0.9, 0.1], 0.2),
        ([2.0, 1.0, 1.5], [0.2, 0.5, 0.3], 1.0),
        ([5.0, 5.1, 4.0], [0.6, 0.1, 0.3], 0.1),
        ([0.0, 0.0, 0.0], [0.7, 0.2, 0.1], 2.0),
    ],
)
def test_kl_improvement_matches_brute_force(q, b, w):
    q, b = np.array(q), np.array(b)
    pi = kl_policy_improvement(q, b, w)[0]
    assert pi.sum() == pytest.approx(1.0) and (pi > 0).all()
    grid = _simplex_grid(len(q), 2000 if len(q) == 2 else 600)
    values = kl_objective(grid, q, b, w)
    best = grid[values.argmin()]
    assert kl_objective(pi, q, b, w) <= values.min() + 1e-9
    np.testing.assert_allclose(pi, best, atol=3e-3)
    # stationarity: -q - w b / pi is the same for every action
    g = -q - w * b / pi
    assert np.ptp(g) < 1e-8


def test_kl_improvement_limits_and_errors():
    q = np.array([[1.0, 0.0, 0.5]])
    b = np.array([[0.2, 0.5, 0.3]])
    np.testing.assert_allclose(kl_policy_improvement(q, b, 1e4), b, atol=1e-3)  # pure BC
    assert kl_policy_improvement(q, b, 1e-4)[0, 0] > 0.999  # almost greedy
    rows = kl_policy_improvement(np.vstack([q, q[:, ::-1]]), np.vstack([b, b[:, ::-1]]), 0.5)
    np.testing.assert_allclose(rows[1], rows[0][::-1])  # states are solved independently
    with pytest.raises(ValueError):
        kl_policy_improvement(q, np.array([[0.5, 0.5, 0.0]]), 1.0)
    with pytest.raises(ValueError):
        kl_policy_improvement(q, b, 0.0)


# ---------------------------------------------------------------- policy evaluation on data


def _chain_dataset(P, copies: int = 1) -> TabularDataset:
    """Every (s, a) of the deterministic chain once: the empirical model is the true model."""
    rows = [(s, a, int(P[s, a].argmax())) for s in range(2) for a in range(2)] * copies
    s, a, s2 = (np.array(x) for x in zip(*rows, strict=True))
    return TabularDataset(
        s, a, (s2 == 2).astype(float), s2, s2 == 2, np.arange(len(s)), np.zeros(len(s), bool)
    )


def test_evaluation_on_data_is_exact_and_matches_td_iteration():
    P, R, term = chain(1.0)
    data = _chain_dataset(P, copies=2)
    model = empirical_model(data, 3, 2)
    pi = np.array([[0.3, 0.7], [0.6, 0.4], [0.5, 0.5]])
    Q = evaluate_on_data(model, pi, 0.9)
    _, Q_true = policy_value(P, R, 0.9, pi, term)
    np.testing.assert_allclose(Q[:2], Q_true[:2], atol=1e-10)
    np.testing.assert_allclose(Q[2], 0.0)  # the terminal state has no data: Q stays 0
    np.testing.assert_allclose(evaluate_on_data_iterative(model, pi, 0.9), Q, atol=1e-9)


def test_maze_evaluation_solve_matches_iteration_and_actor_critic_fixed_point():
    m = make_maze()
    _, Qs = value_iteration(m.P, m.R, 0.99, m.terminal)
    data = collect_dataset(m, Qs.argmax(axis=1), seed=0)
    b, counts = behavior_policy(data, m.n_states, 5, prior=0.1)
    np.testing.assert_allclose(b.sum(axis=1), 1.0)
    assert (b > 0).all()
    model = empirical_model(data, m.n_states, 5)
    np.testing.assert_allclose(
        evaluate_on_data_iterative(model, b, 0.99, tol=1e-11),
        evaluate_on_data(model, b, 0.99),
        atol=1e-8,
    )
    ac = constrained_actor_critic(model, b, 0.99, 1.0)
    assert ac.last_change < 1e-10
    assert (ac.Q[counts == 0] == 0).all()
    # converged: the policy is the KL-improvement of its own critic, the critic evaluates it
    np.testing.assert_allclose(kl_policy_improvement(ac.Q, b, 1.0), ac.pi, atol=1e-8)
    np.testing.assert_allclose(evaluate_on_data(model, ac.pi, 0.99), ac.Q, atol=1e-8)


# ---------------------------------------------------------------- the result (Figure 3)


@pytest.fixture(scope="module")
def results():
    return {seed: run_maze(Config(seed=seed)).summary for seed in SEEDS}


def test_constrained_policy_is_poor_but_its_critic_knows_better(results):
    wrong_total = wrong_low = 0
    for seed, s in results.items():
        frac, ret = s["optimal_action_fraction"], s["start_return"]
        n = s["n_evaluated_states"]
        assert n == 30
        # the constrained actor's arrows are wrong on a clear share of the states ...
        assert frac["constrained"] <= 0.9 + 1e-9, seed
        # ... and it is close to the (uniform) behaviour in the low-value half
        assert s["optimal_action_prob_low_value"]["constrained"] < 0.35, seed
        assert ret["constrained"] < 0.5 * ret["greedy"], seed
        # the greedy policy of its own critic, and the MCEP, are optimal on nearly all states
        assert frac["greedy"] >= 0.95 and frac["mcep"] >= 0.95, seed
        assert ret["greedy"] >= 0.97 * ret["optimal"], seed
        assert ret["mcep"] > 2.0 * ret["constrained"], seed
        assert s["start_return_mode"]["mcep"] >= 0.97 * ret["optimal"], seed
        wrong_total += len(s["wrong_states"]["constrained"])
        wrong_low += s["wrong_in_low_value_region"]["constrained"]
        # the learned V is much closer to V* where the expert data is than near the start
        assert 0 <= s["value_error_high_value"] < s["value_error_low_value"], seed
    assert wrong_low > 0.5 * wrong_total  # most wrong arrows lie in the low-value half


def test_cli_writes_json_and_pngs(tmp_path):
    out = tmp_path / "maze"
    assert main(["--out", str(out), "--seed", "1"]) == 0
    names = {p.name for p in out.iterdir()}
    panels = {"maze", "optimal", "constrained", "greedy", "mcep", "figure3"}
    assert names == {"maze.json"} | {f"{p}.png" for p in panels}
    for p in panels:
        assert (out / f"{p}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    d = json.loads((out / "maze.json").read_text())
    assert set(d["optimal_action_fraction"]) == {"constrained", "greedy", "mcep"}
    assert set(d["start_return"]) == {"optimal", "constrained", "greedy", "mcep"}
    assert 0 <= d["value_error"] and d["runtime_s"] < 60
    assert d["dataset"]["episodes"] == 100 and d["dataset"]["expert_episodes"] == 1
    st = d["per_state"][0]
    for key in ("V_star", "V_constrained", "Q", "pi_constrained", "pi_mcep", "actions"):
        assert key in st
    assert set(st["actions"]) == {"optimal", "constrained", "greedy", "mcep"}
    assert d["config"]["seed"] == 1
    # same seed, same numbers
    assert main(["--out", str(tmp_path / "again"), "--seed", "1", "--no-plots"]) == 0
    d2 = json.loads((tmp_path / "again" / "maze.json").read_text())
    assert d2["per_state"] == d["per_state"] and d2["start_return"] == d["start_return"]


def test_cli_bad_input(tmp_path, capsys):
    from mcep import cli

    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(UserError, match="existing file"):
        main(["--out", str(f)])
    assert cli.main(["maze", "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mcep: error:") and "\n" not in err
    with pytest.raises(UserError, match="gamma"):
        main(["--out", str(tmp_path / "o"), "--gamma", "1.5"])
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "--seed" in capsys.readouterr().out
