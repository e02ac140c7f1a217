"""How many cores this process's XLA uses on CPU: ``limit_cores(n)`` before JAX is imported.

XLA sizes its CPU thread pool from the cores the process may run on (``sched_getaffinity``),
so the process is pinned to ``n`` cores. Which ones: Ray gives a task a CPU *count*, not core
ids, so each process takes the first ``n`` cores that no other process on this host holds,
held by an exclusive ``flock`` on ``$TMPDIR/mcep-cores/core<i>.lock`` for the life of the
process (the kernel releases it when the process ends, however it ends). Two one-core sweep
tasks, or two ``mcep bench --threads 1``, thus land on different cores. With one core, Eigen's
own threading inside XLA is switched off as well (``--xla_cpu_multi_thread_eigen=false``).

The size of XLA's CPU thread pool also changes its numbers: reductions are split by it, so the
same program gives different floats with 1 thread than with 2 (a training run differs from its
first update). XLA takes the size from ``PJRT_NPROC`` (else ``NPROC``, else the cores above).
mcep fixes it: importing mcep sets ``PJRT_NPROC`` to :data:`XLA_THREADS_DEFAULT` unless the
user set one of the two, so a seed gives the same result whatever the machine's core count;
``xla_threads()`` is what runs record, and ``use_xla_threads`` puts a recorded count back (a
resumed run, a dataset remade from a SAC run) before JAX starts its CPU client.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

_held: list[int] = []  # open lock files: closing one would free its core

XLA_THREADS_DEFAULT = 2  # the count of this project's 2-core machines: its goldens and datasets
XLA_THREADS_ENV = ("PJRT_NPROC", "NPROC")  # what XLA's CPU client reads, in this order
# The value mcep itself put in PJRT_NPROC, so that a child process (a subprocess, a Ray worker)
# inheriting it can tell mcep's choice from the user's.
_MARK = "MCEP_SET_PJRT_NPROC"
_user_chose: bool | None = None  # whether the user set PJRT_NPROC / NPROC


def _count(text: str | None) -> int | None:
    try:
        return int(text.strip()) if text is not None else None
    except ValueError:
        return None


def xla_threads() -> int:
    """The size of the CPU thread pool XLA starts (or started) with in this process."""
    for name in XLA_THREADS_ENV:
        n = _count(os.environ.get(name))
        if n is not None:
            return max(n, 0)
    return len(os.sched_getaffinity(0))


# Widest first: the vector ISA that XLA's code generator (and numpy's and MuJoCo's kernels)
# may target on x86. Their floats follow it: the same run on an AVX-512 machine and on an
# AVX2-only one agrees to rounding, not bit for bit (a golden row, a dataset remade by SAC).
_X86_ISAS = ("avx512f", "avx2", "avx", "sse4_2")


def cpu_kind() -> str:
    """The kind of CPU a run's numbers belong to besides XLA's thread count: the machine and its
    widest vector ISA ("x86_64-avx512f", "x86_64-avx2", "aarch64"). Same seed, same kind,
    same thread count: the same numbers; another kind agrees to rounding only."""
    import platform

    machine = platform.machine() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), [])
    except OSError:
        flags = []
    isa = next((i for i in _X86_ISAS if i in flags), None)
    return f"{machine}-{isa}" if isa else machine


def blas_kind() -> str | None:
    """The BLAS kernels NumPy's matrix products run on ("openblas-Haswell", "openblas-SkylakeX"),
    or None where NumPy's bundled OpenBLAS cannot say. They decide NumPy's rounding, as the ISA
    decides XLA's: one ISA can meet other kernels (an AVX-512 AMD EPYC on which OpenBLAS picks
    its Haswell ones rounds a NumPy policy's rollouts as the project's AVX2 machine does, and
    XLA's numbers as its first, AVX-512 machines do), so a kind whose numbers mix both needs
    both names."""
    import ctypes
    import glob

    import numpy

    here = os.path.dirname(numpy.__file__)
    for path in sorted(glob.glob(os.path.join(here, "..", "numpy.libs", "*openblas*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename"):
            fn = getattr(lib, name, None)
            if fn is not None:
                fn.restype = ctypes.c_char_p
                core = fn()
                return f"openblas-{core.decode()}" if core else None
    return None


def default_xla_threads() -> None:
    """Fix XLA's CPU thread pool at XLA_THREADS_DEFAULT unless the user chose one (mcep's
    import does this, before anything starts JAX's CPU client)."""
    global _user_chose
    if _user_chose is None:
        env = os.environ
        ours = _MARK in env and env.get("PJRT_NPROC") == env[_MARK]
        _user_chose = not ours and any(_count(env.get(v)) is not None for v in XLA_THREADS_ENV)
    if not _user_chose and _MARK not in os.environ:
        _set(XLA_THREADS_DEFAULT)


def _set(n: int) -> None:
    os.environ["PJRT_NPROC"] = os.environ[_MARK] = str(n)


def _cpu_client_started() -> bool:
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return bool(xla_bridge.backends_are_initialized())


def use_xla_threads(n: int | None, what: str) -> str | None:
    """Run XLA on ``n`` CPU threads, the count ``what`` (a run, a SAC run) was made with.

    Done (returns None) when ``n`` is None (not recorded), already the count, or JAX's CPU client
    has not started and the user did not choose a count. Otherwise returns a one-line warning
    saying why the numbers will differ and how to match them.
    """
    if n is None or n == xla_threads():
        return None
    if not _user_chose and not _cpu_client_started():
        _set(n)
        return None
    why = (
        "PJRT_NPROC/NPROC is set"
        if _user_chose
        else "JAX's CPU client started before it could be changed"
    )
    return (
        f"{what} ran XLA on {n} CPU threads but this process uses {xla_threads()} ({why}): "
        f"its numbers will not be reproduced bitwise; run with PJRT_NPROC={n}"
    )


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

    Call it before JAX is imported. With no free core left (more processes than cores) the
    process is not pinned and returns []. The size of XLA's thread pool is not changed (mcep
    fixes it, see :func:`xla_threads`), so a pinned task computes the same numbers as an
    unpinned run.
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
