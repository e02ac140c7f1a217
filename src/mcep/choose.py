"""``mcep choose``: pick a run's evaluation strength offline, by fitted Q evaluation (FQE).

One MCEP run trains many evaluation strengths against one critic, but only one policy is
deployed. Rolling every candidate out in the environment is *online* selection, which the
offline setting is supposed to do without. ``mcep choose`` ranks every policy of a run's latest
checkpoint with the dataset alone:

- **FQE** (fitted Q evaluation, Le et al. 2019; used for offline hyper-parameter selection by
  Paine et al. 2020). For each policy pi a fresh critic Q_pi is regressed on
  ``r + discount * (1 - done) * Q_pi'(s', pi(s'))`` over the dataset's transitions, with
  Q_pi' a Polyak-averaged copy: plain policy evaluation of pi, with no max, no ensemble
  minimum and no constraint. pi's estimated value is the mean of Q_pi(s0, pi(s0)) over the
  dataset's episode-start states s0: its expected *discounted* return, in the environment's
  reward units.
- All policies (every seed, every slot) are evaluated together under ``vmap`` and see the same
  minibatches, so their differences are not blurred by different data noise.
- **Convergence check.** For a policy that stays where the data is, FQE settles at its fixed
  point; for one that leaves it, FQE bootstraps from values at actions nothing in the data
  constrains, and its estimate keeps rising. A policy whose estimate still drifts over the
  averaged window by more than ``max_drift`` (relative) is not chosen; if none has settled,
  the target policy is kept. This rule is ours, written after one run showed the pattern
  (results/choose/): treat it as a hypothesis to check on more runs.

Why not the run's own critic: it was trained to evaluate the target policy, and milder
evaluation policies move to actions where it is least trustworthy, so Q(s, pi(s)) tends to
rise with mildness whatever the true value (the paper's Q-gap diagnostics). Its values are
printed next to FQE's for comparison. FQE can extrapolate at unseen actions too: it is an
estimate, and the command prints the online score of each policy, where the run's own
evaluations have one, so the choice can be checked where checking is possible.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
import tyro

from mcep.cores import xla_threads
from mcep.errors import UserError


@dataclass
class FQEConfig:
    """Hyper-parameters of the FQE critics (one per evaluated policy)."""

    steps: int = 30_000
    """Gradient updates of every FQE critic."""
    batch_size: int = 256
    """Transitions per update (the same minibatch for every policy)."""
    lr: float = 3e-4
    """Adam learning rate of the FQE critics."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of an FQE critic."""
    tau: float = 0.02
    """Polyak rate of the FQE target critics. The estimates approach their fixed point at a
    rate of about tau * (1 - discount) per update, so TD3's 0.005 needs several times more
    updates at discount 0.99; check convergence in choose.png."""
    average_last: float = 0.25
    """A policy's value is the mean of its estimates (one per 1000 updates) over this final
    fraction of the updates, which smooths the minibatch noise of the last one."""
    max_drift: float = 0.03
    """A policy's estimate counts as converged when, over the averaged window, the straight
    line through its (seed-mean) estimates changes by at most this fraction of their mean.
    Estimates that keep rising are the signature of FQE bootstrapping from actions the data
    does not cover; only converged policies can be chosen (none converged: the target
    policy). Negative: no convergence check."""
    discount: float | None = None
    """Discount of the evaluated return (default: the run's own discount)."""


class FQEState(NamedTuple):
    critic: Any
    target: Any
    opt: Any


def make_fqe(act, obs_dim: int, act_dim: int, cfg: FQEConfig, discount: float):
    """(init(key) -> FQEState, update(state, policy, batch, key) -> (state, loss),
    value(state, policy, obs, key) -> Q(obs, pi(obs))) for policy-evaluation critics.

    ``act(policy_params, obs, key) -> actions`` is the deployed policy being evaluated.
    """
    import jax
    import jax.numpy as jnp
    import optax

    from mcep.algos.base import soft_update
    from mcep.nets import Critic

    net = Critic(tuple(cfg.hidden))
    opt = optax.adam(cfg.lr)

    def init(key):
        params = net.init(key, jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)))
        return FQEState(params, params, opt.init(params))

    def update(state: FQEState, policy, batch, key):
        next_a = act(policy, batch.next_observations, key)
        next_q = net.apply(state.target, batch.next_observations, next_a)
        target = jax.lax.stop_gradient(batch.rewards + discount * (1.0 - batch.dones) * next_q)

        def loss_fn(params):
            q = net.apply(params, batch.observations, batch.actions)
            return jnp.mean((q - target) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(state.critic)
        updates, opt_state = opt.update(grads, state.opt, state.critic)
        critic = optax.apply_updates(state.critic, updates)
        return FQEState(critic, soft_update(state.target, critic, cfg.tau), opt_state), loss

    def value(state: FQEState, policy, obs, key):
        return net.apply(state.critic, obs, act(policy, obs, key))

    return init, update, value


CHUNK = 1000  # updates per compiled scan


def fit_fqe(
    act,
    policies,
    data: tuple[np.ndarray, ...],
    cfg: FQEConfig,
    discount: float,
    key,
    progress: bool = False,
    desc: str = "FQE",
    trace_obs: np.ndarray | None = None,
):
    """FQE critics for M policies at once (``policies``: a pytree with leading axis M).

    ``data``: (observations, actions, rewards, next_observations, dones) in the units the
    policies act on. Returns (FQE states with leading axis M, value function, losses (chunks, M):
    the mean TD loss of every chunk, trace (chunks, M): with ``trace_obs``, every policy's mean
    value over those observations after every chunk, else None).
    """
    import jax
    import jax.numpy as jnp

    from mcep.engine import fixed_length_chunk, sample_batch

    if cfg.steps <= 0 or cfg.batch_size <= 0:
        raise UserError(
            f"FQE needs positive --steps and --batch-size, got {cfg.steps}, {cfg.batch_size}"
        )
    obs_dim, act_dim = data[0].shape[1], data[1].shape[1]
    init, update, value = make_fqe(act, obs_dim, act_dim, cfg, discount)
    m = jax.tree.leaves(policies)[0].shape[0]
    k_init, k_run = jax.random.split(key)
    # Every policy's critic starts from the same weights (common random numbers: with the same
    # minibatches too, differences between policies are not blurred by initialisation noise).
    first = init(k_init)
    states = jax.tree.map(lambda x: jnp.broadcast_to(x, (m, *x.shape)), first)
    arrays = tuple(jnp.asarray(x) for x in data)
    length = min(CHUNK, cfg.steps)

    def step_fn(states, arrays, step):
        k_idx, k_act = jax.random.split(jax.random.fold_in(k_run, step))
        batch = sample_batch(k_idx, arrays, cfg.batch_size)
        keys = jax.random.split(k_act, m)
        return jax.vmap(update, in_axes=(0, 0, None, 0))(states, policies, batch, keys)

    chunk = jax.jit(fixed_length_chunk(step_fn, length))

    from tqdm import tqdm

    losses, trace = [], []
    bar = tqdm(total=cfg.steps, desc=desc, unit="update", disable=not progress, mininterval=1.0)
    for start in range(0, cfg.steps, length):
        end = min(start + length, cfg.steps)
        states, chunk_losses = chunk(states, arrays, jnp.int32(start), jnp.int32(end))
        losses.append(np.asarray(chunk_losses[: end - start]).mean(axis=0))
        if trace_obs is not None:
            trace.append(policy_values(value, states, policies, trace_obs, k_run))
        bar.update(end - start)
        bar.set_postfix(td_loss=f"{float(losses[-1].mean()):.3g}")
    bar.close()
    return states, value, np.stack(losses), (np.stack(trace) if trace else None)


@functools.lru_cache(maxsize=8)
def _batched_value(value):
    import jax

    return jax.jit(jax.vmap(value, in_axes=(0, 0, None, 0)))


def policy_values(value, states, policies, obs: np.ndarray, key, block: int = 4096) -> np.ndarray:
    """(M,) mean over ``obs`` of every policy's FQE value Q_pi(s, pi(s))."""
    import jax
    import jax.numpy as jnp

    fn = _batched_value(value)
    m = jax.tree.leaves(policies)[0].shape[0]
    total = np.zeros(m, np.float64)
    for i, lo in enumerate(range(0, obs.shape[0], block)):
        part = jnp.asarray(obs[lo : lo + block])
        keys = jax.random.split(jax.random.fold_in(key, i), m)
        total += np.asarray(fn(states, policies, part, keys), np.float64).sum(axis=1)
    return total / obs.shape[0]


def pick(policies: list[dict]) -> tuple[int, str]:
    """(index, reason): the highest ``fqe_value`` among the ``fqe_converged`` policies, or the
    target policy (index 0, the strongly constrained one: the safe default) if none is."""
    converged = [j for j, p in enumerate(policies) if p["fqe_converged"]]
    if not converged:
        return 0, "no policy's FQE estimate converged: kept the target policy"
    best = max(converged, key=lambda j: policies[j]["fqe_value"])
    return best, "highest FQE value among the policies whose estimate converged"


def window_drift(values) -> float | None:
    """Relative change over ``values`` of their least-squares line: slope * (n - 1) / |mean|
    (None for fewer than 3 values or a zero mean)."""
    v = np.asarray(values, np.float64)
    if v.size < 3 or v.mean() == 0:
        return None
    slope = np.polyfit(np.arange(v.size), v, 1)[0]
    return float(slope * (v.size - 1) / abs(v.mean()))


def rank_correlation(a, b) -> float | None:
    """Spearman's rank correlation of two sequences (average ranks for ties); None if < 3."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 3:
        return None

    def ranks(x):
        order = np.argsort(x, kind="stable")
        r = np.empty(x.size)
        r[order] = np.arange(x.size)
        for v in np.unique(x):  # ties share their mean rank
            r[x == v] = r[x == v].mean()
        return r

    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


# ----------------------------------------------------------------------------------------------
# the command


@dataclass
class ChooseConfig:
    """Choose a run's evaluation strength offline: fitted Q evaluation (FQE) of every policy of
    its latest checkpoint on the run's own dataset, no environment steps."""

    run: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """Run directory written by ``mcep train``."""
    fqe: FQEConfig = field(default_factory=FQEConfig)
    """FQE hyper-parameters."""
    seed: int = 0
    """Seed of the FQE critics and their minibatches."""
    out: str | None = None
    """Also write the result as JSON to this file (default: RUN/choose.json)."""
    plot: bool = True
    """Also plot every policy's FQE value against FQE updates, next to the JSON (.png)."""
    markdown: str | None = None
    """Also write the printed table and the command that made it to this markdown file."""
    json: bool = False
    """Print the result as one JSON object instead of a table."""
    progress: bool = True
    """Show a progress bar."""


def _online_scores(run_dir: Path, step: int) -> dict[tuple[int, str, float], dict]:
    """The run's own evaluation rows at ``step``, keyed by (seed, role, strength)."""
    from mcep.report import read_metrics

    path = run_dir / "metrics.jsonl"
    rows = read_metrics(path) if path.is_file() else []
    return {
        (r["seed"], r["policy"], float(r["strength"])): r
        for r in rows
        if r.get("step") == step and "return_mean" in r
    }


def _diverged(run_dir: Path) -> list[int]:
    from mcep.report import diverged_seeds, read_metrics

    path = run_dir / "metrics.jsonl"
    return sorted(diverged_seeds(read_metrics(path))) if path.is_file() else []


def choose(args: ChooseConfig) -> dict:
    """Run FQE for every policy of ``args.run`` and return the result record."""
    import jax

    from mcep.data import load_dataset
    from mcep.data.filters import episode_starts
    from mcep.engine import transition_arrays
    from mcep.policy_eval import make_q_probe_fn
    from mcep.report import mean_stderr
    from mcep.rundir import load_latest

    run_dir = Path(args.run)
    cfg, facts, agent, states, obs_mean, obs_std, step = load_latest(run_dir)
    dataset = load_dataset(cfg.run.dataset)
    if (dataset.obs_dim, dataset.act_dim) != (facts["obs_dim"], facts["act_dim"]):
        raise UserError(
            f"{cfg.run.dataset}: observations/actions are {dataset.obs_dim}/{dataset.act_dim}-"
            f"dimensional but the run was trained on {facts['obs_dim']}/{facts['act_dim']}"
        )
    discount = args.fqe.discount
    if discount is None:
        discount = float(getattr(agent.base.config, "discount", 0.99))
    if not 0.0 <= discount < 1.0:
        raise UserError(f"--fqe.discount must be in [0, 1), got {discount}")

    # The policies act on standardised observations (the checkpoint's statistics); rewards
    # stay in environment units, so values are comparable across runs.
    data = transition_arrays(dataset, np.asarray(obs_mean), np.asarray(obs_std))
    obs = data[0]
    starts = episode_starts(dataset)

    # Seeds that diverged in training (mcep train's guard) have no policy worth ranking.
    gone = set(_diverged(run_dir))
    keep = [i for i, seed in enumerate(cfg.run.seeds) if seed not in gone]
    if not keep:
        raise UserError(f"{run_dir}: every seed diverged in training; nothing to choose from")
    seeds = [cfg.run.seeds[i] for i in keep]
    states = jax.tree.map(lambda x: x[np.asarray(keep)], states)
    slots = agent.slots
    n_seeds, n_slots = len(seeds), len(slots)
    deploy = jax.vmap(agent.deploy_params)(states)  # (S, P, ...)
    flat = jax.tree.map(lambda x: x.reshape((n_seeds * n_slots, *x.shape[2:])), deploy)
    key = jax.random.PRNGKey(args.seed)
    fqe_states, value, losses, trace = fit_fqe(
        agent.base.act,
        flat,
        data,
        args.fqe,
        discount,
        jax.random.fold_in(key, 0),
        progress=args.progress,
        desc=f"FQE of {n_seeds * n_slots} policies",
        trace_obs=obs[starts],
    )
    trace = trace.reshape(len(trace), n_seeds, n_slots)  # after every chunk of updates
    n_avg = max(1, round(args.fqe.average_last * len(trace)))
    v_start = trace[-n_avg:].mean(axis=0)
    drift = [window_drift(trace[-n_avg:, :, j].mean(axis=1)) for j in range(n_slots)]

    critic_start = None
    q_probe = make_q_probe_fn(agent)  # the run's own critic: Q(s, pi(s)) per seed and slot
    if q_probe is not None:
        scale = float(facts.get("reward_scale") or 1.0)
        start_obs, start_actions = obs[starts], data[1][starts]
        q_own, _ = q_probe(states, start_obs, start_actions, jax.random.fold_in(key, 2))
        critic_start = np.asarray(q_own, np.float64) / scale

    online = _online_scores(run_dir, step)
    ref = facts.get("reference_scores")
    policies = []
    for j, slot in enumerate(slots):
        fqe_mean, fqe_se = mean_stderr(v_start[:, j])
        rows = [online.get((s, slot.role, slot.strength)) for s in seeds]
        if all(r is not None for r in rows):
            key_name = "normalized_score" if ref else "return_mean"
            score = mean_stderr([r[key_name] for r in rows])
            episodes = rows[0].get("episodes")
        else:
            score, episodes = None, None
        policies.append(
            {
                "policy": slot.role,
                "strength": slot.strength,
                "fqe_value": fqe_mean,
                "fqe_value_stderr": fqe_se,
                "fqe_value_per_seed": [float(v) for v in v_start[:, j]],
                "fqe_drift": drift[j],
                "fqe_converged": args.fqe.max_drift < 0
                or drift[j] is None
                or abs(drift[j]) <= args.fqe.max_drift,
                "critic_value": None if critic_start is None else float(critic_start[:, j].mean()),
                "online_score": None if score is None else score[0],
                "online_score_stderr": None if score is None else score[1],
                "online_episodes": episodes,
            }
        )
    best, reason = pick(policies)
    with_online = [p for p in policies if p["online_score"] is not None]
    corr = (
        rank_correlation(
            [p["fqe_value"] for p in with_online], [p["online_score"] for p in with_online]
        )
        if len(with_online) == len(policies)
        else None
    )
    online_best = (
        int(np.argmax([p["online_score"] for p in policies]))
        if len(with_online) == len(policies)
        else None
    )
    return {
        "run": str(run_dir),
        "algo": cfg.algo,
        "env_id": facts["env_id"],
        "dataset": cfg.run.dataset,
        "checkpoint_step": step,
        "seeds": seeds,
        "diverged_seeds": sorted(gone),
        "strength_name": agent.base.strength_name,
        "criterion": "highest FQE value at the dataset's episode-start states (mean over seeds) "
        "among the policies whose FQE estimate converged (|drift| <= max_drift)",
        "discount": discount,
        "start_states": int(starts.size),
        "fqe": asdict(args.fqe) | {"discount": discount},
        "fqe_seed": args.seed,
        "xla_threads": xla_threads(),  # FQE's numbers depend on it (mcep.cores)
        "fqe_final_td_loss": [float(x) for x in losses[-1]],
        # Every policy's FQE value (mean over seeds) after every chunk of updates; the last
        # ``averaged_chunks`` are averaged into fqe_value.
        "fqe_trace": {
            "updates": [min((i + 1) * CHUNK, args.fqe.steps) for i in range(len(trace))],
            "values": [[float(v) for v in trace[:, :, j].mean(axis=1)] for j in range(n_slots)],
            "averaged_chunks": n_avg,
        },
        "online_score_kind": None
        if not with_online
        else ("normalized_score" if ref else "return_mean"),
        "reference_scores": ref["source"] if ref else None,
        "policies": policies,
        "chosen": {"policy": policies[best]["policy"], "strength": policies[best]["strength"]},
        "chosen_because": reason,
        "online_best": None
        if online_best is None
        else {
            "policy": policies[online_best]["policy"],
            "strength": policies[online_best]["strength"],
        },
        "rank_correlation_fqe_vs_online": corr,
    }


def plot_trace(result: dict, path: Path) -> None:
    """FQE value against updates, one line per policy, the averaged window shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trace = result["fqe_trace"]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for p, values in zip(result["policies"], trace["values"], strict=True):
        label = f"{p['policy']} {result['strength_name']}={p['strength']:g}"
        ax.plot(trace["updates"], values, label=label)
    n = trace["averaged_chunks"]
    lo = trace["updates"][-n - 1] if n < len(trace["updates"]) else 0
    ax.axvspan(lo, trace["updates"][-1], color="0.9", zorder=0, label="averaged")
    ax.set_xlabel("FQE updates")
    ax.set_ylabel("FQE value at episode starts")
    ax.set_title(
        f"{result['algo']} on {result['env_id']}, step {result['checkpoint_step']}, "
        f"mean over {len(result['seeds'])} seed(s)",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def format_choice(result: dict) -> str:
    from mcep.report import format_table

    name = result["strength_name"]
    rows = []
    for p in result["policies"]:
        chosen = (
            p["policy"] == result["chosen"]["policy"]
            and p["strength"] == result["chosen"]["strength"]
        )
        online = (
            "-"
            if p["online_score"] is None
            else f"{p['online_score']:.1f} +- {p['online_score_stderr']:.1f}"
        )
        drift = "-" if p["fqe_drift"] is None else f"{100 * p['fqe_drift']:+.1f}%"
        if not p["fqe_converged"]:
            drift += " (not converged)"
        rows.append(
            [
                p["policy"],
                f"{p['strength']:g}",
                f"{p['fqe_value']:.1f} +- {p['fqe_value_stderr']:.1f}",
                drift,
                "-" if p["critic_value"] is None else f"{p['critic_value']:.1f}",
                online,
                "<- chosen" if chosen else "",
            ]
        )
    n = len(result["seeds"])
    kind = {"normalized_score": "normalized score", "return_mean": "return"}.get(
        result["online_score_kind"] or "", "online"
    )
    lines = [
        f"{result['run']} ({result['algo']}), checkpoint at step {result['checkpoint_step']}, "
        f"{result['env_id']}, {n} seed{'s' if n > 1 else ''}",
        f"FQE: {result['fqe']['steps']} updates per policy, discount {result['discount']:g}, "
        f"tau {result['fqe']['tau']:g}; value = mean discounted return from "
        f"{result['start_states']} episode-start states (environment reward units), averaged "
        f"over the last {result['fqe_trace']['averaged_chunks']} of "
        f"{len(result['fqe_trace']['updates'])} estimates; mean +- standard error over seeds",
        format_table(
            ["policy", name, "FQE value", "drift", "run critic Q", f"online {kind} (not used)", ""],
            rows,
        ),
    ]
    c = result["chosen"]
    lines.append(
        f"chosen offline: {c['policy']} {name}={c['strength']:g} ({result['chosen_because']})"
    )
    if result["online_best"] is not None:
        o, corr = result["online_best"], result["rank_correlation_fqe_vs_online"]
        lines.append(
            f"best online at this step: {o['policy']} {name}={o['strength']:g}; rank correlation "
            f"FQE vs online: {'-' if corr is None else format(corr, '.2f')}"
        )
        if result["reference_scores"]:
            lines.append(f"online scores normalized with {result['reference_scores']}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    from mcep.checkpoint import atomic_write_bytes

    args = tyro.cli(ChooseConfig, args=argv, prog="mcep choose")
    if not math.isfinite(args.fqe.lr) or args.fqe.lr <= 0:
        raise UserError(f"--fqe.lr must be positive, got {args.fqe.lr}")
    if not 0.0 < args.fqe.average_last <= 1.0:
        raise UserError(f"--fqe.average-last must be in (0, 1], got {args.fqe.average_last}")
    if not 0.0 < args.fqe.tau <= 1.0:
        raise UserError(f"--fqe.tau must be in (0, 1], got {args.fqe.tau}")
    result = choose(args)
    out = Path(args.out) if args.out else Path(args.run) / "choose.json"
    text = json.dumps(result, indent=1) + "\n"
    atomic_write_bytes(out, lambda f: f.write(text.encode()))
    if args.plot:
        plot_trace(result, out.with_suffix(".png"))
    if args.markdown:
        from mcep.report import write_made_by

        body = f"```\n{format_choice(result)}\n```\n"
        write_made_by(args.markdown, f"Offline choice for {args.run}", "mcep choose", argv, body)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_choice(result))
        print(f"written to {out}")
    return 0
