"""Reference scores and normalised returns (D4RL convention: 0 = random, 100 = expert).

The D4RL v2 numbers belong to the old v2 environments. On Gymnasium v5 the hopper and walker2d
dynamics or rewards differ, so a v5 dataset should carry its own ``ref_min_score`` /
``ref_max_score``; :func:`reference_scores` prefers those, and every :class:`RefScores` says
in ``source`` which numbers it holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mcep.envs.mujoco import env_family
from mcep.errors import UserError

#: D4RL v2 (random, expert) returns per family. There is no Humanoid reference.
D4RL_V2_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
}

DATASET_SOURCE = "dataset attributes ref_min_score/ref_max_score"


@dataclass(frozen=True)
class RefScores:
    """The returns that normalise to 0 (``min``) and 100 (``max``), and where they came from."""

    min: float
    max: float
    source: str

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min) and math.isfinite(self.max)) or self.max <= self.min:
            raise UserError(
                f"bad reference scores from {self.source}: min={self.min!r}, max={self.max!r}"
                " (expected finite numbers with max > min)"
            )


def reference_scores(
    env_id: str | None, ref_min: float | None = None, ref_max: float | None = None
) -> RefScores | None:
    """The dataset's own reference scores when both are given, else D4RL v2 by family, else None.

    ``env_id`` may be a Gymnasium id (``"Hopper-v5"``) or a dataset name (``"hopper-medium-v2"``).
    """
    if ref_min is not None and ref_max is not None:
        return RefScores(float(ref_min), float(ref_max), DATASET_SOURCE)
    family = env_family(env_id)
    if family in D4RL_V2_REF_SCORES:
        lo, hi = D4RL_V2_REF_SCORES[family]
        return RefScores(lo, hi, f"D4RL v2 reference scores ({family})")
    return None


def normalized_score(ret, ref: RefScores | None):
    """``100 * (ret - min) / (max - min)``; a float for a scalar, an array for an array.

    Returns ``None`` when ``ref`` is ``None`` (no reference known).
    """
    if ref is None:
        return None
    out = 100.0 * (np.asarray(ret, dtype=np.float64) - ref.min) / (ref.max - ref.min)
    return float(out) if out.ndim == 0 else out
