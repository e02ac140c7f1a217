"""How many cores this process's XLA uses on CPU: ``limit_cores(n)`` before JAX is imported.

XLA sizes its CPU thread pool from the cores the process may run on (``sched_getaffinity``),
so the process is pinned to ``n`` cores. Which ones: Ray gives a task a CPU *count*, not core
ids, so each process takes the first ``n`` cores that no other process on this host holds,
held by an exclusive ``flock`` on ``$TMPDIR/mcep-cores/core<i>.lock`` for the life of the
process (the kernel releases it when the process ends, however it ends). Two one-core sweep
tasks, or two ``mcep bench --threads 1``, thus land on different cores. With one core, Eigen's
own threading inside XLA is switched off as well (``--xla_cpu_multi_thread_eigen=false``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

_held: list[int] = []  # open lock files: closing one would free its core


def one_thread_flags(flags: str = "") -> str:
    """``XLA_FLAGS`` for a one-core process (the flags already set kept)."""
    extra = "--xla_cpu_multi_thread_eigen=false"
    return flags if extra in flags else f"{flags} {extra}".strip()


def _take_free_cores(candidates: list[int], n: int) -> list[int]:
    import fcntl

    lock_dir = Path(tempfile.gettempdir()) / "mcep-cores"
    lock_dir.mkdir(exist_ok=True)
    taken = []
    for core in candidates:
        if len(taken) == n:
            break
        fd = os.open(lock_dir / f"core{core}.lock", os.O_CREAT | os.O_RDWR, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        _held.append(fd)
        taken.append(core)
    return taken


def limit_cores(n: int) -> list[int]:
    """Pin this process to ``n`` free cores (fewer if fewer are free) and return them.

    Call it before JAX is imported: XLA reads the affinity once, when it starts its thread
    pool. With no free core left (more processes than cores) the process is not pinned and
    returns []; with n = 1 its XLA still runs one thread.
    """
    if n <= 0:
        raise ValueError(f"limit_cores: n must be positive, got {n}")
    if n == 1:
        os.environ["XLA_FLAGS"] = one_thread_flags(os.environ.get("XLA_FLAGS", ""))
    allowed = sorted(os.sched_getaffinity(0))
    if n >= len(allowed):
        return allowed
    cores = _take_free_cores(allowed, n)
    if cores:
        os.sched_setaffinity(0, cores)
    return cores
