"""Atomic writes: the new content or the old one, open()'s permissions, no temporary left."""

from __future__ import annotations

import os

import pytest

from mcep.io_util import atomic_write, atomic_write_bytes, atomic_write_dir, default_file_mode


def test_file_is_replaced_whole_with_open_permissions(tmp_path):
    path = tmp_path / "sub" / "f.bin"
    atomic_write_bytes(path, lambda f: f.write(b"one"))
    atomic_write(path, lambda tmp: tmp.write_bytes(b"two"))
    assert path.read_bytes() == b"two"
    assert os.stat(path).st_mode & 0o777 == default_file_mode()
    assert os.listdir(path.parent) == ["f.bin"]


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "f.bin"
    path.write_bytes(b"old")

    def fail(f):
        f.write(b"half")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_write_bytes(path, fail)
    assert path.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["f.bin"]


def test_directory_is_swapped_in_whole(tmp_path):
    target = tmp_path / "ds"
    atomic_write_dir(target, lambda tmp: (tmp / "a").write_text("1"))
    atomic_write_dir(target, lambda tmp: (tmp / "b").write_text("2"))
    assert sorted(os.listdir(target)) == ["b"]

    def fail(tmp):
        (tmp / "c").write_text("3")
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        atomic_write_dir(target, fail)
    assert sorted(os.listdir(target)) == ["b"]
    assert os.listdir(tmp_path) == ["ds"]
