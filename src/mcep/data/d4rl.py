"""D4RL HDF5 files: read them into a :class:`Dataset`, write them atomically.

Transition view (d4rl ``qlearning_dataset``, with one deliberate difference):

* transition ``i`` is ``(observations[i], actions[i], rewards[i], observations[i+1],
  terminals[i])``;
* rows flagged ``timeouts[i]`` are dropped (their next observation belongs to the next episode),
  **except** a row flagged both terminal and timeout (Gymnasium produces these): that is a true
  termination, kept with ``done = 1`` (d4rl would drop it);
* the last row is dropped (it has no ``observations[i+1]``), even when the file has a
  ``next_observations`` key (which this view neither uses nor reads).

``next_obs="key"`` instead takes ``next_observations[i]`` from the file (it must exist); the same
rows are dropped except the last one, which is then kept (unless it is a plain timeout). Without
a ``timeouts`` key no row is dropped but the last, and episodes end only at terminals.

Episodes end at a terminal or timeout flag; a trailing unfinished run counts as one episode.
``episode_returns`` are undiscounted sums over the raw rows (dropped rows included).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np

from mcep.data.dataset import Dataset
from mcep.data.episodes import flagged_episode_bounds
from mcep.errors import UserError
from mcep.io_util import atomic_write

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")
ACTION_TOLERANCE = 1e-4
# metadata arrays bigger than this are summarised ("array (256, 17) float32"), not loaded
MAX_METADATA_ARRAY = 64


def one_line(text: object) -> str:
    """Collapse whitespace so that a message stays on one line."""
    return " ".join(str(text).split())


# ------------------------------------------------------------------ checks shared with Minari
def check_finite(where: str, key: str, arr: np.ndarray) -> None:
    """Raise UserError naming ``where`` and ``key`` if ``arr`` holds NaN or inf."""
    if arr.dtype.kind not in "fc" or arr.size == 0:
        return
    rows = arr.reshape(arr.shape[0] if arr.ndim else 1, -1)
    bad = ~np.isfinite(rows)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        value = rows[row][bad[row]][0]
        raise UserError(
            f"{where}: {key!r} has {int(bad.sum())} non-finite value(s) (first at row {row}: "
            f"{float(value)}); expected finite numbers"
        )


def check_actions(where: str, key: str, actions: np.ndarray) -> np.ndarray:
    """Actions must lie in [-1, 1] up to rounding; return them clipped to exactly [-1, 1]."""
    if actions.size:
        lo, hi = float(actions.min()), float(actions.max())
        if lo < -1.0 - ACTION_TOLERANCE or hi > 1.0 + ACTION_TOLERANCE:
            off = np.abs(actions) > 1.0 + ACTION_TOLERANCE
            row = int(np.flatnonzero(off.reshape(actions.shape[0], -1).any(axis=1))[0])
            raise UserError(
                f"{where}: {key!r} has values outside [-1, 1] (min {lo:.6g}, max {hi:.6g}, "
                f"first at row {row}); expected actions scaled to [-1, 1] "
                f"(tolerance {ACTION_TOLERANCE:g})"
            )
    return np.clip(actions, -1.0, 1.0)


def check_numeric(where: str, key: str, arr: np.ndarray) -> None:
    if arr.dtype.kind not in "biuf":
        raise UserError(f"{where}: {key!r} has dtype {arr.dtype}; expected numbers")


def as_column(where: str, key: str, arr: np.ndarray) -> np.ndarray:
    """(N,) or (N, 1) -> (N,)."""
    if arr.ndim == 2 and arr.shape[1] == 1:
        arr = arr[:, 0]
    if arr.ndim != 1:
        raise UserError(f"{where}: {key!r} has shape {arr.shape}; expected (N,) or (N, 1)")
    return arr


def as_matrix(where: str, key: str, arr: np.ndarray) -> np.ndarray:
    """(N, d) stays; anything else is an error."""
    if arr.ndim != 2:
        raise UserError(f"{where}: {key!r} has shape {arr.shape}; expected (N, dim)")
    return arr


def episode_returns_from_flags(rewards: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Undiscounted return of each episode; ``ends[i]`` marks the last row of an episode."""
    starts, stops = flagged_episode_bounds(ends)
    csum = np.concatenate([[0.0], np.cumsum(rewards.astype(np.float64))])
    return csum[stops] - csum[starts]


# ------------------------------------------------------------------ HDF5 plumbing
def open_hdf5(path: str) -> h5py.File:
    """Open ``path`` read-only, turning every failure into a one-line UserError."""
    if not os.path.exists(path):
        raise UserError(f"{path}: no such file")
    if os.path.isdir(path):
        raise UserError(f"{path}: is a directory; expected an HDF5 file")
    try:
        is_h5 = h5py.is_hdf5(path)
    except OSError as err:
        raise UserError(f"{path}: cannot read file ({one_line(err)})") from None
    if not is_h5:
        raise UserError(f"{path}: not an HDF5 file (no HDF5 signature)")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise UserError(
            f"{path}: cannot open HDF5 file, truncated or corrupt ({one_line(err)})"
        ) from None


def read_array(where: str, group: h5py.Group, key: str) -> np.ndarray:
    node = group.get(key)
    if not isinstance(node, h5py.Dataset):
        kind = "missing" if node is None else "not an array"
        raise UserError(f"{where}: key {key!r} is {kind}; expected an array dataset")
    try:
        arr = np.asarray(node[()])
    except (OSError, ValueError, TypeError) as err:
        raise UserError(
            f"{where}: cannot read {key!r}, file truncated or corrupt ({one_line(err)})"
        ) from None
    check_numeric(where, key, arr)
    return arr


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.ndim == 0:
            return _decode(value[()])
        if value.size > MAX_METADATA_ARRAY:
            return f"array {tuple(value.shape)} {value.dtype}"
        return [_decode(v) for v in value.tolist()]
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_metadata_group(where: str, group: h5py.Group, prefix: str = "") -> dict[str, Any]:
    """Flatten ``metadata/*`` into ``{"a/b": value}``; large arrays become shape strings."""
    out: dict[str, Any] = {}
    for name, node in group.items():
        key = f"{prefix}{name}"
        if isinstance(node, h5py.Group):
            out.update(read_metadata_group(where, node, prefix=f"{key}/"))
        elif isinstance(node, h5py.Dataset):
            if node.size > MAX_METADATA_ARRAY:
                out[key] = f"array {tuple(node.shape)} {node.dtype}"
                continue
            try:
                out[key] = _decode(node[()])
            except (OSError, ValueError, TypeError) as err:
                raise UserError(f"{where}: cannot read metadata/{key} ({one_line(err)})") from None
    return out


# ------------------------------------------------------------------ reader
def load_d4rl(path: str | os.PathLike, next_obs: Literal["shift", "key"] = "shift") -> Dataset:
    """Read a D4RL HDF5 file into the ``qlearning_dataset`` transition view.

    ``next_obs="shift"`` (default, what d4rl does): next observation = ``observations[i+1]``.
    ``next_obs="key"``: use the file's ``next_observations[i]`` and keep the last row too.
    Raises :class:`UserError` (naming the file and the problem) on bad input.
    """
    path = os.fspath(path)
    if next_obs not in ("shift", "key"):
        raise ValueError(f"next_obs must be 'shift' or 'key', not {next_obs!r}")
    with open_hdf5(path) as f:
        missing = [k for k in REQUIRED_KEYS if k not in f]
        if missing:
            raise UserError(
                f"{path}: missing required key(s) {', '.join(map(repr, missing))} "
                f"(expected {', '.join(REQUIRED_KEYS)})"
            )
        obs = as_matrix(path, "observations", read_array(path, f, "observations"))
        actions = read_array(path, f, "actions")
        if actions.ndim == 1:
            actions = actions[:, None]
        actions = as_matrix(path, "actions", actions)
        rewards = as_column(path, "rewards", read_array(path, f, "rewards"))
        terminals = as_column(path, "terminals", read_array(path, f, "terminals"))
        arrays = {
            "observations": obs,
            "actions": actions,
            "rewards": rewards,
            "terminals": terminals,
        }
        timeouts = None
        if "timeouts" in f:
            timeouts = as_column(path, "timeouts", read_array(path, f, "timeouts"))
            arrays["timeouts"] = timeouts
        file_next = None
        if next_obs == "key":
            if "next_observations" not in f:
                raise UserError(
                    f"{path}: missing key 'next_observations' (needed for next_obs='key')"
                )
            # (shift does not use the key, so does not read it: it is as large as obs)
            file_next = as_matrix(
                path, "next_observations", read_array(path, f, "next_observations")
            )
            if file_next.shape[1] != obs.shape[1]:
                raise UserError(
                    f"{path}: 'next_observations' has shape {file_next.shape} but "
                    f"'observations' has {obs.shape}; expected the same width"
                )
            arrays["next_observations"] = file_next
        attrs = {k: _decode(v) for k, v in f.attrs.items()}
        metadata: dict[str, Any] = {}
        meta_node = f.get("metadata")
        if isinstance(meta_node, h5py.Group):
            metadata = read_metadata_group(path, meta_node)

    n = obs.shape[0]
    for key, arr in arrays.items():
        if arr.shape[0] != n:
            raise UserError(
                f"{path}: {key!r} has {arr.shape[0]} rows but 'observations' has {n}; "
                "expected all arrays to have the same length"
            )
    if n == 0:
        raise UserError(f"{path}: 'observations' has 0 rows; expected at least one")
    for key, arr in arrays.items():
        check_finite(path, key, arr)
    actions = check_actions(path, "actions", actions)

    term = terminals.astype(bool)
    tout = timeouts.astype(bool) if timeouts is not None else np.zeros(n, dtype=bool)
    keep = term | ~tout  # terminal wins over timeout
    if next_obs == "shift":
        keep[-1] = False
        idx = np.flatnonzero(keep)
        nxt = obs[idx + 1].astype(np.float32, copy=False)
    else:
        idx = np.flatnonzero(keep)
        nxt = file_next[idx].astype(np.float32, copy=False)  # type: ignore[index]
    # Row selections are fresh arrays: convert without another copy, and let each file array
    # go once it is selected (a 2M-row Humanoid file is 2.8 GB of observations).
    arrays = file_next = None
    observations = obs[idx].astype(np.float32, copy=False)
    obs = None

    env_id = attrs.get("env_id", metadata.get("env_id"))
    extra = {k: v for k, v in attrs.items() if k not in ("ref_min_score", "ref_max_score")}
    for k, v in extra.items():
        metadata.setdefault(k, v)
    return Dataset(
        observations=observations,
        actions=actions[idx].astype(np.float32),
        rewards=rewards[idx].astype(np.float32),
        next_observations=nxt,
        dones=term[idx].astype(np.float32),
        episode_returns=episode_returns_from_flags(rewards, term | tout),
        env_id=None if env_id is None else str(env_id),
        ref_min_score=optional_float(path, "ref_min_score", attrs.get("ref_min_score")),
        ref_max_score=optional_float(path, "ref_max_score", attrs.get("ref_max_score")),
        source=path,
        metadata=metadata,
    )


def optional_float(where: str, key: str, value: Any) -> float | None:
    """``value`` (a number or its text, as files store reference scores) as a finite float;
    None stays None. Anything else is a :class:`UserError` naming ``where`` and ``key``."""
    if value is None:
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{where}: {key!r} is {value!r}; expected a number") from None
    if not np.isfinite(out):
        raise UserError(f"{where}: {key!r} is {out}; expected a finite number")
    return out


# ------------------------------------------------------------------ writer
def _write_meta(group: h5py.Group, key: str, value: Any) -> None:
    if value is None:
        return
    if isinstance(value, Mapping):
        sub = group.require_group(key)
        for k, v in value.items():
            _write_meta(sub, str(k), v)
        return
    if isinstance(value, str):
        group.create_dataset(key, data=value, dtype=h5py.string_dtype("utf-8"))
        return
    arr = np.asarray(value)
    if arr.dtype.kind == "U":
        group.create_dataset(key, data=arr.astype(object), dtype=h5py.string_dtype("utf-8"))
    else:
        group.create_dataset(key, data=arr)


def validate_d4rl_arrays(where: str, arrays: Mapping[str, np.ndarray]) -> None:
    """The checks :func:`load_d4rl` makes, on in-memory arrays (used before writing)."""
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise UserError(
            f"{where}: missing required key(s) {', '.join(map(repr, missing))} "
            f"(expected {', '.join(REQUIRED_KEYS)})"
        )
    n = np.shape(arrays["observations"])[0]
    for key in (*REQUIRED_KEYS, "timeouts", "next_observations"):
        if key not in arrays:
            continue
        arr = np.asarray(arrays[key])
        check_numeric(where, key, arr)
        if arr.ndim == 0 or arr.shape[0] != n:
            raise UserError(
                f"{where}: {key!r} has shape {arr.shape} but 'observations' has {n} rows; "
                "expected all arrays to have the same length"
            )
        check_finite(where, key, arr)
    check_actions(where, "actions", np.asarray(arrays["actions"]))


def write_d4rl(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None = None,
    metadata: Mapping[str, object] | None = None,
    *,
    validate: bool = True,
    compression: str | None = None,
) -> str:
    """Write a D4RL-style HDF5 file atomically; return its path.

    ``arrays`` keys are written as given (``"infos/qpos"`` becomes group ``infos``, array
    ``qpos``); ``attrs`` become file attributes (``None`` values skipped); ``metadata`` goes
    under ``metadata/`` (strings, numbers, arrays, nested dicts). The file is written to a
    temporary name in the same directory and renamed into place, so no half-written file is
    ever left. With ``validate`` (default) the required keys, lengths, finiteness and action
    range are checked first (:class:`UserError`).
    """
    path = os.fspath(path)
    if validate:
        validate_d4rl_arrays(path, arrays)

    def fill(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            for key, value in arrays.items():
                f.create_dataset(key, data=np.asarray(value), compression=compression)
            for key, value in (attrs or {}).items():
                if value is not None:
                    f.attrs[key] = value
            if metadata:
                meta = f.require_group("metadata")
                for key, value in metadata.items():
                    _write_meta(meta, key, value)

    atomic_write(path, fill)
    return path
