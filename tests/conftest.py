import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session", autouse=True)
def _compile_cache(tmp_path_factory):
    """Share compiled XLA programs between tests (identical programs compile once)."""
    import jax

    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("xla")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(scope="session")
def hopper_random(tmp_path_factory):
    """A 3000-transition uniform-random Hopper-v5 D4RL file."""
    from helpers import write_random_d4rl

    return write_random_d4rl(tmp_path_factory.mktemp("data") / "hopper-random.hdf5")
