"""mcep: offline RL with Mildly Constrained Evaluation Policies, in JAX."""

from mcep.cores import default_xla_threads as _default_xla_threads

__version__ = "0.2.0"

# Before anything starts JAX's CPU client: a fixed XLA thread pool, the same numbers on any
# machine (see mcep.cores).
_default_xla_threads()
