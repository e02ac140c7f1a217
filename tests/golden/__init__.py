"""Recorded numbers the tests hold the code to; ``cpu/<kind>/`` holds a CPU kind's own."""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).parent


def kind_names() -> list[str]:
    """The names this machine's own recordings may go under (``cpu/<name>/``), most specific
    first: XLA's ISA with NumPy's BLAS kernels ("x86_64-avx512f+openblas-Haswell"; a kind whose
    numbers mix both needs both, mcep.cores.blas_kind), then the ISA alone ("x86_64-avx2")."""
    from mcep.cores import blas_kind, cpu_kind

    kind, blas = cpu_kind(), blas_kind()
    return ([f"{kind}+{blas}"] if blas else []) + [kind]


def own_recording(filename: str) -> tuple[str, Path] | None:
    """This machine's own ``cpu/<name>/<filename>`` and the name it is under, or None."""
    for name in kind_names():
        path = HERE / "cpu" / name / filename
        if path.is_file():
            return name, path
    return None
