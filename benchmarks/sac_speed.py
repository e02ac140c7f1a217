"""SAC data-making throughput: environment steps per second at one update per step.

Prints one JSON object. Measures the online loop of ``mcep data collect`` (``train_sac``: Python
env step, numpy replay buffer, compiled update and action) once learning runs, and the compiled
update alone, at the recipe's sizes ((256, 256), batch 256):

- ``env_steps_per_s``: the loop over ``--steps`` steps, from the wall-clock times of two of
  its progress rows (so start-up, compilation, the random phase and ``--warmup`` learning
  steps are left out; the row at the end includes its one evaluation episode);
- ``update_per_s``: the update alone, back to back, no host sync (the bound for the loop);
- ``update_and_act_per_s``: update and action as one call, reading the action every call.

Only the public API that the loop had before the collection-speed work is used, so
``benchmarks/sac_speed_compare.py`` runs this script against the old code as well.

    .venv/bin/python benchmarks/sac_speed.py [--env Hopper-v5] [--steps 2000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from functools import partial
from pathlib import Path

import jax
import numpy as np

from mcep.algos import sac as S
from mcep.collect.sac_run import CollectConfig, train_sac


def loop_speed(env_id: str, out: Path, start: int, warmup: int, steps: int) -> float:
    """Steps/s of ``train_sac`` between its progress rows at ``start + warmup`` and the end.

    Evaluations (one episode) come at those two steps only: each row is written after its
    evaluation, so the window holds the last one and none of the start-up or compilation.
    """
    timed_from = start + warmup
    if steps >= timed_from:
        raise SystemExit("--steps must be below --start + --warmup (the evaluation period)")
    cfg = CollectConfig(
        env_id=env_id,
        out=out,
        steps=timed_from + steps,
        start_steps=start,
        eval_every=timed_from,
        eval_episodes=1,
        checkpoint_every=5000,
        progress=False,
    )
    train_sac(cfg)
    rows = [json.loads(ln) for ln in (out / "progress.jsonl").read_text().splitlines()]
    times = {r["step"]: r["time"] for r in rows}
    return steps / (times[cfg.steps] - times[timed_from])


def compile_update_and_act(sac):
    """The old loop's one call per step: an update, then the action from the updated actor
    (the key advanced as ``mcep.algos.sac.act`` does). Built from ``update`` and
    ``sample_action``, which both the old and the new code have."""

    def update_and_act(state, batch, obs):
        state, info = S.update(sac, state, batch)
        key, k_act = jax.random.split(state.key)
        action, logp = S.sample_action(sac, state.actor, obs[None], k_act)
        return state._replace(key=key), action[0], logp[0], info

    return jax.jit(update_and_act, donate_argnums=(0,))


def update_speeds(obs_dim: int, act_dim: int, n: int) -> dict[str, float]:
    """The compiled update alone: back to back, and fused with the action read every call."""
    sac = S.make_sac(
        S.SACConfig(), obs_dim, -np.ones(act_dim, np.float32), np.ones(act_dim, np.float32)
    )
    state = S.init(sac, jax.random.PRNGKey(0))
    update = jax.jit(partial(S.update, sac), donate_argnums=(0,))
    fused = compile_update_and_act(sac)
    rng = np.random.default_rng(0)
    b = sac.config.batch_size
    batch = {
        "observations": rng.normal(size=(b, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(b, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=b).astype(np.float32),
        "next_observations": rng.normal(size=(b, obs_dim)).astype(np.float32),
        "terminals": np.zeros(b, np.float32),
    }
    obs = np.zeros(obs_dim, np.float32)
    for _ in range(20):
        state, _ = update(state, batch)
        state, a, _, _ = fused(state, batch, obs)
    jax.block_until_ready(a)
    t0 = time.perf_counter()
    for _ in range(n):
        state, _ = update(state, batch)
    jax.block_until_ready(state)
    t1 = time.perf_counter()
    for _ in range(n):
        state, a, _, _ = fused(state, batch, obs)
        np.asarray(a)  # the old loop needed the action on the host after every update
    t2 = time.perf_counter()
    return {"update_per_s": n / (t1 - t0), "update_and_act_per_s": n / (t2 - t1)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--steps", type=int, default=2000, help="timed steps of the loop")
    p.add_argument("--start", type=int, default=10_000, help="random steps (the recipe's)")
    p.add_argument("--warmup", type=int, default=500, help="learning steps before timing")
    p.add_argument("--updates", type=int, default=500, help="timed calls of the update alone")
    p.add_argument("--keep", type=Path, help="leave the run directory here")
    args = p.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "run"
        sps = loop_speed(args.env, out, args.start, args.warmup, args.steps)
        cfg = json.loads((out / "config.json").read_text())
        policy = json.loads(next((out / "policies").glob("*.json")).read_text())
    obs_dim, act_dim = policy["obs_dim"], len(policy["action_low"])
    speeds = update_speeds(obs_dim, act_dim, args.updates)
    print(
        json.dumps(
            {
                "benchmark": "sac_speed",
                "env": args.env,
                "env_steps_per_s": round(sps, 1),
                **{k: round(v, 1) for k, v in speeds.items()},
                "timed_steps": args.steps,
                "hidden": cfg["sac"]["hidden"],
                "batch_size": cfg["sac"]["batch_size"],
                "cpus": os.cpu_count(),
                "load_avg_1min": os.getloadavg()[0],
                "machine": platform.processor() or platform.machine(),
                "jax": jax.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
