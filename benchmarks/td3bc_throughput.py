"""TD3BC update throughput: `mcep bench` against a hand-fused JAX loop, side by side.

The hand-fused loop is a deliberately minimal TD3+BC written with raw matmuls and one
lax.scan, the fastest plain-JAX formulation we know; it is the yardstick for the library's
overhead. Rounds alternate between the contenders so machine noise hits all of them alike;
medians over rounds are reported. Prints one JSON object.

    python benchmarks/td3bc_throughput.py [--rounds 3] [--steps 3000]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mcep.bench import BenchConfig, build, measure, synthetic_data

OBS, ACT, HID, BATCH = 17, 6, 256, 256


def dense_init(key, fan_in, fan_out):
    w = jax.nn.initializers.orthogonal(2**0.5)(key, (fan_in, fan_out))
    return {"w": w, "b": jnp.zeros(fan_out)}


def mlp(params, x):
    for layer in params[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return x @ params[-1]["w"] + params[-1]["b"]


def init_mlp(key, sizes):
    keys = jax.random.split(key, len(sizes) - 1)
    return [dense_init(k, a, b) for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True)]


def hand_fused_loop(length: int):
    opt = optax.adam(3e-4)

    def actor(p, s):
        return jnp.tanh(mlp(p, s))

    def q(p, s, a):
        return mlp(p, jnp.concatenate([s, a], -1))[:, 0]

    def step(carry, i):
        st, data = carry
        k1, k2 = jax.random.split(jax.random.fold_in(st["key"], i))
        idx = jax.random.randint(k1, (BATCH,), 0, data[0].shape[0])
        s, a, r, s2, d = (x[idx] for x in data)
        noise = jnp.clip(0.2 * jax.random.normal(k2, a.shape), -0.5, 0.5)
        a2 = jnp.clip(actor(st["actor_t"], s2) + noise, -1, 1)
        tq = jnp.minimum(q(st["q1_t"], s2, a2), q(st["q2_t"], s2, a2))
        y = jax.lax.stop_gradient(r + 0.99 * (1 - d) * tq)

        def closs(qs):
            return 0.5 * (jnp.mean((q(qs[0], s, a) - y) ** 2) + jnp.mean((q(qs[1], s, a) - y) ** 2))

        g = jax.grad(closs)((st["q1"], st["q2"]))
        upd, copt = opt.update(g, st["copt"])
        q1, q2 = optax.apply_updates((st["q1"], st["q2"]), upd)
        st = {**st, "q1": q1, "q2": q2, "copt": copt}

        def actor_step(st):
            def aloss(p):
                pi = actor(p, s)
                qv = q(st["q1"], s, pi)
                return -2.5 / jax.lax.stop_gradient(jnp.abs(qv).mean()) * qv.mean() + jnp.mean(
                    (pi - a) ** 2
                )

            g = jax.grad(aloss)(st["actor"])
            upd, aopt = opt.update(g, st["aopt"])
            new = optax.apply_updates(st["actor"], upd)

            def soft(t, o):
                return jax.tree.map(lambda x, y: 0.995 * x + 0.005 * y, t, o)

            return {
                **st,
                "actor": new,
                "aopt": aopt,
                "actor_t": soft(st["actor_t"], new),
                "q1_t": soft(st["q1_t"], st["q1"]),
                "q2_t": soft(st["q2_t"], st["q2"]),
            }

        st = jax.lax.cond(i % 2 == 1, actor_step, lambda st: st, st)
        return (st, data), None

    @jax.jit
    def run(st, data, start):
        (st, _), _ = jax.lax.scan(step, (st, data), start + jnp.arange(length))
        return st

    def init(key):
        ka, k1, k2 = jax.random.split(key, 3)
        a = init_mlp(ka, [OBS, HID, HID, ACT])
        q1 = init_mlp(k1, [OBS + ACT, HID, HID, 1])
        q2 = init_mlp(k2, [OBS + ACT, HID, HID, 1])
        return {
            "key": key,
            "actor": a,
            "actor_t": a,
            "q1": q1,
            "q2": q2,
            "q1_t": q1,
            "q2_t": q2,
            "aopt": opt.init(a),
            "copt": opt.init((q1, q2)),
        }

    return run, init


def measure_hand(steps: int, chunk: int) -> float:
    run, init = hand_fused_loop(chunk)
    data = tuple(jax.device_put(x) for x in synthetic_data(1_000_000, OBS, ACT))
    st = jax.tree.map(jnp.array, init(jax.random.PRNGKey(0)))
    st = run(st, data, 0)
    jax.block_until_ready(st)
    n = max(1, steps // chunk)
    t0 = time.perf_counter()
    for c in range(n):
        st = run(st, data, (c + 1) * chunk)
    jax.block_until_ready(st)
    return n * chunk / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--chunk", type=int, default=1000)
    args = ap.parse_args()
    results: dict[str, list[float]] = {"hand_fused": [], "td3bc": [], "td3bc-mcep": []}
    for _ in range(args.rounds):
        results["hand_fused"].append(measure_hand(args.steps, args.chunk))
        for algo in ("td3bc", "td3bc-mcep"):
            cfg = BenchConfig(algo=algo, steps=args.steps, chunk=args.chunk)
            results[algo].append(measure(build(cfg), cfg)["updates_per_s"])
    med = {k: statistics.median(v) for k, v in results.items()}
    print(
        json.dumps(
            {
                "updates_per_s_median": med,
                "updates_per_s_rounds": results,
                "td3bc_over_hand_fused": med["td3bc"] / med["hand_fused"],
                "td3bc_mcep_cost_vs_td3bc": med["td3bc"] / med["td3bc-mcep"],
                "rounds": args.rounds,
                "steps_per_round": args.steps,
                "sizes": {
                    "batch": BATCH,
                    "hidden": [HID, HID],
                    "obs_dim": OBS,
                    "act_dim": ACT,
                    "transitions": 1_000_000,
                },
                "device": jax.devices()[0].platform,
                "numpy": np.__version__,
                "jax": jax.__version__,
            }
        )
    )


if __name__ == "__main__":
    main()
