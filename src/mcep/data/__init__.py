"""Datasets: one in-memory layout, readers and writers for D4RL HDF5 files and Minari."""

from mcep.data.dataset import Dataset

__all__ = ["Dataset"]
