"""Save and restore pytrees exactly (npz of leaves named by their tree paths), atomically."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import jax
import numpy as np

# Re-exported: the training loop, report and choose write their files with it.
from mcep.io_util import atomic_write_bytes, default_file_mode

__all__ = [
    "atomic_write_bytes",
    "checkpoint_path",
    "default_file_mode",
    "list_checkpoints",
    "load",
    "save",
]

_META = "__meta__"


def _names(tree: Any) -> list[str]:
    paths = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [jax.tree_util.keystr(p) for p, _ in paths]


def save(path: Path, tree: Any, meta: dict | None = None) -> None:
    leaves = jax.tree.leaves(tree)
    arrays = {name: np.asarray(leaf) for name, leaf in zip(_names(tree), leaves, strict=True)}
    arrays[_META] = np.frombuffer(json.dumps(meta or {}).encode(), dtype=np.uint8)
    atomic_write_bytes(Path(path), lambda f: np.savez(f, **arrays))


def load(path: Path, template: Any) -> tuple[Any, dict]:
    """Leaves of ``template``'s structure from ``path``; shapes and dtypes must match."""
    with np.load(path) as z:
        meta = json.loads(z[_META].tobytes().decode())
        treedef = jax.tree.structure(template)
        leaves = []
        for name, ref in zip(_names(template), jax.tree.leaves(template), strict=True):
            if name not in z.files:
                raise ValueError(f"{path}: checkpoint lacks {name}")
            arr = z[name]
            # ``template`` may hold arrays or jax.ShapeDtypeStructs (from jax.eval_shape).
            shape = tuple(getattr(ref, "shape", np.shape(ref)))
            dtype = np.dtype(getattr(ref, "dtype", None) or np.asarray(ref).dtype)
            if arr.shape != shape or arr.dtype != dtype:
                raise ValueError(
                    f"{path}: {name} has shape {arr.shape} {arr.dtype}, expected {shape} {dtype}"
                )
            leaves.append(arr)
    return jax.tree.unflatten(treedef, leaves), meta


_STEP = re.compile(r"step_(\d+)\.npz$")


def list_checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(step, path) of every checkpoint in ``directory``, oldest first."""
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _STEP.search(p.name))]
    return sorted(found)


def checkpoint_path(directory: Path, step: int) -> Path:
    return directory / f"step_{step:09d}.npz"
