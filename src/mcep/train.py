"""The training loop: compiled chunks of updates, evaluation, logging, checkpoint and resume.

Updates run as ``jit(lax.scan(update))`` chunks with every seed vmapped in one program; the
dataset lives on the device once and batches are sampled inside the compiled loop. Each seed's
randomness is ``fold_in(seed_key, step)``, so a run resumed from a checkpoint continues exactly.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import numpy as np

from mcep.algos.awac import AWACConfig
from mcep.algos.bc import BCConfig
from mcep.algos.cql import CQLConfig
from mcep.algos.crr import CRRConfig
from mcep.algos.dql import DQLConfig
from mcep.algos.eql import EQLConfig
from mcep.algos.iql import IQLConfig
from mcep.algos.td3bc import TD3BCConfig
from mcep.checkpoint import atomic_write_bytes
from mcep.errors import UserError

REWARD_SCALED_FAMILIES = ("hopper", "halfcheetah", "walker2d")


@dataclass
class TrainConfig:
    """Train an offline RL agent on a dataset and evaluate every policy in its environment."""

    algo: str = "td3bc-mcep"
    """Algorithm. With MCEP variants (X-mcep = the MCEP plug-in around base X): td3bc, awac,
    dql, iql, eql, crr. Without: cql, bc, and bc-10 (BC on the top --bc-top-fraction
    episodes)."""
    dataset: str = ""
    """D4RL HDF5 file, Minari dataset directory, or Minari dataset id."""
    env: str | None = None
    """Gymnasium environment to evaluate in (default: the dataset's own env id)."""
    steps: int = 1_000_000
    """Total number of gradient updates."""
    seed: int = 0
    """Random seed (ignored when --seeds is given)."""
    seeds: tuple[int, ...] | None = None
    """Several seeds, trained vectorised in one process."""
    eval_every: int = 5000
    """Evaluate every policy (and checkpoint) every this many updates, and at the end."""
    eval_episodes: int = 10
    """Episodes per policy per evaluation."""
    out: str = "runs/train"
    """Run directory: config.json, metrics.jsonl, checkpoints/."""
    batch_size: int = 256
    """Transitions per update."""
    log_every: int = 1000
    """Write a training row (means over the last updates) every this many updates."""
    keep_checkpoints: int = 2
    """How many of the latest checkpoints to keep (one is written at every evaluation)."""
    alpha_target: float | None = None
    """TD3BC: alpha of the target policy (default 2.5)."""
    alpha_eval: tuple[float, ...] | None = None
    """TD3BC-MCEP: alpha of each evaluation policy, all trained at once (default 10)."""
    lambda_target: float | None = None
    """AWAC: lambda of the target policy's advantage weights (default 1.0)."""
    lambda_eval: tuple[float, ...] | None = None
    """AWAC-MCEP: lambda of each evaluation policy, all trained at once (default 0.6)."""
    eta_target: float | None = None
    """DQL: eta, the Q-term weight of the target policy (default 1.0)."""
    eta_eval: tuple[float, ...] | None = None
    """DQL-MCEP: eta of each evaluation policy, all trained at once (default 2.5)."""
    cql_min_q_weight: float | None = None
    """CQL: alpha, the weight of the conservative (min-Q) term in the critic loss (default
    5.0, the official Gym-MuJoCo value). CQL has no MCEP variant: its actor is unconstrained."""
    crr_beta_target: float | None = None
    """CRR: beta, the temperature of the target policy's weights exp(A / beta) (default 1.0;
    smaller = milder)."""
    crr_beta_eval: tuple[float, ...] | None = None
    """CRR-MCEP: beta of each evaluation policy, all trained at once (default 0.6)."""
    beta_target: float | None = None
    """IQL / EQL: beta, the inverse temperature of the target policy's AWR weights
    exp(beta * (Q - V)) (default 3.0 for both, the official locomotion configs; larger =
    milder)."""
    beta_eval: tuple[float, ...] | None = None
    """IQL-MCEP / EQL-MCEP: beta of each evaluation policy, all trained at once (default 10.0
    for both, our choice)."""
    bc_top_fraction: float = 0.1
    """bc-10: train on this fraction of the dataset's episodes, those with the highest returns."""
    eval_actor_lr: float | None = None
    """Learning rate of the evaluation policies (default: the base's actor lr)."""
    reward_scale: bool = True
    """Hopper/HalfCheetah/Walker2d: r * 1000 / (max - min episode return), as the authors' code
    for TD3BC and AWAC and the official IQL and EQL code (DQL and BC never scale)."""
    progress: bool = True
    """Show a progress bar."""
    td3bc: TD3BCConfig = field(default_factory=TD3BCConfig)
    """TD3BC hyper-parameters (used by td3bc and td3bc-mcep)."""
    awac: AWACConfig = field(default_factory=AWACConfig)
    """AWAC hyper-parameters (used by awac and awac-mcep)."""
    dql: DQLConfig = field(default_factory=DQLConfig)
    """Diffusion-QL hyper-parameters (used by dql and dql-mcep)."""
    cql: CQLConfig = field(default_factory=CQLConfig)
    """CQL hyper-parameters (used by cql)."""
    crr: CRRConfig = field(default_factory=CRRConfig)
    """CRR hyper-parameters (used by crr and crr-mcep)."""
    bc: BCConfig = field(default_factory=BCConfig)
    """BC hyper-parameters (used by bc and bc-10)."""
    iql: IQLConfig = field(default_factory=IQLConfig)
    """IQL hyper-parameters (used by iql and iql-mcep)."""
    eql: EQLConfig = field(default_factory=EQLConfig)
    """Extreme Q-learning (X-QL) hyper-parameters (used by eql and eql-mcep)."""

    @property
    def seed_list(self) -> tuple[int, ...]:
        return tuple(self.seeds) if self.seeds else (self.seed,)


@dataclass
class ResumeConfig:
    """Continue a killed run, or extend a finished one, from its latest checkpoint."""

    resume: str
    """Run directory to continue."""
    steps: int | None = None
    """New total number of updates (default: the run's own)."""
    progress: bool = True
    """Show a progress bar."""


def config_to_json(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def _dataclass_from_json(cls: type, d: dict) -> Any:
    """``cls`` from its ``dataclasses.asdict`` JSON: nested dataclass fields are rebuilt, lists
    become tuples again (every sequence field of these configs is a tuple), keys ``cls`` does
    not know are dropped and missing ones take their defaults (runs older than a field)."""
    hints = get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in d:
            continue
        value = d[f.name]
        if dataclasses.is_dataclass(hints[f.name]) and isinstance(value, dict):
            value = _dataclass_from_json(hints[f.name], value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return cls(**kwargs)


def config_from_json(d: dict) -> TrainConfig:
    return _dataclass_from_json(TrainConfig, d)


# ----------------------------------------------------------------------------------------------
# data preparation


@dataclass
class Prepared:
    arrays: tuple[np.ndarray, ...]  # observations, actions, rewards, next_observations, dones
    obs_mean: np.ndarray
    obs_std: np.ndarray
    reward_scale: float


def prepare_data(dataset, normalize_states: bool, scale_rewards: bool, family: str | None):
    obs, next_obs = dataset.observations, dataset.next_observations
    if normalize_states:
        mean = obs.mean(axis=0).astype(np.float32)
        std = (obs.std(axis=0) + 1e-3).astype(np.float32)
    else:
        mean = np.zeros(obs.shape[1], np.float32)
        std = np.ones(obs.shape[1], np.float32)
    scale = 1.0
    if scale_rewards and family in REWARD_SCALED_FAMILIES and dataset.num_episodes > 0:
        spread = float(dataset.episode_returns.max() - dataset.episode_returns.min())
        if spread > 0:
            scale = 1000.0 / spread
    arrays = (
        ((obs - mean) / std).astype(np.float32),
        dataset.actions.astype(np.float32),
        (dataset.rewards * scale).astype(np.float32),
        ((next_obs - mean) / std).astype(np.float32),
        dataset.dones.astype(np.float32),
    )
    return Prepared(arrays, mean, std, scale)


# ----------------------------------------------------------------------------------------------
# compiled chunks


def make_chunk_fn(agent, batch_size: int, length: int):
    """jit(f)(states, seed_keys, start, end, data) -> (states, per-step metrics).

    Always a scan of ``length`` steps; steps at or past ``end`` are skipped by a ``lax.cond``.
    Every chunk of a run, including a short last one, is therefore the same compiled program,
    which is what makes a resumed or extended run bitwise equal to an uninterrupted one (scans
    of different lengths are not bitwise equal on CPU).
    """
    import jax
    import jax.numpy as jnp

    from mcep.algos.base import Batch

    def one_seed(state, seed_key, step, data):
        n = data[0].shape[0]
        k_sample, k_update = jax.random.split(jax.random.fold_in(seed_key, step))
        idx = jax.random.randint(k_sample, (batch_size,), 0, n)
        batch = Batch(*(x[idx] for x in data))
        return agent.update(state, batch, k_update, step)

    def body(carry, step):
        states, seed_keys, data, end = carry

        def run(states):
            return jax.vmap(one_seed, in_axes=(0, 0, None, None))(states, seed_keys, step, data)

        def skip(states):
            shapes = jax.eval_shape(run, states)[1]
            return states, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        states, metrics = jax.lax.cond(step < end, run, skip, states)
        return (states, seed_keys, data, end), metrics

    def chunk(states, seed_keys, start, end, data):
        steps = start + jnp.arange(length, dtype=jnp.int32)
        (states, *_), metrics = jax.lax.scan(body, (states, seed_keys, data, end), steps)
        return states, metrics  # per-step metrics, (length, seeds, ...)

    return jax.jit(chunk)


def schedule(start: int, steps: int, log_every: int, eval_every: int) -> list[int]:
    """Chunk boundaries after ``start``: multiples of gcd(log_every, eval_every), and ``steps``."""
    unit = math.gcd(log_every, eval_every)
    points = list(range((start // unit + 1) * unit, steps, unit))
    return [*points, steps] if steps > start else []


# ----------------------------------------------------------------------------------------------
# evaluation


def make_policy_fn(agent, obs_mean, obs_std):
    """jit(f)(stacked deploy params (P,...), obs (P, E, obs_dim), key) -> actions (P, E, A)."""
    import jax

    mean, std = jax.numpy.asarray(obs_mean), jax.numpy.asarray(obs_std)

    def act_all(params, obs, key):
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(agent.base.act)(params, (obs - mean) / std, keys)

    return jax.jit(act_all)


Q_PROBE_ROWS = 2048  # dataset states behind the Q diagnostics of every evaluation
Q_PROBE_STREAM = 0x0A9  # fold-in constant: the probe's key never touches the returns' key


def q_probe_rows(n: int, size: int = Q_PROBE_ROWS) -> np.ndarray:
    """Fixed, evenly spaced dataset rows (the same at every evaluation and on resume)."""
    return np.unique(np.linspace(0, n - 1, min(size, n)).astype(np.int64))


def make_q_probe_fn(agent):
    """jit(f)(states (S, ...), obs (B, obs_dim), actions (B, A), key) -> (q_pi, q_gap), both
    (S, P): per seed and policy slot, the mean over the probe states of the critic's
    pessimistic value Q(s, pi(s)) and of Q(s, pi(s)) - Q(s, a_data) (the paper's Q difference
    between policy and data actions, appendix "Estimated Q values"). None without a critic.

    ``obs`` are already standardised like the training data; values are in the (possibly
    scaled) reward units the critic was trained on.
    """
    import jax

    base = agent.base
    if base.q_value is None or base.critic_params is None:
        return None

    def one_seed(state, obs, actions, key):
        critic = base.critic_params(state.base)
        deploy = agent.deploy_params(state)  # leading slot axis
        q_data = base.q_value(critic, obs, actions)
        n_slots = jax.tree.leaves(deploy)[0].shape[0]

        def slot(params, k):
            return base.q_value(critic, obs, base.act(params, obs, k))

        q_pi = jax.vmap(slot)(deploy, jax.random.split(key, n_slots))  # (P, B)
        return q_pi.mean(axis=-1), (q_pi - q_data[None]).mean(axis=-1)

    def probe(states, obs, actions, key):
        n_seeds = jax.tree.leaves(states)[0].shape[0]
        keys = jax.random.split(key, n_seeds)
        return jax.vmap(one_seed, in_axes=(0, None, None, 0))(states, obs, actions, keys)

    return jax.jit(probe)


def evaluate_states(agent, states, policy_fn, env_id, episodes, seed, key, deploy=None):
    """Returns (S, 1+K, E) of every seed's every policy, all episodes stepped together.

    ``deploy(state)`` -> what ``policy_fn`` takes per slot, stacked on a leading slot axis
    (default ``agent.deploy_params``; ``mcep.selection.selection_params`` adds the critic).
    """
    import jax

    from mcep.rollout import evaluate_policies

    params = jax.vmap(deploy or agent.deploy_params)(states)
    n_seeds, n_slots = jax.tree.leaves(params)[0].shape[:2]
    flat = jax.tree.map(lambda x: x.reshape((n_seeds * n_slots, *x.shape[2:])), params)
    calls = [0]

    def act(obs):
        calls[0] += 1
        return np.asarray(policy_fn(flat, obs, jax.random.fold_in(key, calls[0])))

    result = evaluate_policies(env_id, act, n_seeds * n_slots, episodes, seed)
    returns = np.asarray(getattr(result, "returns", result))
    return returns.reshape(n_seeds, n_slots, episodes)


# ----------------------------------------------------------------------------------------------
# the run


class Run:
    """Everything a training run needs, built from its config (fresh or resumed)."""

    def __init__(self, cfg: TrainConfig):
        import jax

        from mcep.algos.base import Spec
        from mcep.data import load_dataset
        from mcep.envs import env_family, make_env
        from mcep.envs.scores import reference_scores
        from mcep.registry import build_agent

        self.cfg = cfg
        if not cfg.dataset:
            raise UserError("--dataset is required (a D4RL .hdf5 file, Minari directory or id)")
        for name in ("steps", "eval_every", "eval_episodes", "batch_size", "log_every"):
            if getattr(cfg, name) <= 0:
                raise UserError(
                    f"--{name.replace('_', '-')} must be positive, got {getattr(cfg, name)}"
                )
        if len(set(cfg.seed_list)) != len(cfg.seed_list):
            raise UserError(f"--seeds {' '.join(map(str, cfg.seed_list))}: seeds must differ")
        self.agent = build_agent(cfg.algo, cfg)
        top_fraction = cfg.bc_top_fraction if self.agent.base.name == "bc-10" else None
        if top_fraction is not None and not 0.0 < top_fraction <= 1.0:
            raise UserError(f"--bc-top-fraction must be in (0, 1], got {top_fraction}")
        self.dataset = load_dataset(cfg.dataset)
        if top_fraction is not None:
            from mcep.data.filters import top_fraction_episodes

            # Before the state statistics: bc-10 standardises with its own subset's.
            self.dataset = top_fraction_episodes(self.dataset, top_fraction)
        self.env_id = cfg.env or self.dataset.env_id
        if not self.env_id:
            raise UserError(f"{cfg.dataset}: the dataset names no environment; pass --env ENV_ID")
        env = make_env(self.env_id)
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        env.close()
        if (obs_dim, act_dim) != (self.dataset.obs_dim, self.dataset.act_dim):
            raise UserError(
                f"{cfg.dataset}: observations/actions are {self.dataset.obs_dim}/"
                f"{self.dataset.act_dim}-dimensional but {self.env_id} expects {obs_dim}/{act_dim}"
            )
        family = env_family(self.env_id)
        self.prepared = prepare_data(
            self.dataset,
            self.agent.base.uses_state_normalization,
            cfg.reward_scale and self.agent.base.scales_rewards,
            family,
        )
        self.ref = reference_scores(
            self.env_id, self.dataset.ref_min_score, self.dataset.ref_max_score
        )
        self.spec = Spec(obs_dim, act_dim)
        self.seeds = cfg.seed_list
        roots = [jax.random.PRNGKey(s) for s in self.seeds]
        self.init_keys = jax.numpy.stack([jax.random.fold_in(k, 0) for k in roots])
        self.seed_keys = jax.numpy.stack([jax.random.fold_in(k, 1) for k in roots])
        self.eval_keys = [jax.random.fold_in(k, 2) for k in roots]
        self.out = Path(cfg.out)
        self.ckpt_dir = self.out / "checkpoints"
        self.q_probe = None  # set by train(): make_q_probe_fn(agent)

    def initial_states(self):
        import jax

        # One jitted single-seed init, stacked: compiles much faster than a vmapped init.
        init = jax.jit(self.agent.init, static_argnums=1)
        states = [init(k, self.spec) for k in self.init_keys]
        return jax.tree.map(lambda *xs: jax.numpy.stack(xs), *states)

    def facts(self) -> dict:
        """What evaluating this run later needs without re-reading the dataset."""
        ds = self.dataset
        return {
            "env_id": self.env_id,
            "obs_dim": self.spec.obs_dim,
            "act_dim": self.spec.act_dim,
            "reference_scores": None
            if self.ref is None
            else {"min": self.ref.min, "max": self.ref.max, "source": self.ref.source},
            "reward_scale": self.prepared.reward_scale,
            "dataset": {
                "source": ds.source,
                "transitions": len(ds),
                "episodes": ds.num_episodes,
                "return_mean": float(ds.episode_returns.mean()) if ds.num_episodes else None,
                # bc-10: what the top-fraction filter kept (the numbers above are after it).
                **{
                    k: ds.metadata[k]
                    for k in ("top_fraction", "episodes_before_filter")
                    if k in ds.metadata
                },
            },
            "slots": [list(s) for s in self.agent.slots],
        }

    def checkpoint_tree(self, states):
        return {
            "agent": states,
            "obs_mean": self.prepared.obs_mean,
            "obs_std": self.prepared.obs_std,
        }


class TrainWindow:
    """Per-step training metrics since the last training row (saved in every checkpoint).

    Rows are means over the whole window computed on the host, so a run stopped mid-window
    and resumed writes exactly the row an uninterrupted run writes.
    """

    def __init__(self, parts: dict[str, list[np.ndarray]] | None = None):
        self.parts: dict[str, list[np.ndarray]] = parts or {}

    def add(self, metrics: dict[str, np.ndarray], length: int, due: np.ndarray) -> None:
        for name, values in metrics.items():
            values = values[:length]
            if name.endswith("actor_loss"):  # only steps that took a policy step
                values = values[due]
            self.parts.setdefault(name, []).append(values)

    def clear(self) -> None:
        self.parts = {}

    def rows(self, step: int, seeds: tuple[int, ...]) -> list[dict]:
        means = {}
        for name, parts in self.parts.items():
            values = np.concatenate(parts).astype(np.float64)
            means[name] = values.mean(axis=0) if len(values) else None
        rows = []
        for i, seed in enumerate(seeds):
            row: dict[str, Any] = {"step": step, "seed": seed}
            for name in ("critic_loss", "actor_loss", "q_mean", *sorted(means)):
                if name in row or name not in means:
                    continue
                m = means[name]
                row[name] = None if m is None else np.asarray(m[i]).tolist()
            rows.append(row)
        return rows

    def to_json(self) -> dict:
        out = {}
        for name, parts in self.parts.items():
            arr = np.concatenate(parts)
            out[name] = {"shape": list(arr.shape), "values": arr.ravel().tolist()}
        return out

    @classmethod
    def from_json(cls, d: dict) -> TrainWindow:
        return cls(
            {
                name: [np.asarray(v["values"], np.float32).reshape(v["shape"])]
                for name, v in d.items()
            }
        )


def _jsonable(x: Any) -> Any:
    return float(x) if isinstance(x, np.floating | float) else x


class MetricsLog:
    """metrics.jsonl, appended line by line and flushed, truncatable to a step on resume."""

    def __init__(self, path: Path):
        self.path = path

    def truncate_after(self, step: int) -> None:
        self.drop_rows(lambda r: r["step"] > step)

    def drop_rows(self, predicate) -> None:
        if not self.path.exists():
            return
        keep = []
        for ln in self.path.read_text().splitlines():
            try:
                row = json.loads(ln)
            except json.JSONDecodeError:  # a line cut short by a kill
                continue
            if not predicate(row):
                keep.append(ln + "\n")
        keep = "".join(keep)
        atomic_write_bytes(self.path, lambda f: f.write(keep.encode()))

    def write(self, rows: list[dict]) -> None:
        with self.path.open("a") as f:
            for row in rows:
                f.write(json.dumps({k: _jsonable(v) for k, v in row.items()}) + "\n")
            f.flush()


def train(cfg: TrainConfig, resume: bool = False, progress: bool | None = None) -> Path:
    """Run (or continue) training; returns the run directory."""
    import jax

    from mcep import checkpoint as ckpt
    from mcep.envs.scores import normalized_score

    run = Run(cfg)
    out, agent = run.out, run.agent
    log = MetricsLog(out / "metrics.jsonl")
    if not resume and ((out / "metrics.jsonl").exists() or ckpt.list_checkpoints(run.ckpt_dir)):
        raise UserError(f"{out}: already holds a run; use --resume {out} or another --out")
    states = run.initial_states()
    window = TrainWindow()
    start = 0
    if resume:
        found = ckpt.list_checkpoints(run.ckpt_dir)
        if found:
            start, path = found[-1]
            tree, meta = ckpt.load(path, run.checkpoint_tree(states))
            states = tree["agent"]
            window = TrainWindow.from_json(meta.get("window", {}))
            prev_steps = int(meta.get("steps", start))
            log.truncate_after(start)
            if start == prev_steps and start < cfg.steps:
                # Extending a finished run: drop the final-step rows an uninterrupted longer
                # run would not have written.
                log.drop_rows(
                    lambda r: (
                        r["step"] == start
                        and (
                            ("policy" in r and start % cfg.eval_every != 0)
                            or ("policy" not in r and start % cfg.log_every != 0)
                        )
                    )
                )
        else:
            log.truncate_after(-1)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(
        json.dumps(config_to_json(cfg), indent=2, sort_keys=True) + "\n"
    )
    (out / "run.json").write_text(json.dumps(run.facts(), indent=2, sort_keys=True) + "\n")

    data = tuple(jax.device_put(a) for a in run.prepared.arrays)
    unit = math.gcd(cfg.log_every, cfg.eval_every)
    chunk_fn = make_chunk_fn(agent, cfg.batch_size, unit)
    policy_fn = make_policy_fn(agent, run.prepared.obs_mean, run.prepared.obs_std)
    run.q_probe = make_q_probe_fn(agent)
    ref_label = run.ref.source if run.ref is not None else None
    show = cfg.progress if progress is None else progress

    from tqdm import tqdm

    bar = tqdm(
        total=cfg.steps,
        initial=start,
        unit="upd",
        disable=not show,
        file=sys.stderr,
        dynamic_ncols=True,
        desc=agent.name,
    )
    postfix: dict[str, str] = {}
    prev = start
    for boundary in schedule(start, cfg.steps, cfg.log_every, cfg.eval_every):
        states, metrics = chunk_fn(states, run.seed_keys, np.int32(prev), np.int32(boundary), data)
        length = boundary - prev
        due = np.asarray(agent.base.policy_update_due(np.arange(prev, boundary)), bool)
        window.add(jax.tree.map(np.asarray, metrics), length, due)
        if boundary % cfg.log_every == 0 or boundary == cfg.steps:
            log.write(window.rows(boundary, run.seeds))
            if boundary % cfg.log_every == 0:
                window.clear()
        bar.update(length)
        prev = boundary
        if boundary % cfg.eval_every == 0 or boundary == cfg.steps:
            rows = evaluation_rows(run, states, policy_fn, boundary, normalized_score, ref_label)
            log.write(rows)
            for r in rows:
                if r["seed"] == run.seeds[0]:
                    key = "tgt" if r["policy"] == "target" else f"eval{r['strength']:g}"
                    val = r["normalized_score"]
                    postfix[key] = f"{val:.1f}" if val is not None else f"{r['return_mean']:.0f}"
            bar.set_postfix(postfix)
            save_checkpoint(run, states, boundary, window)
    bar.close()
    return out


def evaluation_rows(run: Run, states, policy_fn, step: int, normalized_score, ref_label):
    import jax

    agent = run.agent
    # One key per evaluation, the same whatever happened before: resuming stays exact.
    key = jax.random.fold_in(run.eval_keys[0], step)
    returns = evaluate_states(
        agent, states, policy_fn, run.env_id, run.cfg.eval_episodes, seed=10_000, key=key
    )
    q_pi = q_gap = None
    probe = run.q_probe
    if probe is not None:
        obs, actions = run.prepared.arrays[0], run.prepared.arrays[1]
        idx = q_probe_rows(len(obs))
        q_pi, q_gap = (
            np.asarray(x)
            for x in probe(states, obs[idx], actions[idx], jax.random.fold_in(key, Q_PROBE_STREAM))
        )
    rows = []
    for i, seed in enumerate(run.seeds):
        for j, slot in enumerate(agent.slots):
            r = returns[i, j]
            score = normalized_score(float(r.mean()), run.ref)
            rows.append(
                {
                    "step": step,
                    "seed": seed,
                    "policy": slot.role,
                    "strength": slot.strength,
                    "strength_name": agent.base.strength_name,
                    "return_mean": float(r.mean()),
                    "return_std": float(r.std()),
                    "normalized_score": None if score is None else float(score),
                    "reference_scores": ref_label,
                    "episodes": int(r.shape[0]),
                    "env_id": run.env_id,
                    # the critic's value of this policy's actions on Q_PROBE_ROWS dataset
                    # states, and its gap to the data actions' value (training reward units)
                    "q_policy": None if q_pi is None else float(q_pi[i, j]),
                    "q_gap": None if q_gap is None else float(q_gap[i, j]),
                }
            )
    return rows


def save_checkpoint(run: Run, states, step: int, window: TrainWindow) -> None:
    from mcep import checkpoint as ckpt

    path = ckpt.checkpoint_path(run.ckpt_dir, step)
    meta = {
        "step": step,
        "steps": run.cfg.steps,
        "seeds": list(run.seeds),
        "algo": run.cfg.algo,
        "window": window.to_json(),
    }
    ckpt.save(path, run.checkpoint_tree(states), meta)
    for _, old in ckpt.list_checkpoints(run.ckpt_dir)[: -max(run.cfg.keep_checkpoints, 1)]:
        old.unlink()


def load_run_config(directory: str | Path) -> TrainConfig:
    path = Path(directory) / "config.json"
    if not path.is_file():
        raise UserError(f"{directory}: not a run directory (no config.json)")
    try:
        return config_from_json(json.loads(path.read_text()))
    except (json.JSONDecodeError, TypeError, KeyError) as err:
        raise UserError(f"{path}: unreadable run config ({err})") from None


def main(argv: list[str]) -> int:
    import tyro

    if any(a == "--resume" or a.startswith("--resume=") for a in argv):
        rc = tyro.cli(ResumeConfig, args=argv, prog="mcep train")
        cfg = load_run_config(rc.resume)
        cfg.out = rc.resume
        if rc.steps is not None:
            cfg.steps = rc.steps
        out = train(cfg, resume=True, progress=rc.progress)
    else:
        cfg = tyro.cli(TrainConfig, args=argv, prog="mcep train")
        out = train(cfg)
    print(f"run written to {out}")
    return 0
