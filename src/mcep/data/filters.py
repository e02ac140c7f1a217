"""Dataset filters: subsets of a :class:`Dataset`, returned as new Datasets.

The transition view carries no episode ids; episodes are recovered from the transitions by
:func:`mcep.data.episodes.transition_episode_ends`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mcep.data.dataset import Dataset
from mcep.data.episodes import transition_episode_ends
from mcep.errors import UserError


def episode_ends(dataset: Dataset) -> np.ndarray:
    """(N,) bool: True where a row is the last transition of its episode."""
    return transition_episode_ends(dataset.observations, dataset.next_observations, dataset.dones)


def episode_starts(dataset: Dataset) -> np.ndarray:
    """Rows that begin an episode, in order (row 0 first, none for an empty dataset)."""
    ends = episode_ends(dataset)
    if not len(ends):
        return np.zeros(0, np.int64)
    return np.concatenate([[0], 1 + np.flatnonzero(ends[:-1])]).astype(np.int64)


def episode_index(dataset: Dataset) -> np.ndarray:
    """(N,) int: the episode (0, 1, ...) each row belongs to, in row order."""
    ends = episode_ends(dataset)
    return np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64) if len(ends) else ends


def top_fraction_episodes(dataset: Dataset, fraction: float) -> Dataset:
    """The episodes with the highest returns: floor(fraction x episodes), at least one.

    Returns are undiscounted sums of the transitions' rewards (the D4RL view drops each timed-out
    episode's last row, so they can differ from ``episode_returns`` by that row's reward). Ties
    keep the earlier episode. Rows stay in their original order; ``episode_returns`` of the
    result holds the kept episodes' returns. The count follows the usual "X%-BC" recipe (top X%
    of trajectories by return).
    """
    if not 0.0 < fraction <= 1.0:
        raise UserError(f"top fraction of episodes must be in (0, 1], got {fraction}")
    if len(dataset) == 0:
        return dataset
    ids = episode_index(dataset)
    returns = np.bincount(ids, weights=dataset.rewards.astype(np.float64))
    # + 1e-9: 0.29 * 100 is 28.999... in floating point; that still counts 29 episodes.
    count = max(1, math.floor(fraction * len(returns) + 1e-9))
    best = np.argsort(-returns, kind="stable")[:count]
    keep_episode = np.zeros(len(returns), dtype=bool)
    keep_episode[best] = True
    rows = keep_episode[ids]
    return dataclasses.replace(
        dataset,
        observations=dataset.observations[rows],
        actions=dataset.actions[rows],
        rewards=dataset.rewards[rows],
        next_observations=dataset.next_observations[rows],
        dones=dataset.dones[rows],
        episode_returns=returns[keep_episode],
        metadata={
            **dataset.metadata,
            "top_fraction": fraction,
            "episodes_before_filter": int(len(returns)),
        },
    )
