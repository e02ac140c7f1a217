"""Dataset filters: subsets of a :class:`Dataset`, returned as new Datasets.

The transition view carries no episode ids, so episodes are recovered from the transitions
themselves, with the rule IQL's official dataset code uses: a row ends its episode when it is
terminal, when the next row does not start from this row's next observation (an episode
boundary, or a timed-out row the D4RL view dropped), or when it is the last row.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mcep.data.dataset import Dataset
from mcep.errors import UserError

CONTINUITY_TOLERANCE = 1e-6  # max |obs[i+1] - next_obs[i]| (L2) within an episode


def episode_ends(dataset: Dataset) -> np.ndarray:
    """(N,) bool: True where a row is the last transition of its episode."""
    n = len(dataset)
    ends = dataset.dones.astype(bool)
    if n > 1:
        jump = np.linalg.norm(
            dataset.observations[1:].astype(np.float64)
            - dataset.next_observations[:-1].astype(np.float64),
            axis=1,
        )
        ends[:-1] |= jump > CONTINUITY_TOLERANCE
    if n:
        ends[-1] = True
    return ends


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
