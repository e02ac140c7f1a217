"""Where episodes begin and end, in the two layouts datasets come in.

Raw rows (a D4RL file, a collector's buffer) carry flags: an episode ends at a row flagged
terminal or timeout, and a trailing unfinished run counts as one episode.

The transition view (:class:`~mcep.data.dataset.Dataset`) has lost the timeout flags and the
timed-out rows, so episodes are recovered from the transitions themselves, with the rule IQL's
official dataset code uses: a row ends its episode when it is terminal, when the next row does
not start from this row's next observation (an episode boundary, or a timed-out row the D4RL
view dropped), or when it is the last row.
"""

from __future__ import annotations

import numpy as np

CONTINUITY_TOLERANCE = 1e-6  # max |obs[i+1] - next_obs[i]| (L2) within an episode


def flagged_episode_bounds(ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, stops) of every episode of raw rows, ``rows[start:stop]`` each; ``ends[i]``
    flags the last row of an episode (terminal or timeout)."""
    n = ends.shape[0]
    last = np.flatnonzero(ends)
    if n and (last.size == 0 or last[-1] != n - 1):
        last = np.append(last, n - 1)  # trailing unfinished run
    stops = (last + 1).astype(np.int64)
    return np.concatenate([[0], stops[:-1]])[: stops.size].astype(np.int64), stops


def transition_episode_ends(
    observations: np.ndarray, next_observations: np.ndarray, dones: np.ndarray
) -> np.ndarray:
    """(N,) bool: True where a transition is the last of its episode."""
    n = observations.shape[0]
    ends = np.asarray(dones).astype(bool)
    if n > 1:
        jump = np.linalg.norm(
            observations[1:].astype(np.float64) - next_observations[:-1].astype(np.float64),
            axis=1,
        )
        ends[:-1] |= jump > CONTINUITY_TOLERANCE
    if n:
        ends[-1] = True
    return ends
