"""Datasets: one in-memory layout, readers and writers for D4RL HDF5 files and Minari."""

from mcep.data.d4rl import load_d4rl, write_d4rl
from mcep.data.dataset import Dataset
from mcep.data.load import dataset_format, load_dataset
from mcep.data.minari_io import load_minari, write_minari

__all__ = [
    "Dataset",
    "dataset_format",
    "load_d4rl",
    "load_dataset",
    "load_minari",
    "write_d4rl",
    "write_minari",
]
