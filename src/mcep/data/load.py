"""One entry point: ``load_dataset(path_or_id)`` picks the reader."""

from __future__ import annotations

import os
from pathlib import Path

from mcep.data.d4rl import load_d4rl
from mcep.data.dataset import Dataset
from mcep.data.minari_io import MAIN_FILE, METADATA_FILE, load_minari

HDF5_SUFFIXES = (".hdf5", ".h5")


def dataset_format(path_or_id: str | os.PathLike) -> str:
    """``"d4rl"`` for a file (or a path ending in .hdf5/.h5), ``"minari"`` otherwise."""
    p = Path(path_or_id)
    if p.is_dir():
        return "minari"
    if p.is_file():
        # main_data.hdf5 of a Minari dataset: read the dataset, not a D4RL file
        if p.name == MAIN_FILE and (p.parent / METADATA_FILE).exists():
            return "minari"
        return "d4rl"
    if p.suffix.lower() in HDF5_SUFFIXES:
        return "d4rl"  # a missing file: let the D4RL reader say so
    return "minari"


def load_dataset(path_or_id: str | os.PathLike) -> Dataset:
    """Load a D4RL HDF5 file (.hdf5/.h5 path), a Minari dataset directory, or a Minari id.

    Any existing file is read as D4RL (so a non-HDF5 file is reported as such); a Minari
    ``main_data.hdf5`` path reads its dataset. Raises :class:`mcep.errors.UserError`.
    """
    p = Path(path_or_id)
    fmt = dataset_format(p)
    if fmt == "d4rl":
        return load_d4rl(path_or_id)
    if p.is_file():  # main_data.hdf5
        return load_minari(p.parent)
    return load_minari(path_or_id)
