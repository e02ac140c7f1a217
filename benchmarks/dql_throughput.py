"""DQL / DQL-MCEP update throughput: `mcep bench` against a hand-fused JAX update, side by side.

The hand-fused update is Diffusion-QL's update written out with raw arrays and one lax.scan:
the same networks and sizes (Mish MLPs of (256, 256, 256), T = 5, batch 256), the same math
(the critic's TD target through the EMA actor's reverse chain, the actor's epsilon-MSE plus
eta * Q term through the chain, the Q term on a random one of the two critics normalised by the
other's |Q|, gradient clip 1.0 + Adam, the EMA schedule, soft target updates) and the
formulation that is fastest on a CPU as far as we know (closed-form Mish, the chain unrolled,
the noise net's observation and time parts computed once per loss, the Q term differentiated
through one critic). With ``--mish composed`` it uses ``jax.nn.mish`` instead. It is the
yardstick for the library's overhead; `--old-src` adds another checkout's `mcep bench` (e.g.
the code before a change), run in a subprocess with that source on PYTHONPATH.

Rounds alternate between the contenders so machine noise hits all alike; medians are reported.

    python benchmarks/dql_throughput.py [--rounds 3] [--steps 200] [--old-src DIR]
    python benchmarks/dql_throughput.py --summarize OUT.json   # statistics again, same rounds
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mcep.bench import BenchConfig, build, measure, synthetic_data
from mcep.nets import mish as closed_form_mish

OBS, ACT, HID, BATCH, T, T_DIM = 17, 6, 256, 256, 5, 16
ETA, ETA_EVAL, EMA_START, EMA_EVERY = 1.0, 2.5, 1000, 5


def layer(key, fan_in, fan_out, stack=()):
    bound = fan_in**-0.5
    kw, kb = jax.random.split(key)
    return {
        "w": jax.random.uniform(kw, (*stack, fan_in, fan_out), minval=-bound, maxval=bound),
        "b": jax.random.uniform(kb, (*stack, fan_out), minval=-bound, maxval=bound),
    }


def init_actor(key):
    k = jax.random.split(key, 6)
    mid_in = ACT + T_DIM + OBS
    return {
        "time": [layer(k[0], T_DIM, 2 * T_DIM), layer(k[1], 2 * T_DIM, T_DIM)],
        "mid": [layer(k[2], mid_in, HID), layer(k[3], HID, HID), layer(k[4], HID, HID)],
        "final": layer(k[5], HID, ACT),
    }


def init_critics(key):
    k = jax.random.split(key, 4)
    sizes = [OBS + ACT, HID, HID, HID, 1]
    return [layer(kk, a, b, (2,)) for kk, a, b in zip(k, sizes[:-1], sizes[1:], strict=True)]


def schedule():
    t = np.arange(1, T + 1)
    betas = 1 - np.exp(-0.1 / T - 0.5 * 9.9 * (2 * t - 1) / T**2)
    ac = np.cumprod(1 - betas)
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    return {
        "sqrt_ac": np.sqrt(ac),
        "sqrt_1m_ac": np.sqrt(1 - ac),
        "recip": np.sqrt(1 / ac),
        "recipm1": np.sqrt(1 / ac - 1),
        "c1": betas * np.sqrt(ac_prev) / (1 - ac),
        "c2": (1 - ac_prev) * np.sqrt(1 - betas) / (1 - ac),
        "std": np.sqrt(betas * (1 - ac_prev) / (1 - ac)),
    }


def fused_update(chunk: int, num_eval: int, mish):
    sch = schedule()
    sqrt_ac, sqrt_1m_ac = jnp.asarray(sch["sqrt_ac"]), jnp.asarray(sch["sqrt_1m_ac"])
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(3e-4))
    half = T_DIM // 2
    freqs = np.exp(np.arange(half) * -(np.log(10000.0) / (half - 1)))
    arg = np.arange(T)[:, None] * freqs[None]
    time_in = jnp.asarray(np.concatenate([np.sin(arg), np.cos(arg)], 1), jnp.float32)

    def noise_net(p, obs):
        t = mish(time_in @ p["time"][0]["w"] + p["time"][0]["b"])
        t = t @ p["time"][1]["w"] + p["time"][1]["b"]
        w0 = p["mid"][0]["w"]
        by_t = t @ w0[ACT : ACT + T_DIM]
        by_s = obs @ w0[ACT + T_DIM :] + p["mid"][0]["b"]

        def eps(x, step):
            h = mish(x @ w0[:ACT] + by_s + by_t[step])
            for lay in p["mid"][1:]:
                h = mish(h @ lay["w"] + lay["b"])
            return h @ p["final"]["w"] + p["final"]["b"]

        return eps

    def chain(p, obs, z):
        eps, x = noise_net(p, obs), z[0]
        for i in range(T - 1, -1, -1):
            x0 = jnp.clip(sch["recip"][i] * x - sch["recipm1"][i] * eps(x, i), -1, 1)
            x = sch["c1"][i] * x0 + sch["c2"][i] * x
            if i > 0:
                x = x + sch["std"][i] * z[i + 1]
        return jnp.clip(x, -1, 1)

    def q_both(c, s, a):
        h = jnp.concatenate([s, a], -1)
        h = jnp.einsum("bi,kio->kbo", h, c[0]["w"]) + c[0]["b"][:, None]
        for lay in c[1:]:
            h = jnp.einsum("kbi,kio->kbo", mish(h), lay["w"]) + lay["b"][:, None]
        return h[..., 0]

    def q_one(c, i, s, a):
        h = jnp.concatenate([s, a], -1)
        for n, lay in enumerate(c):
            h = h @ lay["w"][i] + lay["b"][i]
            if n + 1 < len(c):
                h = mish(h)
        return h[:, 0]

    def actor_loss(p, critic, s, a, key, eta):
        flat = jax.random.normal(key, ((T + 2) * BATCH * ACT + BATCH + 1,))
        z = flat[: -(BATCH + 1)].reshape(T + 2, BATCH, ACT)
        u = jax.scipy.special.ndtr(flat[-(BATCH + 1) :])
        t = jnp.minimum(jnp.floor(u[:-1] * T), T - 1).astype(jnp.int32)
        eps = noise_net(p, s)
        x_t = sqrt_ac[t][:, None] * a + sqrt_1m_ac[t][:, None] * z[0]
        bc = jnp.mean((eps(x_t, t) - z[0]) ** 2)
        a_pi = chain(p, s, z[1:])
        i = (u[-1] < 0.5).astype(jnp.int32)
        q_i = q_one(critic, i, s, a_pi)
        q_o = q_one(critic, 1 - i, s, jax.lax.stop_gradient(a_pi))
        return bc - eta * q_i.mean() / jax.lax.stop_gradient(jnp.abs(q_o).mean())

    def actor_step(p, o, critic, s, a, key, eta):
        g = jax.grad(actor_loss)(p, critic, s, a, key, eta)
        upd, o = opt.update(g, o, p)
        return optax.apply_updates(p, upd), o

    def step(st, i):
        data = st["data"]
        k_idx, k_c, k_a, k_e = jax.random.split(jax.random.fold_in(st["key"], i), 4)
        idx = jax.random.randint(k_idx, (BATCH,), 0, data[0].shape[0])
        s, a, r, s2, d = (x[idx] for x in data)
        z_next = jax.random.normal(k_c, (T + 1, BATCH, ACT))
        next_q = q_both(st["critic_t"], s2, chain(st["ema"], s2, z_next)).min(0)
        y = jax.lax.stop_gradient(r + 0.99 * (1 - d) * next_q)

        def critic_loss(c):
            return jnp.mean((q_both(c, s, a) - y) ** 2, axis=1).sum()

        g = jax.grad(critic_loss)(st["critic"])
        upd, c_opt = opt.update(g, st["c_opt"], st["critic"])
        critic = optax.apply_updates(st["critic"], upd)
        actor, a_opt = actor_step(st["actor"], st["a_opt"], critic, s, a, k_a, ETA)
        st = {**st, "critic": critic, "c_opt": c_opt, "actor": actor, "a_opt": a_opt}
        if num_eval:
            keys = jax.random.split(k_e, num_eval)
            etas = ETA_EVAL * 2.0 ** jnp.arange(num_eval)
            ev, e_opt = jax.vmap(actor_step, in_axes=(0, 0, None, None, None, 0, 0))(
                st["evals"], st["e_opt"], critic, s, a, keys, etas
            )
            st = {**st, "evals": ev, "e_opt": e_opt}
        due = (i >= EMA_START) & (i % EMA_EVERY == 0)
        ema = jax.lax.cond(
            due,
            lambda e: jax.tree.map(lambda x, y: 0.995 * x + 0.005 * y, e, actor),
            lambda e: e,
            st["ema"],
        )
        soft = jax.tree.map(lambda x, y: 0.995 * x + 0.005 * y, st["critic_t"], critic)
        return {**st, "ema": ema, "critic_t": soft}, None

    @jax.jit
    def run(st, start):
        st, _ = jax.lax.scan(step, st, start + jnp.arange(chunk))
        return st

    def init(key, data):
        ka, kc, ke = jax.random.split(key, 3)
        actor, critic = init_actor(ka), init_critics(kc)
        st = {
            "key": key,
            "data": data,
            "actor": actor,
            "ema": actor,
            "a_opt": opt.init(actor),
            "critic": critic,
            "critic_t": critic,
            "c_opt": opt.init(critic),
        }
        if num_eval:
            evals = jax.vmap(init_actor)(jax.random.split(ke, num_eval))
            st.update(evals=evals, e_opt=jax.vmap(opt.init)(evals))
        return st

    return run, init


def measure_fused(steps: int, chunk: int, num_eval: int, mish) -> dict:
    run, init = fused_update(chunk, num_eval, mish)
    data = tuple(jax.device_put(x) for x in synthetic_data(1_000_000, OBS, ACT))
    st = init(jax.random.PRNGKey(0), data)
    t0 = time.perf_counter()
    compiled = run.lower(st, np.int32(0)).compile()
    compile_s = time.perf_counter() - t0
    st = compiled(st, np.int32(0))
    jax.block_until_ready(st)
    n = max(1, steps // chunk)
    t0 = time.perf_counter()
    for c in range(n):
        st = compiled(st, np.int32((c + 1) * chunk))
    jax.block_until_ready(st)
    return {"updates_per_s": n * chunk / (time.perf_counter() - t0), "compile_s": compile_s}


def measure_mcep(algo: str, steps: int, chunk: int) -> dict:
    cfg = BenchConfig(algo=algo, steps=steps, chunk=chunk)
    out = measure(build(cfg), cfg)
    return {"updates_per_s": out["updates_per_s"], "compile_s": out["compile_s"]}


def measure_other_checkout(src: str, algo: str, steps: int, chunk: int) -> dict:
    env = {**os.environ, "PYTHONPATH": src, "MCEP_NO_COMPILE_CACHE": "1"}
    argv = [sys.executable, "-m", "mcep.cli", "bench", "--algo", algo, "--json"]
    argv += ["--steps", str(steps), "--chunk", str(chunk)]
    out = json.loads(subprocess.run(argv, env=env, capture_output=True, check=True).stdout)
    return {"updates_per_s": out["updates_per_s"], "compile_s": out["compile_s"]}


def alternate(contenders: dict, n_rounds: int) -> tuple[dict[str, list[dict]], dict[str, float]]:
    """Every contender (name -> fn() -> {"updates_per_s": ...}) once per round, in turn, for
    ``n_rounds`` rounds: (each contender's rounds, its median updates/s)."""
    rounds: dict[str, list[dict]] = {k: [] for k in contenders}
    for r in range(n_rounds):
        for name, fn in contenders.items():
            rounds[name].append(fn())
            print(f"round {r} {name}: {rounds[name][-1]}", file=sys.stderr, flush=True)
    med = {k: statistics.median(x["updates_per_s"] for x in v) for k, v in rounds.items()}
    return rounds, med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=200, help="timed updates per contender")
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--old-src", help="another checkout's src/ to measure beside this one")
    ap.add_argument("--composed-mish", action="store_true", help="also a fused jax.nn.mish run")
    ap.add_argument("--summarize", help="recompute medians and ratios of a JSON this wrote")
    args = ap.parse_args()
    if args.summarize:
        record = json.loads(Path(args.summarize).read_text())
        record.update(summarize(record["rounds"]))
        print(json.dumps(record))
        return

    contenders = {
        "fused dql": lambda: measure_fused(args.steps, args.chunk, 0, closed_form_mish),
        "fused dql-mcep": lambda: measure_fused(args.steps, args.chunk, 1, closed_form_mish),
        "mcep dql": lambda: measure_mcep("dql", args.steps, args.chunk),
        "mcep dql-mcep": lambda: measure_mcep("dql-mcep", args.steps, args.chunk),
    }
    if args.composed_mish:
        contenders["fused dql, jax.nn.mish"] = lambda: measure_fused(
            args.steps, args.chunk, 0, jax.nn.mish
        )
    if args.old_src:
        for algo in ("dql", "dql-mcep"):
            contenders[f"old {algo}"] = lambda a=algo: measure_other_checkout(
                args.old_src, a, args.steps, args.chunk
            )
    rounds, _ = alternate(contenders, args.rounds)
    record = summarize(rounds)
    record.update(
        steps_per_round=args.steps,
        chunk=args.chunk,
        sizes={"batch": BATCH, "hidden": [HID] * 3, "obs_dim": OBS, "act_dim": ACT,
               "timesteps": T, "transitions": 1_000_000, "eval_policies": 1},
        device=jax.devices()[0].platform,
        jax=jax.__version__,
        load_average=os.getloadavg(),
        command="python benchmarks/dql_throughput.py " + " ".join(sys.argv[1:]),
    )  # fmt: skip
    print(json.dumps(record))


# ratio name -> (numerator, denominator) contenders
RATIOS = {
    "mcep_dql_over_fused": ("mcep dql", "fused dql"),
    "mcep_dql_mcep_over_fused": ("mcep dql-mcep", "fused dql-mcep"),
    "dql_mcep_cost_vs_dql": ("mcep dql", "mcep dql-mcep"),
    "dql_speedup_vs_old": ("mcep dql", "old dql"),
    "dql_mcep_speedup_vs_old": ("mcep dql-mcep", "old dql-mcep"),
    "closed_form_mish_speedup_fused": ("fused dql", "fused dql, jax.nn.mish"),
}


def summarize(rounds: dict[str, list[dict]]) -> dict:
    """Medians per contender, and each ratio as the median of its per-round ratios: the two
    contenders of one round ran minutes apart, so a load spike moves both less than it moves
    one contender's median against another's."""
    med = {k: statistics.median(x["updates_per_s"] for x in v) for k, v in rounds.items()}
    ratios, per_round = {}, {}
    for name, (num, den) in RATIOS.items():
        if num in rounds and den in rounds:
            per = [
                a["updates_per_s"] / b["updates_per_s"]
                for a, b in zip(rounds[num], rounds[den], strict=True)
            ]
            ratios[name], per_round[name] = statistics.median(per), per
    return {
        "updates_per_s_median": med,
        "ratios": ratios,
        "ratios_per_round": per_round,
        "rounds": rounds,
    }


if __name__ == "__main__":
    main()
