"""The paper's toy maze (section 5.1, Figure 3) as an exact tabular MDP.

A grid of free cells and walls. The agent starts at ``S`` (lower-left); entering ``G`` (upper-left)
gives reward 10 and ends the episode; every other transition gives 0. Five actions: up, down,
left, right, stay. With probability ``slip`` (0.25) a uniformly random action (one of the five,
possibly the chosen one) replaces the chosen action; a move into a wall or off the grid leaves
the agent where it is.

The default layout is a serpentine of one-cell-wide corridors, so the way from ``S`` to ``G`` is
a 30-step detour and the low-value region is the bottom corridor around the start. Corridors keep
a clear gap between the best action and the rest in every cell; open rooms would create near-ties.

Everything here is plain numpy: the transition tensor ``P[s, a, s']``, the expected reward
``R[s, a]``, exact value iteration and exact policy evaluation, and the offline dataset
(uniformly random trajectories plus expert trajectories, from one seed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

UP, DOWN, LEFT, RIGHT, STAY = range(5)
ACTION_NAMES = ("up", "down", "left", "right", "stay")
# (row, column) offset of each action; rows grow downwards.
ACTION_DELTAS = ((-1, 0), (1, 0), (0, -1), (0, 1), (0, 0))
N_ACTIONS = 5

# '#' wall, '.' free, 'S' start, 'G' goal (terminal).
SERPENTINE_7X7 = """
G......
######.
.......
.######
.......
######.
S......
"""


@dataclass(frozen=True)
class GridMaze:
    """A tabular grid maze. States are the free cells, numbered row by row."""

    layout: tuple[str, ...]  # rows of the grid, '#' = wall
    cells: tuple[tuple[int, int], ...]  # (row, col) of each state
    start: int  # state index of S
    goal: int  # state index of G (terminal)
    slip: float  # probability that a uniformly random action replaces the chosen one
    goal_reward: float
    P: np.ndarray  # (S, A, S) transition probabilities; the goal is absorbing
    R: np.ndarray  # (S, A) expected reward of taking a in s (goal_reward * P[s, a, goal])
    next_cell: np.ndarray  # (S, A) state reached if action a is *executed* in s

    @property
    def n_states(self) -> int:
        return len(self.cells)

    @property
    def n_actions(self) -> int:
        return N_ACTIONS

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.layout), len(self.layout[0])

    @property
    def terminal(self) -> np.ndarray:
        """(S,) bool: states whose value is 0 because the episode has ended (the goal)."""
        t = np.zeros(self.n_states, dtype=bool)
        t[self.goal] = True
        return t

    def reachable(self) -> np.ndarray:
        """(S,) bool: states reachable from the start under some policy."""
        seen = np.zeros(self.n_states, dtype=bool)
        seen[self.start] = True
        frontier = [self.start]
        while frontier:
            s = frontier.pop()
            if s == self.goal:
                continue
            for s2 in np.flatnonzero(self.P[s].sum(axis=0) > 0):
                if not seen[s2]:
                    seen[s2] = True
                    frontier.append(int(s2))
        return seen

    def step(self, s: int, a: int, rng: np.random.Generator) -> tuple[int, float, bool]:
        """Sample one transition: (next state, reward, episode ended)."""
        if rng.random() < self.slip:
            a = int(rng.integers(N_ACTIONS))
        s2 = int(self.next_cell[s, a])
        done = s2 == self.goal
        return s2, (self.goal_reward if done else 0.0), done


def make_maze(
    layout: str = SERPENTINE_7X7, slip: float = 0.25, goal_reward: float = 10.0
) -> GridMaze:
    """Build the exact MDP of a layout string (rows of '#', '.', 'S', 'G')."""
    rows = tuple(line for line in layout.strip("\n").splitlines() if line.strip())
    if len({len(r) for r in rows}) != 1:
        raise ValueError("maze layout rows must all have the same length")
    if not 0.0 <= slip <= 1.0:
        raise ValueError(f"slip must be in [0, 1], got {slip}")
    cells: list[tuple[int, int]] = []
    start = goal = -1
    for i, row in enumerate(rows):
        for j, ch in enumerate(row):
            if ch == "#":
                continue
            if ch not in ".SG":
                raise ValueError(f"unknown maze character {ch!r} at row {i}, column {j}")
            if ch == "S":
                start = len(cells)
            elif ch == "G":
                goal = len(cells)
            cells.append((i, j))
    if start < 0 or goal < 0:
        raise ValueError("maze layout needs one 'S' and one 'G'")
    index = {c: k for k, c in enumerate(cells)}
    n = len(cells)
    next_cell = np.empty((n, N_ACTIONS), dtype=np.int64)
    for k, (i, j) in enumerate(cells):
        for a, (di, dj) in enumerate(ACTION_DELTAS):
            next_cell[k, a] = index.get((i + di, j + dj), k)
    P = np.zeros((n, N_ACTIONS, n))
    for k in range(n):
        if k == goal:
            P[k, :, k] = 1.0
            continue
        for a in range(N_ACTIONS):
            P[k, a, next_cell[k, a]] += 1.0 - slip
            for a_exec in range(N_ACTIONS):
                P[k, a, next_cell[k, a_exec]] += slip / N_ACTIONS
    R = goal_reward * P[:, :, goal]
    R[goal] = 0.0
    return GridMaze(rows, tuple(cells), start, goal, slip, goal_reward, P, R, next_cell)


def value_iteration(
    P: np.ndarray,
    R: np.ndarray,
    gamma: float,
    terminal: np.ndarray | None = None,
    tol: float = 1e-12,
    max_iter: int = 100_000,
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal values of a finite MDP: returns (V*, Q*), V* of shape (S,), Q* of shape (S, A).

    ``P[s, a, s']`` transition probabilities, ``R[s, a]`` expected immediate reward; states in
    ``terminal`` have value 0 (the episode has ended). Iterates the Bellman optimality operator
    until the sup-norm change is below ``tol``.
    """
    S = P.shape[0]
    keep = np.ones(S) if terminal is None else (~np.asarray(terminal, dtype=bool)).astype(float)
    V = np.zeros(S)
    for _ in range(max_iter):
        Q = R + gamma * P @ (V * keep)
        V_new = Q.max(axis=1) * keep
        if np.max(np.abs(V_new - V)) < tol:
            V = V_new
            break
        V = V_new
    else:
        raise RuntimeError(f"value iteration did not converge in {max_iter} iterations")
    Q = R + gamma * P @ (V * keep)
    return V, Q


def policy_value(
    P: np.ndarray,
    R: np.ndarray,
    gamma: float,
    pi: np.ndarray,
    terminal: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact (V^pi, Q^pi) of a stochastic policy ``pi[s, a]`` by one linear solve."""
    S = P.shape[0]
    keep = np.ones(S) if terminal is None else (~np.asarray(terminal, dtype=bool)).astype(float)
    P_pi = np.einsum("sa,sat->st", pi, P) * keep[None, :]
    r_pi = np.einsum("sa,sa->s", pi, R)
    V = np.linalg.solve(np.eye(S) - gamma * P_pi, r_pi) * keep
    Q = R + gamma * P @ (V * keep)
    return V, Q


def optimal_action_mask(Q_star: np.ndarray, atol: float = 1e-6) -> np.ndarray:
    """(S, A) bool: actions within ``atol`` of max_a Q*(s, a) (ties are all optimal)."""
    return Q_star >= Q_star.max(axis=1, keepdims=True) - atol


@dataclass(frozen=True)
class TabularDataset:
    """Transitions of an offline dataset; one row per step."""

    states: np.ndarray  # (N,) int
    actions: np.ndarray  # (N,) int: the action the agent *chose* (the slip is part of P)
    rewards: np.ndarray  # (N,) float
    next_states: np.ndarray  # (N,) int
    terminals: np.ndarray  # (N,) bool: the episode ended by reaching the goal
    episode: np.ndarray  # (N,) int: episode index
    expert: np.ndarray  # (N,) bool: the step belongs to an expert episode

    def __len__(self) -> int:
        return len(self.states)

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self) else 0


def collect_dataset(
    maze: GridMaze,
    expert_policy: np.ndarray,
    n_random: int = 99,
    n_expert: int = 1,
    horizon: int = 100,
    seed: int = 0,
) -> TabularDataset:
    """``n_random`` episodes of a uniformly random agent, then ``n_expert`` of ``expert_policy``.

    ``expert_policy[s]`` is the expert's (deterministic) action. Every episode starts at the
    start state and lasts until the goal is reached or ``horizon`` steps have passed.
    """
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {k: [] for k in ("s", "a", "r", "s2", "d", "ep", "x")}
    for ep in range(n_random + n_expert):
        is_expert = ep >= n_random
        s = maze.start
        for _ in range(horizon):
            a = int(expert_policy[s]) if is_expert else int(rng.integers(N_ACTIONS))
            s2, r, done = maze.step(s, a, rng)
            for k, v in zip(cols, (s, a, r, s2, done, ep, is_expert), strict=True):
                cols[k].append(v)
            s = s2
            if done:
                break
    return TabularDataset(
        states=np.asarray(cols["s"], dtype=np.int64),
        actions=np.asarray(cols["a"], dtype=np.int64),
        rewards=np.asarray(cols["r"], dtype=float),
        next_states=np.asarray(cols["s2"], dtype=np.int64),
        terminals=np.asarray(cols["d"], dtype=bool),
        episode=np.asarray(cols["ep"], dtype=np.int64),
        expert=np.asarray(cols["x"], dtype=bool),
    )
