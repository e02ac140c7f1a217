"""Environments and reference scores."""

from mcep.envs.mujoco import (
    FAMILY_TO_ID,
    SUPPORTED_MUJOCO_IDS,
    action_bound,
    env_family,
    make_env,
    quiet_mujoco_warnings,
)
from mcep.envs.scores import (
    D4RL_V2_REF_SCORES,
    RefScores,
    normalized_score,
    reference_scores,
)

__all__ = [
    "D4RL_V2_REF_SCORES",
    "FAMILY_TO_ID",
    "SUPPORTED_MUJOCO_IDS",
    "RefScores",
    "action_bound",
    "env_family",
    "make_env",
    "normalized_score",
    "quiet_mujoco_warnings",
    "reference_scores",
]
