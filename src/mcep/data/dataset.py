"""The one in-memory dataset layout every algorithm trains on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Dataset:
    """Transitions (s, a, r, s', done) in the D4RL ``qlearning_dataset`` view.

    All arrays have the same leading length N (the number of transitions). ``dones`` is 1.0
    only for true terminations (never for time-limit truncations). ``episode_returns`` holds
    the undiscounted return of every episode of the source data (an episode ends at a terminal
    or timeout flag; a trailing unfinished run counts as one episode).
    """

    observations: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim) float32
    rewards: np.ndarray  # (N,) float32
    next_observations: np.ndarray  # (N, obs_dim) float32
    dones: np.ndarray  # (N,) float32, 1.0 = terminal
    episode_returns: np.ndarray  # (num_episodes,) float64
    env_id: str | None = None  # Gymnasium id, e.g. "Hopper-v5", when the source says so
    ref_min_score: float | None = None  # from the file's attributes, when present
    ref_max_score: float | None = None
    source: str = ""  # path or id it was read from
    metadata: dict = field(default_factory=dict)  # anything else the source carries

    def __len__(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])

    @property
    def num_episodes(self) -> int:
        return int(self.episode_returns.shape[0])
