import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session", autouse=True)
def _compile_cache(tmp_path_factory):
    """Share compiled XLA programs between tests and between the test workers: an identical
    program compiles once, the small ones too (most compiles are small and recur). A program
    from the cache computes what a fresh compile does. JAX's cache has no lock here (its
    locking mode rescans the folder on every write and made the suite slower), so an entry
    that one worker reads while the other still writes it fails to load, with a warning, and
    is compiled again. Processes that tests start keep their own compiles (sharing with them
    saved nothing)."""
    import jax

    base = tmp_path_factory.getbasetemp()  # under pytest-xdist, one folder per worker
    folder = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "xla"
    folder.mkdir(exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)


@pytest.fixture(scope="session")
def hopper_random(tmp_path_factory):
    """A 3000-transition uniform-random Hopper-v5 D4RL file."""
    from helpers import write_random_d4rl

    return write_random_d4rl(tmp_path_factory.mktemp("data") / "hopper-random.hdf5")
