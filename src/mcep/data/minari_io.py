"""Minari datasets (0.5.x HDF5 layout): read them without the network, write them.

Layout: ``<root>/<namespace>/<name>-vN/data/{metadata.json, main_data.hdf5}`` with
``root = $MINARI_DATASETS_PATH`` (default ``~/.minari/datasets``). Each episode is a group
``episode_<i>`` holding ``observations`` (T+1 rows), ``actions``, ``rewards``,
``terminations``, ``truncations`` (T rows).

The reader uses h5py directly (no ``minari`` import, no network). Transitions: every step of
every episode, ``(obs[t], actions[t], rewards[t], obs[t+1], terminations[t])``. Unlike the
D4RL view no step is dropped: Minari stores the true next observation of a truncated step,
which is a valid non-terminal transition.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mcep.data.d4rl import (
    as_column,
    check_actions,
    check_finite,
    check_numeric,
    one_line,
    open_hdf5,
    optional_float,
    read_array,
)
from mcep.data.dataset import Dataset
from mcep.errors import UserError
from mcep.io_util import atomic_write_dir

MAIN_FILE = "main_data.hdf5"
METADATA_FILE = "metadata.json"
_EPISODE_RE = re.compile(r"episode_(\d+)")
_VERSION_RE = re.compile(r"-v(\d+)$")
# metadata.json entries that are long serialisations, not worth carrying around
_BULKY_KEYS = ("observation_space", "action_space", "env_spec", "eval_env_spec")


def datasets_root(root: str | os.PathLike | None = None) -> Path:
    """``root``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    # Absolute: minari's storage joins relative paths onto themselves.
    if root is not None:
        return Path(root).absolute()
    env = os.environ.get("MINARI_DATASETS_PATH")
    return (Path(env) if env else Path.home() / ".minari" / "datasets").absolute()


def resolve_minari(id_or_dir: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """The ``data/`` directory of a Minari dataset given by directory or by id."""
    given = Path(id_or_dir)
    if given.is_dir():
        if (given / METADATA_FILE).exists() or (given / MAIN_FILE).exists():
            return given
        if (given / "data").is_dir():
            return given / "data"
        raise UserError(
            f"{given}: not a Minari dataset directory (expected data/{METADATA_FILE} "
            f"and data/{MAIN_FILE})"
        )
    base = datasets_root(root)
    dataset_id = os.fspath(id_or_dir).strip("/")
    candidate = base / dataset_id / "data"
    if candidate.is_dir():
        return candidate
    if not _VERSION_RE.search(dataset_id):  # no -vN: take the newest local version
        parent = (base / dataset_id).parent
        name = (base / dataset_id).name
        versions = []
        if parent.is_dir():
            for child in parent.iterdir():
                m = re.fullmatch(re.escape(name) + r"-v(\d+)", child.name)
                if m and (child / "data").is_dir():
                    versions.append((int(m.group(1)), child / "data"))
        if versions:
            return max(versions)[1]
    raise UserError(
        f"Minari dataset {dataset_id!r} not found: no directory {candidate} "
        f"(searched {base}; set MINARI_DATASETS_PATH or pass a dataset directory)"
    )


def _read_metadata(data_dir: Path) -> dict[str, Any]:
    path = data_dir / METADATA_FILE
    if not path.exists():
        raise UserError(f"{path}: no such file (a Minari dataset needs it)")
    try:
        with open(path) as f:
            meta = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"{path}: not valid JSON ({one_line(err)})") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: expected a JSON object, found {type(meta).__name__}")
    return meta


def _env_id(meta: Mapping[str, Any]) -> str | None:
    for key in ("env_spec", "eval_env_spec"):
        spec = meta.get(key)
        if isinstance(spec, str):
            try:
                spec = json.loads(spec)
            except json.JSONDecodeError:
                spec = None
        if isinstance(spec, dict) and spec.get("id"):
            return str(spec["id"])
    env_id = meta.get("env_id")
    return None if env_id is None else str(env_id)


def _as_rows(where: str, key: str, arr: np.ndarray) -> np.ndarray:
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise UserError(f"{where}: {key!r} has shape {arr.shape}; expected (T, dim)")
    return arr


def load_minari(id_or_dir: str | os.PathLike, root: str | os.PathLike | None = None) -> Dataset:
    """Read a local Minari dataset (by id under the datasets root, or by directory).

    ``id_or_dir`` is an id such as ``mujoco/hopper/medium-v0`` (without ``-vN`` the newest local
    version), the dataset directory, or its ``data/`` directory. Raises :class:`UserError`.
    """
    data_dir = resolve_minari(id_or_dir, root)
    meta = _read_metadata(data_dir)
    meta_path = str(data_dir / METADATA_FILE)
    fmt = meta.get("data_format", "hdf5")
    if fmt != "hdf5":
        raise UserError(f"{meta_path}: data_format is {fmt!r}; only 'hdf5' can be read")
    h5_path = str(data_dir / MAIN_FILE)
    obs_parts, next_parts, act_parts, rew_parts, done_parts = [], [], [], [], []
    returns = []
    with open_hdf5(h5_path) as f:
        names = sorted((int(m.group(1)), k) for k in f.keys() if (m := _EPISODE_RE.fullmatch(k)))
        if not names:
            raise UserError(f"{h5_path}: no episode_<i> groups; expected at least one episode")
        for _, name in names:
            group = f[name]
            if not isinstance(group, h5py.Group):
                raise UserError(f"{h5_path}: {name!r} is not a group; expected an episode group")
            if isinstance(group.get("observations"), h5py.Group):
                raise UserError(
                    f"{h5_path}: '{name}/observations' is a group (dict or tuple space); "
                    "expected a Box observation array"
                )
            arrays = {}
            for key in ("observations", "actions", "rewards", "terminations", "truncations"):
                arrays[key] = read_array(h5_path, group, key) if key in group else None
                if arrays[key] is None:
                    raise UserError(
                        f"{h5_path}: missing key '{name}/{key}' (expected observations, "
                        "actions, rewards, terminations, truncations)"
                    )
            obs = _as_rows(h5_path, f"{name}/observations", arrays["observations"])
            act = _as_rows(h5_path, f"{name}/actions", arrays["actions"])
            if act.dtype.kind != "f":
                raise UserError(
                    f"{h5_path}: '{name}/actions' has dtype {act.dtype}; expected continuous "
                    "(float) actions"
                )
            rew = as_column(h5_path, f"{name}/rewards", arrays["rewards"])
            term = as_column(h5_path, f"{name}/terminations", arrays["terminations"])
            trunc = as_column(h5_path, f"{name}/truncations", arrays["truncations"])
            t = act.shape[0]
            if obs.shape[0] != t + 1:
                raise UserError(
                    f"{h5_path}: '{name}/observations' has {obs.shape[0]} rows but "
                    f"'{name}/actions' has {t}; expected T+1 observations for T steps"
                )
            for key, arr in (("rewards", rew), ("terminations", term), ("truncations", trunc)):
                if arr.shape[0] != t:
                    raise UserError(
                        f"{h5_path}: '{name}/{key}' has {arr.shape[0]} rows but "
                        f"'{name}/actions' has {t}; expected the same length"
                    )
            for key, arr in (("observations", obs), ("actions", act), ("rewards", rew)):
                check_finite(h5_path, f"{name}/{key}", arr)
            act = check_actions(h5_path, f"{name}/actions", act)
            if obs_parts and obs.shape[1] != obs_parts[0].shape[1]:
                raise UserError(
                    f"{h5_path}: '{name}/observations' has width {obs.shape[1]}, earlier "
                    f"episodes {obs_parts[0].shape[1]}; expected the same width"
                )
            if act_parts and act.shape[1] != act_parts[0].shape[1]:
                raise UserError(
                    f"{h5_path}: '{name}/actions' has width {act.shape[1]}, earlier "
                    f"episodes {act_parts[0].shape[1]}; expected the same width"
                )
            obs_parts.append(obs[:-1])
            next_parts.append(obs[1:])
            act_parts.append(act)
            rew_parts.append(rew)
            done_parts.append(term.astype(bool))
            returns.append(float(np.sum(rew, dtype=np.float64)))

    metadata = {k: v for k, v in meta.items() if k not in _BULKY_KEYS}
    return Dataset(
        observations=np.concatenate(obs_parts).astype(np.float32),
        actions=np.concatenate(act_parts).astype(np.float32),
        rewards=np.concatenate(rew_parts).astype(np.float32),
        next_observations=np.concatenate(next_parts).astype(np.float32),
        dones=np.concatenate(done_parts).astype(np.float32),
        episode_returns=np.asarray(returns, dtype=np.float64),
        env_id=_env_id(meta),
        ref_min_score=optional_float(meta_path, "ref_min_score", meta.get("ref_min_score")),
        ref_max_score=optional_float(meta_path, "ref_max_score", meta.get("ref_max_score")),
        source=os.fspath(id_or_dir),
        metadata=metadata,
    )


# ------------------------------------------------------------------ writer
def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (set, frozenset)):
        return value  # minari stores author sets itself
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    return value


def _check_episode(where: str, i: int, ep: Mapping[str, Any]) -> dict[str, np.ndarray]:
    out = {}
    for key in ("observations", "actions", "rewards", "terminations", "truncations"):
        if key not in ep:
            raise UserError(f"{where}: episode {i} has no {key!r}")
        arr = np.asarray(ep[key])
        check_numeric(where, f"episode {i} {key}", arr)
        out[key] = arr
    obs = _as_rows(where, f"episode {i} observations", out["observations"])
    act = _as_rows(where, f"episode {i} actions", out["actions"])
    t = act.shape[0]
    if t == 0:
        raise UserError(f"{where}: episode {i} has 0 steps; expected at least one")
    if obs.shape[0] != t + 1:
        raise UserError(
            f"{where}: episode {i} has {obs.shape[0]} observations for {t} actions; "
            "expected T+1 observations for T steps"
        )
    for key in ("rewards", "terminations", "truncations"):
        col = as_column(where, f"episode {i} {key}", out[key])
        if col.shape[0] != t:
            raise UserError(
                f"{where}: episode {i} {key!r} has {col.shape[0]} rows for {t} actions; "
                "expected the same length"
            )
        out[key] = col
    for key, arr in (("observations", obs), ("actions", act), ("rewards", out["rewards"])):
        check_finite(where, f"episode {i} {key}", arr)
    check_actions(where, f"episode {i} actions", act)
    out["observations"], out["actions"] = obs, act
    out["terminations"] = out["terminations"].astype(bool)
    out["truncations"] = out["truncations"].astype(bool)
    return out


def write_minari(
    dataset_id: str,
    episodes: Sequence[Mapping[str, Any]],
    env_id: str | None,
    root: str | os.PathLike | None = None,
    *,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    metadata: Mapping[str, Any] | None = None,
    algorithm_name: str | None = None,
    author: str | None = None,
    author_email: str | None = None,
    description: str | None = None,
    code_permalink: str | None = None,
    overwrite: bool = False,
) -> str:
    """Write a Minari dataset that ``minari.load_dataset(dataset_id)`` reads; return its dir.

    ``episodes``: dicts with ``observations`` (T+1, obs_dim), ``actions`` (T, act_dim) in
    [-1, 1], ``rewards``, ``terminations``, ``truncations`` (T,), optional ``seed`` (int).
    ``env_id`` is stored as the env spec when Gymnasium knows it (else as ``env_id`` in the
    metadata). Spaces are Box(-inf, inf) observations and Box(-1, 1) actions. ``ref_*_score``
    and ``metadata`` (JSON-able values) go into ``metadata.json``. Needs the optional ``minari``
    package. Written into a temporary sibling directory and renamed into place.
    """
    try:
        import gymnasium as gym
        import minari
        from minari.data_collector import EpisodeBuffer
        from minari.dataset.minari_dataset import parse_dataset_id
        from minari.dataset.minari_storage import MinariStorage
    except ImportError as err:
        raise UserError(
            f"writing Minari datasets needs the optional package minari ({one_line(err)}); "
            "install mcep[minari]"
        ) from None
    where = f"Minari dataset {dataset_id!r}"
    try:
        namespace, _, _ = parse_dataset_id(dataset_id)
    except (ValueError, TypeError):
        raise UserError(
            f"{where}: malformed id; expected (namespace/)name-vN, e.g. mcep/hopper/medium-v0"
        ) from None
    if not episodes:
        raise UserError(f"{where}: no episodes to write")
    checked = [_check_episode(where, i, ep) for i, ep in enumerate(episodes)]
    obs_dim = checked[0]["observations"].shape[1]
    act_dim = checked[0]["actions"].shape[1]
    for i, ep in enumerate(checked):
        if ep["observations"].shape[1] != obs_dim or ep["actions"].shape[1] != act_dim:
            raise UserError(
                f"{where}: episode {i} has obs/act widths {ep['observations'].shape[1]}/"
                f"{ep['actions'].shape[1]}; episode 0 has {obs_dim}/{act_dim}"
            )

    base = datasets_root(root)
    target = base / dataset_id
    if target.exists() and not overwrite:
        raise UserError(f"{target}: already exists; choose another id or version (or overwrite)")
    target.parent.mkdir(parents=True, exist_ok=True)
    if namespace is not None:  # minari lists namespaces by their metadata file
        parts = namespace.split("/")
        for depth in range(1, len(parts) + 1):
            ns_file = base.joinpath(*parts[:depth]) / "namespace_metadata.json"
            if not ns_file.exists():
                ns_file.write_text("{}")

    env_spec = None
    if env_id is not None:
        try:
            env_spec = gym.spec(env_id)
        except Exception:  # not registered here: keep the id as plain metadata
            env_spec = None
    obs_dtype = checked[0]["observations"].dtype
    act_dtype = checked[0]["actions"].dtype
    obs_space = gym.spaces.Box(
        -np.inf, np.inf, (obs_dim,), dtype=obs_dtype if obs_dtype.kind == "f" else np.float32
    )
    act_space = gym.spaces.Box(
        -1.0, 1.0, (act_dim,), dtype=act_dtype if act_dtype.kind == "f" else np.float32
    )

    meta: dict[str, Any] = {"dataset_id": dataset_id, "minari_version": minari.__version__}
    if metadata:
        meta.update(_jsonable(dict(metadata)))
    if env_spec is None and env_id is not None:
        meta["env_id"] = env_id
    for key, value in (
        ("algorithm_name", algorithm_name),
        ("author", {author} if author else None),
        ("author_email", {author_email} if author_email else None),
        ("description", description),
        ("code_permalink", code_permalink),
        ("ref_min_score", None if ref_min_score is None else float(ref_min_score)),
        ("ref_max_score", None if ref_max_score is None else float(ref_max_score)),
    ):
        if value is not None:
            meta[key] = value
    for key in _BULKY_KEYS + ("data_format", "jpeg_encoding"):
        meta.pop(key, None)

    def fill(tmp: Path) -> None:
        storage = MinariStorage.new(
            tmp / "data",
            observation_space=obs_space,
            action_space=act_space,
            env_spec=env_spec,
            data_format="hdf5",
            jpeg_encoding=False,
        )
        storage.update_metadata(meta)
        buffers = []
        for i, (ep, raw) in enumerate(zip(checked, episodes, strict=True)):
            seed = raw.get("seed")
            buffers.append(
                EpisodeBuffer(
                    id=i,
                    seed=None if seed is None else int(seed),
                    observations=ep["observations"],
                    actions=ep["actions"],
                    rewards=ep["rewards"],
                    terminations=ep["terminations"],
                    truncations=ep["truncations"],
                )
            )
        storage.update_episodes(buffers)

    atomic_write_dir(target, fill)
    return str(target)
