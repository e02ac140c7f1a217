"""``mcep maze``: the paper's toy maze (section 5.1, Figure 3), exactly and in seconds.

On the serpentine maze of :mod:`mcep.envs.maze`, an offline dataset of 99 uniformly random
trajectories and 1 expert trajectory is collected from a seed. A tabular KL-constrained
actor-critic is trained on it:

* policy evaluation (paper eq. 2): fitted Q evaluation of the current policy on the dataset's
  transitions, with the expectation over pi at s', iterated to its fixed point (solved exactly,
  one linear system per iteration);
* policy improvement (paper eq. 9): per state, ``min_pi E_{a~pi}[-Q(s,a)] + w KL(pi_beta || pi)``
  with ``w = 1``, solved exactly (see :func:`kl_policy_improvement`); pi_beta is the dataset's
  empirical action distribution, smoothed with a small count prior.

From the final critic Q (the constrained policy's own Q) two more policies are read off: the
greedy policy ``argmax_a Q(s, a)`` and the MCEP, the same improvement step with a milder weight
(``w = 0.1``). All policies are then scored exactly against the true MDP.

Unvisited state-action pairs have no data: their Q stays 0 (the initial value, which is also the
lowest possible return since rewards are >= 0), and pi_beta gives them only prior mass.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from mcep.envs.maze import (
    ACTION_NAMES,
    GridMaze,
    TabularDataset,
    collect_dataset,
    make_maze,
    optimal_action_mask,
    policy_value,
    value_iteration,
)
from mcep.errors import UserError

OPTIMAL_ATOL = 1e-6  # an action is optimal if Q*(s, a) >= max_a Q*(s, a) - OPTIMAL_ATOL
POLICIES = ("constrained", "greedy", "mcep")


@dataclass
class Config:
    """Reproduce Figure 3 of the MCEP paper on a tabular toy maze."""

    out: Path = Path("runs/maze")
    """Folder for maze.json and the PNG panels (created if missing)."""
    seed: int = 0
    """Seed of the offline dataset (random and expert trajectories)."""
    gamma: float = 0.99
    """Discount factor."""
    w_constrained: float = 1.0
    """KL weight of the constrained actor used in training (paper: 1)."""
    w_mcep: float = 0.1
    """Milder KL weight of the evaluation policy (MCEP) extracted from the same critic."""
    prior: float = 0.1
    """Count prior added to every (state, action) when estimating pi_beta from the data."""
    n_random: int = 99
    """Trajectories of a uniformly random agent in the dataset."""
    n_expert: int = 1
    """Trajectories of an optimal (expert) agent in the dataset."""
    horizon: int = 100
    """Maximum length of a dataset trajectory."""
    plots: bool = True
    """Write the PNG panels (maze, optimal, constrained, greedy, mcep, figure3)."""


# --------------------------------------------------------------------------------------------
# Tabular actor-critic pieces
# --------------------------------------------------------------------------------------------


def behavior_policy(data: TabularDataset, n_states: int, n_actions: int, prior: float):
    """Empirical pi_beta(a|s) with ``prior`` pseudo-counts per action; also returns the counts.

    A state that never occurs in the data gets the uniform distribution.
    """
    counts = np.zeros((n_states, n_actions))
    np.add.at(counts, (data.states, data.actions), 1.0)
    smoothed = counts + prior
    total = smoothed.sum(axis=1, keepdims=True)
    uniform = np.full_like(smoothed, 1.0 / n_actions)
    b = np.divide(smoothed, total, out=uniform, where=total > 0)
    return b, counts


def kl_policy_improvement(Q: np.ndarray, b: np.ndarray, w: float, iters: int = 200) -> np.ndarray:
    """Exact ``argmin_pi E_{a~pi}[-Q(s,a)] + w KL(b(.|s) || pi(.|s))`` for every state.

    ``KL(b || pi) = const - sum_a b(a) log pi(a)``, so the objective is convex in pi. With a
    multiplier c for ``sum_a pi(a) = 1`` the stationarity condition ``-Q(a) - w b(a)/pi(a) + c = 0``
    gives ``pi(a) = w b(a) / (c - Q(a))`` with ``c > max_a Q(a)``. The sum
    ``f(c) = sum_a w b(a) / (c - Q(a))`` falls monotonically from +inf to 0 on that range, so c
    is the unique root of ``f(c) = 1``; it lies in ``[max Q + w b(a*), max Q + w]`` (a* = argmax Q),
    and bisection finds it to machine precision. Requires ``b > 0`` and ``w > 0``.
    """
    Q = np.atleast_2d(np.asarray(Q, dtype=float))
    b = np.atleast_2d(np.asarray(b, dtype=float))
    if w <= 0:
        raise ValueError(f"KL weight must be > 0, got {w}")
    if np.any(b <= 0):
        raise ValueError("pi_beta must be > 0 for every action (smooth it with a prior)")
    gap = Q.max(axis=1, keepdims=True) - Q  # >= 0
    lo = w * np.take_along_axis(b, Q.argmax(axis=1)[:, None], axis=1)  # d = c - max Q
    hi = np.full_like(lo, w)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        too_big = (w * b / (mid + gap)).sum(axis=1, keepdims=True) > 1.0
        lo = np.where(too_big, mid, lo)
        hi = np.where(too_big, hi, mid)
    pi = w * b / (0.5 * (lo + hi) + gap)
    return pi / pi.sum(axis=1, keepdims=True)


@dataclass(frozen=True)
class EmpiricalModel:
    """What the dataset says about each (s, a): visit counts, mean reward, continuation P."""

    counts: np.ndarray  # (S, A)
    reward: np.ndarray  # (S, A): mean observed reward (0 where unvisited)
    cont: np.ndarray  # (S, A, S): fraction of visits that went on (not terminal) to s'

    @property
    def visited(self) -> np.ndarray:
        return self.counts > 0


def empirical_model(data: TabularDataset, n_states: int, n_actions: int) -> EmpiricalModel:
    counts = np.zeros((n_states, n_actions))
    np.add.at(counts, (data.states, data.actions), 1.0)
    reward = np.zeros((n_states, n_actions))
    np.add.at(reward, (data.states, data.actions), data.rewards)
    cont = np.zeros((n_states, n_actions, n_states))
    np.add.at(cont, (data.states, data.actions, data.next_states), (~data.terminals).astype(float))
    n = np.maximum(counts, 1.0)
    return EmpiricalModel(counts, reward / n, cont / n[..., None])


def evaluate_on_data(model: EmpiricalModel, pi: np.ndarray, gamma: float) -> np.ndarray:
    """Fixed point of fitted Q evaluation (paper eq. 2) of ``pi`` on the dataset.

    In a table, minimising ``E_D[(Q(s,a) - r - gamma E_{a'~pi(s')} Q(s',a'))^2]`` to convergence
    (with the target network synced) sets each visited Q(s, a) to the mean of its targets:
    ``Q = r_hat + gamma P_hat pi Q``. That linear system is solved directly. Unvisited pairs keep
    Q = 0 (their P_hat and r_hat rows are 0).
    """
    S, A = model.counts.shape
    M = np.einsum("sat,tb->satb", model.cont, pi).reshape(S * A, S * A)
    q = np.linalg.solve(np.eye(S * A) - gamma * M, model.reward.reshape(-1))
    return q.reshape(S, A)


@dataclass(frozen=True)
class ActorCritic:
    pi: np.ndarray  # (S, A) final constrained policy
    Q: np.ndarray  # (S, A) its critic (evaluation of pi on the data)
    iterations: int
    last_change: float  # max |pi_k - pi_{k-1}| at the end


def constrained_actor_critic(
    model: EmpiricalModel,
    b: np.ndarray,
    gamma: float,
    w: float,
    tol: float = 1e-10,
    max_iter: int = 1000,
) -> ActorCritic:
    """Alternate exact policy evaluation on the data and exact KL-constrained improvement.

    Starts from pi = pi_beta and stops when the policy changes by less than ``tol``.
    """
    pi = b.copy()
    Q = evaluate_on_data(model, pi, gamma)
    change = np.inf
    for it in range(1, max_iter + 1):
        new = kl_policy_improvement(Q, b, w)
        change = float(np.max(np.abs(new - pi)))
        pi = new
        Q = evaluate_on_data(model, pi, gamma)
        if change < tol:
            return ActorCritic(pi, Q, it, change)
    raise RuntimeError(f"actor-critic did not converge in {max_iter} iterations (change {change})")


# --------------------------------------------------------------------------------------------
# The experiment
# --------------------------------------------------------------------------------------------


@dataclass
class MazeResult:
    maze: GridMaze
    config: Config
    data: TabularDataset
    V_star: np.ndarray
    Q_star: np.ndarray
    optimal: np.ndarray  # (S, A) bool
    pi_beta: np.ndarray
    counts: np.ndarray
    ac: ActorCritic
    V_constrained: np.ndarray  # E_{a~pi} Q(s, a), the learned state value
    pi_mcep: np.ndarray
    actions: dict[str, np.ndarray]  # policy name -> (S,) action shown as arrow
    evaluated: np.ndarray  # (S,) bool: reachable and not terminal
    low_value: np.ndarray  # (S,) bool: evaluated and V* below the median of evaluated V*
    summary: dict


def _validate(cfg: Config) -> None:
    if not 0.0 < cfg.gamma < 1.0:
        raise UserError(f"--gamma must be in (0, 1), got {cfg.gamma}")
    for name in ("w_constrained", "w_mcep", "prior"):
        if getattr(cfg, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be > 0, got {getattr(cfg, name)}")
    if cfg.n_random < 0 or cfg.n_expert < 0 or cfg.n_random + cfg.n_expert == 0:
        raise UserError("--n-random and --n-expert must be >= 0 and not both 0")
    if cfg.horizon < 1:
        raise UserError(f"--horizon must be >= 1, got {cfg.horizon}")


def run_maze(cfg: Config, maze: GridMaze | None = None) -> MazeResult:
    """Run the whole experiment (no files written)."""
    _validate(cfg)
    maze = make_maze() if maze is None else maze
    S, A = maze.n_states, maze.n_actions
    V_star, Q_star = value_iteration(maze.P, maze.R, cfg.gamma, maze.terminal)
    optimal = optimal_action_mask(Q_star, OPTIMAL_ATOL)
    expert = Q_star.argmax(axis=1)
    data = collect_dataset(maze, expert, cfg.n_random, cfg.n_expert, cfg.horizon, cfg.seed)

    b, counts = behavior_policy(data, S, A, cfg.prior)
    model = empirical_model(data, S, A)
    ac = constrained_actor_critic(model, b, cfg.gamma, cfg.w_constrained)
    V_c = (ac.pi * ac.Q).sum(axis=1)
    pi_mcep = kl_policy_improvement(ac.Q, b, cfg.w_mcep)
    greedy = ac.Q.argmax(axis=1)
    actions = {
        "optimal": expert,
        "constrained": ac.pi.argmax(axis=1),
        "greedy": greedy,
        "mcep": pi_mcep.argmax(axis=1),
    }

    evaluated = maze.reachable() & ~maze.terminal
    low_value = evaluated & (V_star < np.median(V_star[evaluated]))
    high_value = evaluated & ~low_value
    states = np.arange(S)
    is_opt = {k: optimal[states, actions[k]] for k in POLICIES}
    one_hot = np.eye(A)
    policies = {"constrained": ac.pi, "greedy": one_hot[greedy], "mcep": pi_mcep}

    def start_value(pi: np.ndarray) -> float:
        return float(policy_value(maze.P, maze.R, cfg.gamma, pi, maze.terminal)[0][maze.start])

    rel_err = np.abs(V_c - V_star) / np.where(V_star > 0, V_star, 1.0)
    wrong = {k: np.flatnonzero(evaluated & ~is_opt[k]) for k in POLICIES}
    summary = {
        "optimal_action_fraction": {k: float(is_opt[k][evaluated].mean()) for k in POLICIES},
        "optimal_action_prob": {
            k: float((policies[k] * optimal).sum(axis=1)[evaluated].mean()) for k in POLICIES
        },
        "optimal_action_prob_low_value": {
            k: float((policies[k] * optimal).sum(axis=1)[low_value].mean()) for k in POLICIES
        },
        "start_return": {
            "optimal": float(V_star[maze.start]),
            **{k: start_value(policies[k]) for k in POLICIES},
        },
        "start_return_mode": {k: start_value(one_hot[actions[k]]) for k in ("constrained", "mcep")},
        "value_error": float(rel_err[evaluated].mean()),
        "value_error_low_value": float(rel_err[low_value].mean()),
        "value_error_high_value": float(rel_err[high_value].mean()),
        "wrong_states": {k: [int(s) for s in wrong[k]] for k in POLICIES},
        "wrong_in_low_value_region": {k: int(low_value[wrong[k]].sum()) for k in POLICIES},
        "n_evaluated_states": int(evaluated.sum()),
        "n_low_value_states": int(low_value.sum()),
    }
    return MazeResult(
        maze, cfg, data, V_star, Q_star, optimal, b, counts, ac, V_c, pi_mcep, actions,
        evaluated, low_value, summary,
    )  # fmt: skip


def _command(cfg: Config) -> str:
    """The ``mcep maze`` command line that reproduces this run."""
    words = ["mcep", "maze", "--out", str(cfg.out), "--seed", str(cfg.seed)]
    default = Config()
    for f in fields(Config):
        value = getattr(cfg, f.name)
        if f.name in ("out", "seed") or value == getattr(default, f.name):
            continue
        flag = "--" + f.name.replace("_", "-")
        words += (
            [flag if value else "--no-" + flag[2:]]
            if isinstance(value, bool)
            else [flag, str(value)]
        )
    return " ".join(words)


def result_json(res: MazeResult, runtime_s: float | None = None) -> dict:
    """Everything maze.json holds."""
    m, cfg = res.maze, res.config
    r = lambda x: round(float(x), 6)
    per_state = []
    for s, cell in enumerate(m.cells):
        per_state.append(
            {
                "state": s,
                "cell": list(cell),
                "terminal": bool(m.terminal[s]),
                "evaluated": bool(res.evaluated[s]),
                "low_value": bool(res.low_value[s]),
                "visits": int(res.counts[s].sum()),
                "V_star": r(res.V_star[s]),
                "V_constrained": r(res.V_constrained[s]),
                "Q": [r(x) for x in res.ac.Q[s]],
                "Q_star": [r(x) for x in res.Q_star[s]],
                "pi_beta": [r(x) for x in res.pi_beta[s]],
                "pi_constrained": [r(x) for x in res.ac.pi[s]],
                "pi_mcep": [r(x) for x in res.pi_mcep[s]],
                "optimal_actions": [ACTION_NAMES[a] for a in np.flatnonzero(res.optimal[s])],
                "actions": {k: ACTION_NAMES[int(v[s])] for k, v in res.actions.items()},
            }
        )
    d = res.data
    out = {
        "command": _command(cfg),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(cfg).items()},
        "maze": {
            "layout": list(m.layout),
            "start": list(m.cells[m.start]),
            "goal": list(m.cells[m.goal]),
            "slip": m.slip,
            "goal_reward": m.goal_reward,
            "action_names": list(ACTION_NAMES),
            "optimal_tolerance": OPTIMAL_ATOL,
            "low_value_region": "evaluated states with V* below the median V* of evaluated states",
        },
        "dataset": {
            "episodes": d.n_episodes,
            "random_episodes": cfg.n_random,
            "expert_episodes": cfg.n_expert,
            "transitions": len(d),
            "expert_transitions": int(d.expert.sum()),
            "goal_reached_random": int(d.terminals[~d.expert].sum()),
            "goal_reached_expert": int(d.terminals[d.expert].sum()),
            "visited_state_actions": int((res.counts > 0).sum()),
        },
        "actor_critic": {"iterations": res.ac.iterations, "last_policy_change": res.ac.last_change},
        **res.summary,
        "per_state": per_state,
    }
    if runtime_s is not None:
        out["runtime_s"] = round(runtime_s, 3)
    return out


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

WALL = "#1b2a4a"
START = "#f2d43d"
GOAL = "#3aa655"


def _draw_panel(ax, res: MazeResult, values, actions, title, vmax, probs=None):
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Rectangle

    m = res.maze
    H, W = m.shape
    cmap = ListedColormap(plt.get_cmap("YlGn")(np.linspace(0.0, 0.7, 256)))
    grid = np.full((H, W), np.nan)
    if values is not None:
        for s, (i, j) in enumerate(m.cells):
            grid[i, j] = values[s]
    cmap = cmap.with_extremes(bad="white")
    im = ax.imshow(grid, cmap=cmap, vmin=0.0, vmax=vmax, origin="upper")
    for i, row in enumerate(m.layout):
        for j, ch in enumerate(row):
            if ch == "#":
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, color=WALL))
    si, sj = m.cells[m.start]
    gi, gj = m.cells[m.goal]
    ax.add_patch(Rectangle((gj - 0.5, gi - 0.5), 1, 1, color=GOAL))
    if values is None:
        ax.add_patch(Rectangle((sj - 0.5, si - 0.5), 1, 1, color=START))
    else:
        ax.add_patch(Rectangle((sj - 0.45, si - 0.45), 0.9, 0.9, fill=False, ec=START, lw=2.5))
    ax.text(sj, si - 0.3, "S", ha="center", va="center", fontsize=8, weight="bold")
    ax.text(gj, gi, "G", ha="center", va="center", fontsize=10, weight="bold", color="white")
    if actions is not None:
        for s, (i, j) in enumerate(m.cells):
            if not res.evaluated[s]:
                continue
            a = int(actions[s])
            color = "black" if res.optimal[s, a] else "#d62728"
            if a == 4:
                ax.plot(j, i, "o", color=color, ms=6)
            else:
                di, dj = ((-1, 0), (1, 0), (0, -1), (0, 1))[a]
                ax.annotate(
                    "",
                    xy=(j + 0.32 * dj, i + 0.32 * di),
                    xytext=(j - 0.32 * dj, i - 0.32 * di),
                    arrowprops={"arrowstyle": "-|>", "color": color, "lw": 1.8},
                )
    if values is not None:
        for s, (i, j) in enumerate(m.cells):
            if s != m.goal:
                ax.text(j, i + 0.36, f"{values[s]:.1f}", ha="center", va="center", fontsize=6)
    if probs is not None and actions is not None:
        # a stochastic policy: the probability of the action drawn, top right of the cell
        for s, (i, j) in enumerate(m.cells):
            if res.evaluated[s]:
                p = probs[s, int(actions[s])]
                ax.text(
                    j + 0.47,
                    i - 0.36,
                    f".{round(100 * p):02d}" if p < 0.995 else "1",
                    ha="right",
                    va="center",
                    fontsize=5,
                    color="#444444",
                )
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_title(title, fontsize=9)
    return im


def _panels(res: MazeResult):
    s = res.summary
    frac, ret = s["optimal_action_fraction"], s["start_return"]
    cfg = res.config

    def score(k: str) -> str:
        return f"optimal on {frac[k]:.0%}, return {ret[k]:.2f}"

    return {
        "maze": (None, None, None, "toy maze: S start, G goal (+10)"),
        "optimal": (
            res.V_star,
            res.actions["optimal"],
            None,
            f"V* and an optimal policy\nreturn {ret['optimal']:.2f}",
        ),
        "constrained": (
            res.V_constrained,
            res.actions["constrained"],
            res.ac.pi,
            f"V = E_pi Q, constrained pi (w={cfg.w_constrained:g})\n{score('constrained')}",
        ),
        "greedy": (
            res.V_constrained,
            res.actions["greedy"],
            None,
            f"same V, greedy argmax_a Q\n{score('greedy')}",
        ),
        "mcep": (
            res.V_constrained,
            res.actions["mcep"],
            res.pi_mcep,
            f"same V, MCEP pi_e (w={cfg.w_mcep:g})\n{score('mcep')}",
        ),
    }


def write_figures(res: MazeResult, out: Path) -> list[Path]:
    """One PNG per panel plus the combined figure3.png; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vmax = float(res.maze.goal_reward)
    panels = _panels(res)
    paths = []
    for name, (values, actions, probs, title) in panels.items():
        fig, ax = plt.subplots(figsize=(3.6, 3.9))
        im = _draw_panel(ax, res, values, actions, title, vmax, probs)
        if values is not None:
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03)
        path = out / f"{name}.png"
        fig.savefig(path, dpi=130, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    fig, axes = plt.subplots(1, 5, figsize=(17, 4.0))
    for ax, (values, actions, probs, title) in zip(axes, panels.values(), strict=True):
        im = _draw_panel(ax, res, values, actions, title, vmax, probs)
    fig.colorbar(im, ax=list(axes), fraction=0.012, pad=0.01, label="state value")
    fig.suptitle(
        f"Toy maze (seed {res.config.seed}): black arrows/dots optimal, red not; "
        "small numbers: value (bottom), probability of the action shown (top right)",
        fontsize=10,
    )
    path = out / "figure3.png"
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    paths.append(path)
    return paths


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def _summary_table(res: MazeResult) -> str:
    s = res.summary
    frac, prob, ret = s["optimal_action_fraction"], s["optimal_action_prob"], s["start_return"]
    head = ("policy", "optimal-action share", "P(optimal action)", "start return")
    lines = [
        f"{head[0]:<12} {head[1]:>21} {head[2]:>18} {head[3]:>13}",
        f"{'optimal':<12} {1.0:>21.3f} {1.0:>18.3f} {ret['optimal']:>13.3f}",
    ]
    for k in POLICIES:
        lines.append(f"{k:<12} {frac[k]:>21.3f} {prob[k]:>18.3f} {ret[k]:>13.3f}")
    lines.append(
        f"value_error (mean |V_constrained - V*| / V*): {s['value_error']:.3f} "
        f"(low-value half {s['value_error_low_value']:.3f}, "
        f"high-value half {s['value_error_high_value']:.3f})"
    )
    lines.append(
        f"constrained wrong on {len(s['wrong_states']['constrained'])} of "
        f"{s['n_evaluated_states']} states, {s['wrong_in_low_value_region']['constrained']} of "
        f"them in the low-value half"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import tyro

    cfg = tyro.cli(Config, args=list(sys.argv[1:] if argv is None else argv), prog="mcep maze")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is an existing file, expected a folder")
    t0 = time.perf_counter()
    res = run_maze(cfg)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"--out {out}: cannot create folder ({err.strerror})") from err
    paths = write_figures(res, out) if cfg.plots else []
    runtime = time.perf_counter() - t0
    (out / "maze.json").write_text(json.dumps(result_json(res, runtime), indent=1) + "\n")
    print(_summary_table(res))
    print(f"wrote {out / 'maze.json'}" + (f" and {len(paths)} PNGs" if paths else ""))
    print(f"time {runtime:.1f} s")
    return 0
