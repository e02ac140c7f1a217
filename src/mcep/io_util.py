"""Files and directories written whole or not at all: filled under a temporary name beside the
target, then renamed onto it, so a reader (or a resumed run after a kill) sees the old version
or the new one, never half of one.

This module imports nothing of the project, so every layer, ``mcep.data`` included, may use it.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def _umask() -> int:
    umask = os.umask(0)  # the only way to read it is to set it
    os.umask(umask)
    return umask


def default_file_mode() -> int:
    """0o666 less the umask: what a plain open() would give (mkstemp gives 0o600)."""
    return 0o666 & ~_umask()


def atomic_write(path: str | os.PathLike, fill: Callable[[Path], None]) -> None:
    """Let ``fill(tmp)`` write the file at ``tmp``, a fresh path beside ``path``, then move it
    onto ``path`` (flushed to disk first, with open()'s permissions). On any error the temporary
    file is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        fill(tmp)
        # The rename must not reach the disk before the data does.
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, write: Callable[[BinaryIO], None]) -> None:
    """:func:`atomic_write` for writers of an open binary file: ``write(fileobj)``."""

    def fill(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            write(f)

    atomic_write(path, fill)


def atomic_write_dir(path: str | os.PathLike, fill: Callable[[Path], None]) -> None:
    """Let ``fill(tmp)`` populate the empty directory ``tmp`` beside ``path``, then swap it in
    for ``path`` (an existing ``path`` is moved aside first and deleted after). On any error the
    temporary directory is deleted and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    try:
        fill(tmp)
        os.chmod(tmp, 0o777 & ~_umask())  # what mkdir would give; mkdtemp gives 0o700
        if path.exists():
            # Two renames, since a directory cannot be renamed onto a non-empty one.
            trash = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.old."))
            os.replace(path, trash / "old")
            os.replace(tmp, path)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
