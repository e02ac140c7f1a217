"""XLA's CPU thread count: fixed by mcep, recorded by runs, put back when a run continues."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mcep import cores

SRC = str(Path(cores.__file__).resolve().parents[1])

# Sums of 1M floats: XLA splits the reduction by its thread pool, so 1 and 2 threads give
# different last bits (checked below, so that the equality test can fail).
PROBE = (
    "import os, sys; os.sched_setaffinity(0, {cpus}); {pre}"
    "import jax, jax.numpy as jnp; "
    "xs = [jax.random.normal(jax.random.PRNGKey(s), (1_000_000,)) for s in range(6)]; "
    "print(','.join(float(jnp.sum(x)).hex() for x in xs), os.environ.get('PJRT_NPROC'))"
)


def probe(cpus: set[int], pre: str = "import mcep; ", **env: str) -> tuple[str, str]:
    drop = ("PJRT_NPROC", "NPROC", "MCEP_SET_PJRT_NPROC")
    base = {k: v for k, v in os.environ.items() if k not in drop}
    base["PYTHONPATH"] = os.pathsep.join([SRC, *filter(None, [os.environ.get("PYTHONPATH")])])
    code = PROBE.format(cpus=sorted(cpus), pre=pre)
    out = subprocess.run(
        [sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    value, threads = out.stdout.split()
    return value, threads


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores")
def test_the_same_numbers_on_one_core_as_on_two():
    two = sorted(os.sched_getaffinity(0))[:2]
    # Without mcep, XLA's pool follows the cores the process may use: the numbers differ.
    plain_one, _ = probe({two[0]}, pre="")
    plain_two, _ = probe(set(two), pre="")
    assert plain_one != plain_two
    # Importing mcep fixes the pool: one core computes what two do.
    one, threads_one = probe({two[0]})
    both, threads_two = probe(set(two))
    assert one == both == plain_two and threads_one == threads_two == "2"
    # A user's own count is left alone.
    assert probe(set(two), PJRT_NPROC="1") == (plain_one, "1")
    assert probe(set(two), NPROC="1") == (plain_one, "None")


@pytest.fixture
def fresh_choice(monkeypatch):
    """cores' module state as in a process whose user set nothing and has not started JAX."""
    for name in ("PJRT_NPROC", "NPROC", "MCEP_SET_PJRT_NPROC"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(cores, "_user_chose", None)
    monkeypatch.setattr(cores, "_cpu_client_started", lambda: False)
    cores.default_xla_threads()
    return monkeypatch


def test_xla_threads_reads_what_xla_reads(fresh_choice):
    assert cores.xla_threads() == cores.XLA_THREADS_DEFAULT == 2
    fresh_choice.setenv("NPROC", "5")
    assert cores.xla_threads() == 2  # PJRT_NPROC first
    fresh_choice.delenv("PJRT_NPROC")
    assert cores.xla_threads() == 5
    fresh_choice.setenv("PJRT_NPROC", "three")  # not a number: XLA goes on to NPROC
    assert cores.xla_threads() == 5
    fresh_choice.delenv("NPROC")
    assert cores.xla_threads() == len(os.sched_getaffinity(0))


def test_a_recorded_count_is_put_back_before_jax_starts(fresh_choice):
    assert cores.use_xla_threads(None, "run") is None and cores.xla_threads() == 2
    assert cores.use_xla_threads(1, "run") is None
    assert os.environ["PJRT_NPROC"] == "1" and cores.xla_threads() == 1
    # Once JAX's CPU client runs, the count cannot change: a one-line warning says how to match.
    fresh_choice.setattr(cores, "_cpu_client_started", lambda: True)
    warning = cores.use_xla_threads(4, "runs/x")
    assert "runs/x ran XLA on 4 CPU threads but this process uses 1" in warning
    assert "PJRT_NPROC=4" in warning and "\n" not in warning
    assert cores.xla_threads() == 1


def test_a_users_count_is_never_overridden(fresh_choice):
    fresh_choice.setattr(cores, "_user_chose", None)
    fresh_choice.setenv("PJRT_NPROC", "3")
    fresh_choice.delenv("MCEP_SET_PJRT_NPROC")
    cores.default_xla_threads()
    assert cores.xla_threads() == 3
    warning = cores.use_xla_threads(2, "the SAC run behind Hopper-v5")
    assert "(PJRT_NPROC/NPROC is set)" in warning and cores.xla_threads() == 3


def test_a_child_process_tells_mcep_choice_from_the_users(fresh_choice):
    # A child inherits PJRT_NPROC from an mcep parent, with the mark that mcep set it.
    assert cores.use_xla_threads(1, "run") is None
    fresh_choice.setattr(cores, "_user_chose", None)
    cores.default_xla_threads()
    assert cores._user_chose is False and cores.xla_threads() == 1


def test_resume_puts_back_the_runs_count(fresh_choice, tmp_path, capsys):
    from mcep.train import warn_unless_same_xla_threads

    (tmp_path / "run.json").write_text(json.dumps({"xla_threads": 1}))
    warn_unless_same_xla_threads(tmp_path)
    assert cores.xla_threads() == 1 and capsys.readouterr().err == ""
    fresh_choice.setattr(cores, "_cpu_client_started", lambda: True)
    (tmp_path / "run.json").write_text(json.dumps({"xla_threads": 2}))
    warn_unless_same_xla_threads(tmp_path)
    err = capsys.readouterr().err
    assert (
        err.startswith(f"mcep: warning: {tmp_path} ran XLA on 2 CPU threads")
        and err.count("\n") == 1
    )
    warn_unless_same_xla_threads(tmp_path / "missing")  # a new run: nothing to match
    assert capsys.readouterr().err == ""


def test_every_committed_sac_policy_records_its_thread_count():
    root = Path(cores.__file__).parent / "assets" / "policies"
    infos = {p: json.loads(p.read_text()) for p in root.glob("*/*.json")}
    sac = {p: i for p, i in infos.items() if i.get("algorithm") == "SAC"}
    assert len(sac) == 8
    assert {p.parent.name: i["xla_threads"] for p, i in sac.items()} == {
        "hopper-v5": 2,
        "halfcheetah-v5": 2,
        "walker2d-v5": 2,
        "humanoid-v5": 1,
    }


def test_blas_kind_names_the_kernels_numpy_runs_on(monkeypatch, tmp_path):
    import re

    import numpy

    from mcep import cores

    if numpy.__config__.CONFIG["Build Dependencies"]["blas"]["name"] == "scipy-openblas":
        kind = cores.blas_kind()  # OpenBLAS's own name of the core it picked, e.g. Haswell
        assert kind is not None and re.fullmatch(r"openblas-[A-Za-z0-9_]+", kind), kind
        assert cores.blas_kind() == kind  # the same name each time it is asked
    # a NumPy without its bundled OpenBLAS: no name, rather than a guess
    fake = tmp_path / "numpy"
    fake.mkdir()
    monkeypatch.setattr(numpy, "__file__", str(fake / "__init__.py"))
    assert cores.blas_kind() is None


def test_golden_kind_names_put_the_blas_kernels_first(monkeypatch):
    from golden import kind_names

    from mcep import cores

    monkeypatch.setattr(cores, "cpu_kind", lambda: "x86_64-avx512f")
    monkeypatch.setattr(cores, "blas_kind", lambda: "openblas-Haswell")
    assert kind_names() == ["x86_64-avx512f+openblas-Haswell", "x86_64-avx512f"]
    monkeypatch.setattr(cores, "blas_kind", lambda: None)
    assert kind_names() == ["x86_64-avx512f"]
