"""mcep: offline RL with Mildly Constrained Evaluation Policies, in JAX."""

__version__ = "0.2.0"
