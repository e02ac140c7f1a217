"""SAC data-making throughput: environment steps per second at one update per step.

Prints one JSON object. Measures the online loop of ``mcep data collect`` (Python env step,
numpy replay sampling, one compiled fused update-and-act call) after learning starts, and the
compiled update alone, at the recipe's sizes ((256, 256), batch 256).

    .venv/bin/python benchmarks/sac_speed.py [--env Hopper-v5] [--steps 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from mcep.algos import sac as S
from mcep.collect.sac_run import CollectConfig, train_sac


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=2000, help="timed steps after learning starts")
    args = p.parse_args()

    # the whole loop, learning phase only: (run to start+100+N) - (run to start+100), each
    # run paying the same random phase and compilation
    start = 1000
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, extra in enumerate((100, 100 + args.steps)):
            cfg = CollectConfig(
                env_id=args.env,
                out=Path(tmp) / f"run{i}",
                steps=start + extra,
                start_steps=start,
                eval_every=10**9,
                checkpoint_every=10**9,
                progress=False,
            )
            t0 = time.perf_counter()
            train_sac(cfg)
            times.append(time.perf_counter() - t0)
    loop_sps = args.steps / (times[1] - times[0])

    # the compiled update alone
    sac = S.make_sac(S.SACConfig(), 11, -np.ones(3, np.float32), np.ones(3, np.float32))
    state = S.init(sac, jax.random.PRNGKey(0))
    fn = S.compile_update_and_act(sac)
    rng = np.random.default_rng(0)
    batch = {
        "observations": rng.normal(size=(256, 11)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(256, 3)).astype(np.float32),
        "rewards": rng.normal(size=256).astype(np.float32),
        "next_observations": rng.normal(size=(256, 11)).astype(np.float32),
        "terminals": np.zeros(256, np.float32),
    }
    obs = np.zeros(11, np.float32)
    for _ in range(20):
        state, a, _, _ = fn(state, batch, obs)
    jax.block_until_ready(a)
    n = 500
    t0 = time.perf_counter()
    for _ in range(n):
        state, a, _, _ = fn(state, batch, obs)
        np.asarray(a)  # the loop needs the action on the host every step
    update_sps = n / (time.perf_counter() - t0)

    print(
        json.dumps(
            {
                "benchmark": "sac_speed",
                "env": args.env,
                "env_steps_per_s": round(loop_sps, 1),
                "update_and_act_per_s": round(update_sps, 1),
                "hidden": [256, 256],
                "batch_size": 256,
                "cpus": os.cpu_count(),
                "load_avg_1min": os.getloadavg()[0],
                "machine": platform.processor() or platform.machine(),
                "jax": jax.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
