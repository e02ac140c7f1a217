"""``mcep bench``: update throughput of an algorithm at the paper's sizes, as one JSON line.

Batch 256, (256, 256) networks, 17-d observations, 6-d actions, 1M synthetic transitions held
on the device, updates in compiled chunks exactly as ``mcep train`` runs them. Two compile
times: ``compile_s`` from an empty compilation cache (what a first run pays) and
``compile_cached_s`` of the same program from the cache that compile wrote (a later run).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import tyro

from mcep.cores import xla_threads
from mcep.errors import UserError


@dataclass
class BenchConfig:
    """Measure updates per second of one algorithm (compile time reported separately)."""

    algo: str = "td3bc"
    """Algorithm name, as for mcep train (td3bc, td3bc-mcep, ...)."""
    steps: int = 5000
    """Updates to time (after one warm-up chunk)."""
    chunk: int = 1000
    """Updates per compiled chunk."""
    seeds: int = 1
    """Seeds trained vectorised; updates_per_s counts updates of all seeds."""
    num_eval: int = 1
    """Evaluation policies for an X-mcep algorithm."""
    transitions: int = 1_000_000
    """Synthetic dataset size held in memory."""
    obs_dim: int = 17
    """Observation size of the synthetic data (17 = HalfCheetah/Walker2d)."""
    act_dim: int = 6
    """Action size of the synthetic data."""
    batch_size: int = 256
    """Transitions per update."""
    json: bool = False
    """Print only the JSON line."""
    threads: int | None = None
    """Run on this many cores (pinned to free ones, as each `mcep sweep --ray` task on CPU
    is); default: every core of the process. XLA's thread pool keeps mcep's fixed size
    (`PJRT_NPROC`, default 2; the JSON's xla_threads)."""


def synthetic_data(n: int, obs_dim: int, act_dim: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return (
        rng.standard_normal((n, obs_dim), dtype=np.float32),
        rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
        rng.standard_normal(n, dtype=np.float32),
        rng.standard_normal((n, obs_dim), dtype=np.float32),
        (rng.uniform(size=n) < 0.01).astype(np.float32),
    )


def measure(agent, cfg: BenchConfig) -> dict:
    """Compile once, run one warm-up chunk, then time ``cfg.steps`` updates."""
    import jax

    from mcep.algos.base import Spec
    from mcep.engine import make_chunk_fn
    from mcep.train import initial_states

    spec = Spec(cfg.obs_dim, cfg.act_dim)
    data = tuple(
        jax.device_put(a) for a in synthetic_data(cfg.transitions, spec.obs_dim, spec.act_dim)
    )
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in range(cfg.seeds)])
    states = initial_states(agent, keys, spec)
    fn = make_chunk_fn(agent, cfg.batch_size, cfg.chunk)
    args = (states, keys, np.int32(0), np.int32(cfg.chunk), data)
    with fresh_compile_cache():
        # Cold: the cache is empty, so this is XLA's whole compile (plus writing the entry).
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        # Cached: what a second run of the same shapes pays (mcep train keeps such a cache in
        # ~/.cache/mcep/xla): tracing, lowering and the read of that entry.
        jax.clear_caches()
        t0 = time.perf_counter()
        fn.lower(*args).compile()
        compile_cached_s = time.perf_counter() - t0
    states, m = compiled(states, keys, np.int32(0), np.int32(cfg.chunk), data)
    jax.block_until_ready(m)
    n_chunks = max(1, -(-cfg.steps // cfg.chunk))
    t0 = time.perf_counter()
    for c in range(n_chunks):
        start = (c + 1) * cfg.chunk
        states, m = compiled(states, keys, np.int32(start), np.int32(start + cfg.chunk), data)
    jax.block_until_ready((states, m))
    elapsed = time.perf_counter() - t0
    return {
        "algo": agent.name,
        "updates_per_s": n_chunks * cfg.chunk * cfg.seeds / elapsed,
        "compile_s": compile_s,
        "compile_cached_s": compile_cached_s,
        "seeds": cfg.seeds,
        "num_eval_policies": agent.num_eval,
        "batch_size": cfg.batch_size,
        "steps_timed": n_chunks * cfg.chunk,
        "device": jax.devices()[0].platform,
        "threads": cfg.threads,
        "cores": sorted(os.sched_getaffinity(0)),
        "xla_threads": xla_threads(),
    }


@contextlib.contextmanager
def fresh_compile_cache():
    """JAX's persistent compilation cache in an empty temporary folder, every program cached
    however fast it compiled; the user's cache is neither read nor written, and the previous
    settings come back afterwards."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache as cc

    names = (
        "jax_enable_compilation_cache",
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
    before = {n: getattr(jax.config, n) for n in names}
    with tempfile.TemporaryDirectory(prefix="mcep-bench-xla-") as tmp:
        for name, value in zip(names, (True, tmp, 0.0, 0), strict=True):
            jax.config.update(name, value)
        cc.reset_cache()  # the cache latches its folder at its first use in a process
        try:
            yield tmp
        finally:
            for name, value in before.items():
                jax.config.update(name, value)
            cc.reset_cache()


def build(cfg: BenchConfig):
    from mcep.mcep import with_mcep
    from mcep.registry import build_agent, default_config

    agent = build_agent(cfg.algo, default_config(cfg.algo))
    if agent.num_eval and cfg.num_eval != agent.num_eval:
        # Several evaluation policies: the default strength, then doublings of it.
        first = agent.eval_strengths[0]
        strengths = [first * 2**i for i in range(cfg.num_eval)]
        agent = with_mcep(agent.base, strengths, name=agent.name)
    return agent


def main(argv: list[str]) -> int:
    cfg = tyro.cli(BenchConfig, args=argv, prog="mcep bench")
    for name in ("steps", "chunk", "seeds", "transitions", "batch_size"):
        if getattr(cfg, name) <= 0:
            raise UserError(
                f"--{name.replace('_', '-')} must be positive, got {getattr(cfg, name)}"
            )
    if cfg.threads is not None:
        if cfg.threads <= 0:
            raise UserError(f"--threads must be positive, got {cfg.threads}")
        from mcep.cores import limit_cores

        limit_cores(cfg.threads)  # before build() imports JAX
    result = measure(build(cfg), cfg)
    print(json.dumps(result))
    return 0
