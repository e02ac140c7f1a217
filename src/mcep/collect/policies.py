"""Behaviour-policy files and the seeded rollouts that every recipe shares.

A policy is ``<name>.npz`` (the SAC actor's arrays, float32) next to ``<name>.json`` (env id,
training step, measured returns, the SAC run config that produced it, cached reference
returns). The committed ones live in ``mcep/assets/policies/<env-slug>/``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mcep.algos.sac import NumpyPolicy
from mcep.errors import UserError
from mcep.io_util import atomic_write_bytes

ASSETS = Path(__file__).resolve().parent.parent / "assets" / "policies"
# reset seeds of deterministic evaluations and reference returns: their own stream, fixed
EVAL_SEED_BASE = 1_000_000
REF_SEED = 12345


def env_slug(env_id: str) -> str:
    """``"Hopper-v5"`` -> ``"hopper-v5"`` (the folder name of an env's policies)."""
    return env_id.lower()


def arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def save_policy(path_stem: Path, arrays: dict[str, np.ndarray], info: dict[str, Any]) -> None:
    """Write ``<stem>.npz`` and ``<stem>.json`` (the json gets the weights' sha256)."""
    path_stem.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
    info = {**info, "weights_sha256": arrays_sha256(arrays)}

    atomic_write_bytes(path_stem.with_suffix(".npz"), lambda f: np.savez(f, **arrays))
    write_json(path_stem.with_suffix(".json"), info)


def write_json(path: Path, obj: Any) -> None:
    text = json.dumps(obj, indent=1, sort_keys=True)
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def load_policy(path_stem: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    npz, js = path_stem.with_suffix(".npz"), path_stem.with_suffix(".json")
    if not npz.exists() or not js.exists():
        missing = npz if not npz.exists() else js
        raise UserError(f"policy file {missing} is missing")
    with np.load(npz) as f:
        arrays = {k: f[k] for k in f.files}
    info = json.loads(js.read_text())
    return arrays, info


def numpy_policy(arrays: dict[str, np.ndarray], info: dict[str, Any]) -> NumpyPolicy:
    return NumpyPolicy(arrays, np.asarray(info["action_low"]), np.asarray(info["action_high"]))


# ---------------------------------------------------------------- rollouts


def episode_returns(
    env_id: str,
    act: Callable[[np.ndarray], np.ndarray] | None,
    episodes: int,
    seed_base: int,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths of ``episodes`` episodes, episode i reset with ``seed_base + i``.

    ``act`` maps one observation to one action; ``None`` means uniform-random actions drawn
    from ``rng`` (default: a Generator seeded with ``seed_base``).
    """
    from mcep.envs import make_env

    env = make_env(env_id)
    low, high = env.action_space.low, env.action_space.high
    if act is None and rng is None:
        rng = np.random.default_rng(seed_base)
    rets, lens = np.zeros(episodes), np.zeros(episodes, np.int64)
    for i in range(episodes):
        obs, _ = env.reset(seed=seed_base + i)
        done, ret, n = False, 0.0, 0
        while not done:
            a = rng.uniform(low, high).astype(np.float32) if act is None else act(obs)
            obs, r, term, trunc, _ = env.step(a)
            ret, n, done = ret + float(r), n + 1, term or trunc
        rets[i], lens[i] = ret, n
    env.close()
    return rets, lens


def random_reference(env_id: str, episodes: int = 100) -> float:
    """Mean return of the uniform-random policy (``ref_min_score``), fixed seeds."""
    return float(episode_returns(env_id, None, episodes, REF_SEED)[0].mean())


def deterministic_reference(env_id: str, policy: NumpyPolicy, episodes: int = 100) -> float:
    """Mean return of a policy's deterministic action (``ref_max_score`` for the expert)."""
    return float(episode_returns(env_id, policy.act, episodes, REF_SEED)[0].mean())
