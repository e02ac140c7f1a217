"""Gymnasium MuJoCo v5 environments: construction and family names.

``make_env`` is a thin, checked ``gymnasium.make``: it accepts any registered Gymnasium id
(the MuJoCo v5 locomotion tasks, but also e.g. ``InvertedPendulum-v5`` or ``Pendulum-v1``),
turns an unknown id into a one-line :class:`~mcep.errors.UserError`, and silences MuJoCo 4's
harmless ``settotalmass`` deprecation warning (printed by HalfCheetah's XML).

``env_family`` maps environment ids *and* dataset names (``"hopper-medium-v2"``,
``"mujoco/hopper/medium-v0"``, ``"Hopper-v5"``) to a lower-case family such as ``"hopper"``.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import gymnasium as gym
import numpy as np

from mcep.errors import UserError

#: The MuJoCo v5 locomotion tasks this project targets.
SUPPORTED_MUJOCO_IDS: tuple[str, ...] = (
    "Hopper-v5",
    "HalfCheetah-v5",
    "Walker2d-v5",
    "Ant-v5",
    "Humanoid-v5",
)

#: family -> Gymnasium v5 id
FAMILY_TO_ID: dict[str, str] = {
    "hopper": "Hopper-v5",
    "halfcheetah": "HalfCheetah-v5",
    "walker2d": "Walker2d-v5",
    "ant": "Ant-v5",
    "humanoid": "Humanoid-v5",
}

_SILENCED_MUJOCO_WARNINGS = ("settotalmass",)


def env_family(env_id: str | None) -> str | None:
    """The locomotion family of an environment id or dataset name, else ``None``.

    ``"Hopper-v5"``, ``"hopper-medium-v2"``, ``"mujoco/hopper/expert-v0"`` -> ``"hopper"``;
    ``"HalfCheetah-v5"``, ``"halfcheetah-medium-replay-v2"``, ``"half_cheetah"`` ->
    ``"halfcheetah"``. Other tasks (``"antmaze-umaze-v2"``, ``"HumanoidStandup-v5"``,
    ``"Pendulum-v1"``) give ``None``: they are not these families.
    """
    if not env_id:
        return None
    text = str(env_id).lower().replace("half_cheetah", "halfcheetah")
    text = text.replace("half-cheetah", "halfcheetah")
    for token in re.split(r"[^a-z0-9]+", text):
        if token in FAMILY_TO_ID:
            return token
    return None


def _unknown_id_message(env_id: str, detail: str = "") -> str:
    msg = f"unknown environment id {env_id!r}"
    if detail:
        msg += f" ({detail})"
    family = env_family(env_id)
    if family is not None and FAMILY_TO_ID[family] != env_id:
        msg += f"; did you mean {FAMILY_TO_ID[family]!r}?"
    msg += (
        f"; supported MuJoCo v5 ids: {', '.join(SUPPORTED_MUJOCO_IDS)}"
        " (or any registered Gymnasium id, e.g. InvertedPendulum-v5, Pendulum-v1)"
    )
    return msg


@contextmanager
def quiet_mujoco_warnings() -> Iterator[None]:
    """Drop MuJoCo's harmless ``settotalmass`` warning; forward every other one to stderr."""
    try:
        import mujoco
    except ImportError:  # pragma: no cover - mujoco is a dependency
        yield
        return
    old = mujoco.get_mju_user_warning()

    def _handler(msg: str) -> None:
        if any(s in msg for s in _SILENCED_MUJOCO_WARNINGS):
            return
        if old is not None:
            old(msg)
        else:
            print(f"WARNING: {msg}", file=sys.stderr)

    mujoco.set_mju_user_warning(_handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(old)


def action_bound(env: gym.Env, env_id: str) -> float:
    """The bound b of an action space that is the box [-b, b] in every dimension: the range
    every mcep policy acts in (Hopper-v5 ... Walker2d-v5: 1, Humanoid-v5: 0.4). Any other
    space is a :class:`~mcep.errors.UserError` that names it and ``--max-action``."""
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise UserError(f"{env_id}: action space {space} is not a box of continuous actions")
    low = np.asarray(space.low, np.float64).reshape(-1)
    high = np.asarray(space.high, np.float64).reshape(-1)
    if not (np.all(np.isfinite(high)) and high[0] > 0 and np.all(high == high[0])
            and np.all(low == -high)):  # fmt: skip
        raise UserError(
            f"{env_id}: actions range over [{low.min():g}, {high.max():g}] but not as one box "
            "[-b, b] in every dimension; pass --max-action B to choose the policies' bound"
        )
    # The shortest decimal of the float32 bound (0.4, not 0.4000000059604645): float32 of it
    # is the environment's bound exactly.
    return float(str(np.float32(high[0])))


def make_env(env_id: str, **kwargs) -> gym.Env:
    """``gymnasium.make(env_id, **kwargs)`` with a one-line error for an unknown id.

    Accepts any id in the Gymnasium registry (and ``"module:Id"`` forms, which
    ``gymnasium.make`` imports). Raises :class:`~mcep.errors.UserError` naming the id and
    listing the supported MuJoCo v5 ids when the id is unknown or cannot be built (e.g. the
    old ``Hopper-v2``, which needs ``mujoco-py``).
    """
    if not isinstance(env_id, str) or not env_id:
        raise UserError(_unknown_id_message(str(env_id)))
    if ":" not in env_id and env_id not in gym.registry:
        raise UserError(_unknown_id_message(env_id))
    try:
        with quiet_mujoco_warnings():
            return gym.make(env_id, **kwargs)
    except gym.error.Error as err:
        raise UserError(_unknown_id_message(env_id, str(err).strip().splitlines()[0])) from err
    except ImportError as err:
        detail = f"cannot be built here: {str(err).strip().splitlines()[0]}"
        raise UserError(_unknown_id_message(env_id, detail)) from err
