"""``mcep train``: the training loop, from a config to a run directory.

It is one user of the shared pieces: the compiled engine (:mod:`mcep.engine`), policy
evaluation (:mod:`mcep.policy_eval`) and the run directory (:mod:`mcep.rundir`). Every
``eval_every`` updates it evaluates every policy of every seed, writes the rows and a
checkpoint; ``--resume`` continues from the latest checkpoint with records identical to an
uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mcep.config import Q_BOUND_FACTOR, TrainConfig
from mcep.cores import cpu_kind, use_xla_threads, xla_threads
from mcep.engine import make_chunk_fn, prepare_data, schedule
from mcep.errors import UserError
from mcep.loggers import LoggedMetrics, check_available, make_loggers
from mcep.policy_eval import (
    Q_PROBE_STREAM,
    evaluate_states,
    make_policy_fn,
    make_q_probe_fn,
    q_probe_rows,
)
from mcep.rundir import MetricsLog, load_run_config, write_record


def initial_states(agent, keys, spec):
    """Every seed's initial state, stacked on a leading axis, from one jitted single-seed init
    (``keys``: one init key per seed): compiles much faster than a vmapped init, to the same
    values (the orthogonal initialiser is unbatched either way, mcep.nets)."""
    import jax

    init = jax.jit(agent.init, static_argnums=1)
    states = [init(k, spec) for k in keys]
    return jax.tree.map(lambda *xs: jax.numpy.stack(xs), *states)


def default_q_bound(cfg: TrainConfig, prepared) -> float:
    """Q_BOUND_FACTOR x the largest |Q| the data allows, max|r| / (1 - discount) in training
    reward units (0, no bound, for algorithms without a discount: BC)."""
    discount = getattr(cfg.params, "discount", None)
    if discount is None or not 0 <= discount < 1:
        return 0.0
    r_max = float(np.abs(prepared.arrays[2]).max()) if prepared.arrays[2].size else 0.0
    return Q_BOUND_FACTOR * max(r_max, 1e-3) / (1.0 - discount)


class Run:
    """Everything a training run needs, built from its config (fresh or resumed)."""

    def __init__(self, cfg: TrainConfig):
        import jax

        from mcep.algos.base import Spec
        from mcep.config import resolve, validate
        from mcep.data import load_dataset
        from mcep.envs import action_bound, env_family, make_env
        from mcep.envs.scores import reference_scores
        from mcep.registry import build_agent

        validate(cfg)
        opts = cfg.run
        self.dataset = load_dataset(opts.dataset)
        top_fraction = getattr(cfg.params, "top_fraction", None)  # bc-10
        if top_fraction is not None:
            from mcep.data.filters import top_fraction_episodes

            # Before the state statistics: bc-10 standardises with its own subset's.
            self.dataset = top_fraction_episodes(self.dataset, top_fraction)
        self.env_id = opts.env or self.dataset.env_id
        if not self.env_id:
            raise UserError(f"{opts.dataset}: the dataset names no environment; pass --env ENV_ID")
        env = make_env(self.env_id)
        obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
        bound = cfg.run.max_action
        if bound is None:
            bound = action_bound(env, self.env_id)
            cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, max_action=bound))
        env.close()
        if (obs_dim, act_dim) != (self.dataset.obs_dim, self.dataset.act_dim):
            raise UserError(
                f"{opts.dataset}: observations/actions are {self.dataset.obs_dim}/"
                f"{self.dataset.act_dim}-dimensional but {self.env_id} expects {obs_dim}/{act_dim}"
            )
        self.cfg = cfg = resolve(cfg, self.env_id, act_dim)
        self.agent = build_agent(cfg.algo, cfg.params)
        self.prepared = prepare_data(
            self.dataset,
            self.agent.base.uses_state_normalization,
            self.agent.base.scales_rewards,
            env_family(self.env_id),
        )
        if cfg.run.q_bound is None:
            run_opts = dataclasses.replace(cfg.run, q_bound=default_q_bound(cfg, self.prepared))
            self.cfg = cfg = dataclasses.replace(cfg, run=run_opts)
        ds = self.dataset
        self.dataset_facts = {  # run.json's; kept when device_data drops the dataset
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
        }
        self.ref = reference_scores(
            self.env_id, self.dataset.ref_min_score, self.dataset.ref_max_score
        )
        self.spec = Spec(obs_dim, act_dim, cfg.run.max_action)
        self.seeds = cfg.run.seeds
        roots = [jax.random.PRNGKey(s) for s in self.seeds]
        self.init_keys = jax.numpy.stack([jax.random.fold_in(k, 0) for k in roots])
        self.seed_keys = jax.numpy.stack([jax.random.fold_in(k, 1) for k in roots])
        self.eval_keys = [jax.random.fold_in(k, 2) for k in roots]
        self.out = Path(cfg.run.out)
        self.ckpt_dir = self.out / "checkpoints"
        self.q_probe = None  # set by train(): make_q_probe_fn(agent)

    def initial_states(self):
        return initial_states(self.agent, self.init_keys, self.spec)

    def device_data(self) -> tuple:
        """The training arrays, put on the device once. The host copies go (the dataset's and
        the standardised ones; a 2M-row Humanoid dataset would otherwise be held three times);
        the Q probe's rows are kept."""
        import jax

        host = list(self.prepared.arrays)
        idx = q_probe_rows(len(host[0]))
        self.probe_data = (host[0][idx], host[1][idx])
        self.dataset = None
        self.prepared = dataclasses.replace(self.prepared, arrays=())
        data = []
        for i in range(len(host)):  # one array at a time: at most one held twice
            data.append(jax.device_put(host[i]).block_until_ready())
            host[i] = None
        return tuple(data)

    def facts(self) -> dict:
        """What evaluating this run later needs without re-reading the dataset."""
        return {
            "env_id": self.env_id,
            # XLA's CPU thread pool: its size changes the numbers (mcep.cores); resume uses it.
            "xla_threads": xla_threads(),
            "cpu_kind": cpu_kind(),  # and the CPU's vector ISA: another kind rounds otherwise
            "obs_dim": self.spec.obs_dim,
            "act_dim": self.spec.act_dim,
            "action_bound": self.spec.max_action,  # the policies act in [-it, it]
            "reference_scores": None
            if self.ref is None
            else {"min": self.ref.min, "max": self.ref.max, "source": self.ref.source},
            "reward_scale": self.prepared.reward_scale,
            "dataset": self.dataset_facts,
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


class Diverged(UserError):
    """Some seeds of a run diverged; their records stop there, the other seeds' are complete."""

    exit_code = 3


def exceeds_phrase(q: float, bound: float) -> str:
    """ "|q_mean| Q exceeds the bound B", each to 3 significant digits, or to as many more as
    it takes for Q and B to read differently (7.1e+03 and 6.96e+03, but 6962 and 6961)."""
    for digits in range(3, 10):
        a, b = f"{q:.{digits}g}", f"{bound:.{digits}g}"
        if a != b:
            break
    return f"|q_mean| {a} exceeds the bound {b}"


class DivergenceGuard:
    """Marks a seed *diverged* when, in a chunk's per-step metrics, any value is not finite or
    the critic's mean Q leaves [-q_bound, q_bound] (q_bound 0: no bound).

    ``diverged`` maps seed -> {"step", "reason", "healthy_checkpoint"}: the first update after
    which it was caught, why, and the last checkpoint written before it (None: none yet). It is
    saved in every checkpoint, so a resumed run knows.
    """

    def __init__(self, seeds: tuple[int, ...], q_bound: float, diverged: dict | None = None):
        self.seeds = seeds
        self.q_bound = q_bound
        self.diverged: dict[int, dict] = {int(k): v for k, v in (diverged or {}).items()}

    def check(self, metrics: dict, start: int, length: int, healthy: int | None) -> list[dict]:
        """Event rows of the seeds that diverged in the chunk of ``length`` updates from
        ``start`` (metrics: name -> (length, seeds, ...))."""
        events = []
        for i, seed in enumerate(self.seeds):
            if seed in self.diverged:
                continue
            first: tuple[int, str] | None = None
            for name in sorted(metrics):
                values = np.asarray(metrics[name][:length, i], np.float64).reshape(length, -1)
                bad = ~np.isfinite(values).all(axis=1)
                why = f"{name} is not finite"
                if name == "q_mean" and self.q_bound > 0 and not bad.any():
                    bad = np.abs(values[:, 0]) > self.q_bound
                    if bad.any():
                        q = values[int(np.argmax(bad)), 0]
                        why = exceeds_phrase(abs(q), self.q_bound)
                if bad.any() and (first is None or int(np.argmax(bad)) < first[0]):
                    first = (int(np.argmax(bad)), why)
            if first is not None:
                step = start + first[0] + 1
                self.diverged[seed] = {
                    "step": step,
                    "reason": first[1],
                    "healthy_checkpoint": healthy,
                }
                events.append({"step": step, "seed": seed, "event": "diverged", "reason": first[1]})
        return events

    def healthy_rows(self, rows: list[dict]) -> list[dict]:
        return [r for r in rows if r["seed"] not in self.diverged]

    def kept_checkpoints(self) -> set[int]:
        return {d["healthy_checkpoint"] for d in self.diverged.values()} - {None}

    def message(self, out: Path) -> str:
        parts = []
        for seed, d in sorted(self.diverged.items()):
            kept = d["healthy_checkpoint"]
            where = f"last healthy checkpoint: step {kept}" if kept else "no healthy checkpoint"
            parts.append(f"seed {seed} at step {d['step']} ({d['reason']}; {where})")
        rest = len(self.seeds) - len(self.diverged)
        tail = f"the other {rest} seed(s) trained to the end" if rest else "no seed is left"
        return f"{out}: diverged: {'; '.join(parts)}; {tail}"


# A tanh-Gaussian whose pre-tanh mean is past this (median |mean| over a batch) deploys at the
# action bound in most dimensions, further out than any data action asks (tanh(10) is within
# 5e-9 of 1; Acme's likelihood scores an action beyond atanh(0.999) ~ 3.8 by its tail mass).
HEAD_SATURATED = 10.0


def saturated_heads(rows: list[dict], warned: set[int]) -> list[str]:
    """One warning per seed, the first time its logged ``head_mean_abs`` passes
    :data:`HEAD_SATURATED` (``warned``: the seeds already warned of, updated)."""
    found = []
    for r in rows:
        seed, head = r.get("seed"), r.get("head_mean_abs")
        if head is None or seed in warned or not head > HEAD_SATURATED:
            continue
        warned.add(seed)
        found.append(
            f"seed {seed}: the target policy's pre-tanh |mean| reached {head:.3g} (median over "
            f"a batch) by step {r['step']}: its deployed actions sit at the action bound; on "
            "observations of very different scales, --normalize-states keeps the head in range"
        )
    return found


def load_resume_point(run: Run, states):
    """(step, states, checkpoint meta) of the newest checkpoint that loads. A damaged one (cut
    short, corrupt) is renamed ``*.npz.damaged`` with a warning and the one before it is used;
    none at all that loads: an error (with no checkpoint at all: start from 0)."""
    import warnings

    from mcep import checkpoint as ckpt
    from mcep.errors import McepWarning

    found = ckpt.list_checkpoints(run.ckpt_dir)
    for step, path in reversed(found):
        try:
            tree, meta = ckpt.load(path, run.checkpoint_tree(states))
        except Exception as err:  # noqa: BLE001 - any unreadable file: zip, npz, JSON, shapes
            damaged = path.with_name(path.name + ".damaged")
            path.replace(damaged)
            warnings.warn(
                f"{path}: damaged checkpoint ({type(err).__name__}: {err}); moved to "
                f"{damaged.name}, resuming from the one before it",
                McepWarning,
                stacklevel=2,
            )
            continue
        return step, tree["agent"], meta
    if found:
        raise UserError(f"{run.ckpt_dir}: no checkpoint can be read; the run cannot resume")
    return 0, states, {}


def train(
    cfg: TrainConfig, resume: bool = False, progress: bool | None = None, force: bool = False
) -> Path:
    """Run (or continue) training as the run directory's only writer; returns it."""
    from mcep.rundir import RunClaim

    if resume:  # before Run starts JAX: continue on the XLA thread count the run used
        warn_unless_same_xla_threads(Path(cfg.run.out))
    run = Run(cfg)  # every check that needs no file of the run: nothing is written before
    check_available(run.cfg.run.logger)
    existed = run.out.exists()
    try:
        with RunClaim(run.out, force=force):
            return _train_claimed(run, resume, progress)
    except UserError as err:
        if not existed and not isinstance(err, Diverged):
            _remove_if_empty(run.out)
        raise


def warn_unless_same_xla_threads(out: Path) -> None:
    """Use the XLA thread count recorded in ``out``/run.json; warn if that cannot be done."""
    import json

    try:
        facts = json.loads((out / "run.json").read_text())
        recorded, kind = facts.get("xla_threads"), facts.get("cpu_kind")
    except (OSError, ValueError, AttributeError):
        return  # no record (a new run, or one from before mcep recorded it)
    warning = use_xla_threads(recorded, str(out))
    if warning:
        print(f"mcep: warning: {warning}", file=sys.stderr)
    if kind is not None and kind != cpu_kind():
        print(
            f"mcep: warning: {out} ran on a {kind} CPU and this one is {cpu_kind()}: the resumed "
            "run agrees with an uninterrupted one to rounding, not bit for bit",
            file=sys.stderr,
        )


def _remove_if_empty(directory: Path) -> None:
    try:
        directory.rmdir()
    except OSError:
        pass


def _train_claimed(run: Run, resume: bool, progress: bool | None) -> Path:
    from mcep import checkpoint as ckpt

    cfg, opts = run.cfg, run.cfg.run  # resolved
    out, agent = run.out, run.agent
    log = MetricsLog(out / "metrics.jsonl")
    if not resume and ((out / "metrics.jsonl").exists() or ckpt.list_checkpoints(run.ckpt_dir)):
        raise UserError(f"{out}: already holds a run; use --resume {out} or another --out")
    states = run.initial_states()
    window = TrainWindow()
    start, meta = 0, {}
    if resume:
        start, states, meta = load_resume_point(run, states)
        if start:
            window = TrainWindow.from_json(meta.get("window", {}))
            prev_steps = int(meta.get("steps", start))
            log.truncate_after(start)
            if start == prev_steps and start < opts.steps:
                # Extending a finished run: drop the final-step rows an uninterrupted longer
                # run would not have written.
                log.drop_rows(
                    lambda r: (
                        r["step"] == start
                        and (
                            ("policy" in r and start % opts.eval_every != 0)
                            or ("policy" not in r and start % opts.log_every != 0)
                        )
                    )
                )
        else:
            log.truncate_after(-1)
    guard = DivergenceGuard(run.seeds, opts.q_bound, meta.get("diverged"))
    write_record(out, cfg, run.facts())
    loggers = make_loggers(cfg, out, run.seeds, start)
    if not loggers:
        return _train_loop(run, log, states, window, guard, start, progress)
    names = [f"{agent.base.strength_name}_{s:g}" for s in agent.eval_strengths]
    logged = LoggedMetrics(log, loggers, names, start)
    try:
        return _train_loop(run, logged, states, window, guard, start, progress)
    finally:
        logged.close()


def _train_loop(run: Run, log, states, window, guard, start: int, progress: bool | None) -> Path:
    import jax

    from mcep.envs.scores import normalized_score

    opts = run.cfg.run
    out, agent = run.out, run.agent
    data = run.device_data()
    unit = math.gcd(opts.log_every, opts.eval_every)
    chunk_fn = make_chunk_fn(agent, opts.batch_size, unit)
    policy_fn = make_policy_fn(agent, run.prepared.obs_mean, run.prepared.obs_std)
    run.q_probe = make_q_probe_fn(agent)
    ref_label = run.ref.source if run.ref is not None else None
    show = opts.progress if progress is None else progress

    from tqdm import tqdm

    bar = tqdm(
        total=opts.steps,
        initial=start,
        unit="upd",
        disable=not show,
        file=sys.stderr,
        dynamic_ncols=True,
        desc=agent.name,
    )
    postfix: dict[str, str] = {}
    saturated: set[int] = set()  # seeds warned of a saturated policy head
    prev = start
    last_saved = start or None  # the newest checkpoint on disk (resumed from it, or none yet)
    for boundary in schedule(start, opts.steps, opts.log_every, opts.eval_every):
        if len(guard.diverged) == len(run.seeds):
            break  # nothing healthy left to train
        states, metrics = chunk_fn(states, run.seed_keys, np.int32(prev), np.int32(boundary), data)
        length = boundary - prev
        metrics = jax.tree.map(np.asarray, metrics)
        log.write(guard.check(metrics, prev, length, last_saved))
        due = np.asarray(agent.base.policy_update_due(np.arange(prev, boundary)), bool)
        window.add(metrics, length, due)
        if boundary % opts.log_every == 0 or boundary == opts.steps:
            rows = guard.healthy_rows(window.rows(boundary, run.seeds))
            log.write(rows)
            for warning in saturated_heads(rows, saturated):
                print(f"mcep: warning: {opts.out}: {warning}", file=sys.stderr)
            if boundary % opts.log_every == 0:
                window.clear()
        bar.update(length)
        prev = boundary
        if boundary % opts.eval_every == 0 or boundary == opts.steps:
            rows = evaluation_rows(run, states, policy_fn, boundary, normalized_score, ref_label)
            rows = guard.healthy_rows(rows)
            log.write(rows)
            for r in rows:
                if r["seed"] == run.seeds[0]:
                    key = "tgt" if r["policy"] == "target" else f"eval{r['strength']:g}"
                    val = r["normalized_score"]
                    postfix[key] = f"{val:.1f}" if val is not None else f"{r['return_mean']:.0f}"
            bar.set_postfix(postfix)
            save_checkpoint(run, states, boundary, window, guard)
            last_saved = boundary
    bar.close()
    if guard.diverged:
        raise Diverged(guard.message(out))
    return out


def evaluation_rows(run: Run, states, policy_fn, step: int, normalized_score, ref_label):
    import jax

    agent = run.agent
    # One key per evaluation, the same whatever happened before: resuming stays exact.
    key = jax.random.fold_in(run.eval_keys[0], step)
    returns = evaluate_states(
        agent, states, policy_fn, run.env_id, run.cfg.run.eval_episodes, seed=10_000, key=key
    )
    q_pi = q_gap = None
    probe = run.q_probe
    if probe is not None:
        obs, actions = run.probe_data
        q_pi, q_gap = (
            np.asarray(x)
            for x in probe(states, obs, actions, jax.random.fold_in(key, Q_PROBE_STREAM))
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


def save_checkpoint(run: Run, states, step: int, window: TrainWindow, guard) -> None:
    """Checkpoint at ``step``; older ones beyond --keep-checkpoints go, except the last healthy
    one of each diverged seed."""
    from mcep import checkpoint as ckpt

    path = ckpt.checkpoint_path(run.ckpt_dir, step)
    meta = {
        "step": step,
        "steps": run.cfg.run.steps,
        "seeds": list(run.seeds),
        "algo": run.cfg.algo,
        "window": window.to_json(),
        "diverged": {str(k): v for k, v in guard.diverged.items()},
    }
    ckpt.save(path, run.checkpoint_tree(states), meta)
    kept = guard.kept_checkpoints()
    for old_step, old in ckpt.list_checkpoints(run.ckpt_dir)[: -run.cfg.run.keep_checkpoints]:
        if old_step not in kept:
            old.unlink()


# ----------------------------------------------------------------------------------------------
# the command


@dataclass
class ResumeConfig:
    """Continue a killed run, or extend a finished one, from its latest checkpoint."""

    resume: str
    """Run directory to continue."""
    steps: int | None = None
    """New total number of updates (default: the run's own)."""
    progress: bool = True
    """Show a progress bar."""
    force: bool = False
    """Take over the run directory's claim even if it names a live process or another host
    (only when that process is known to be gone: two writers corrupt a run)."""


@dataclass
class FromConfig:
    """Train a new run with exactly the settings of a recorded one."""

    config: str
    """A run's config.json (every resolved setting; its dataset must still be there)."""
    out: str
    """Run directory of the new run (must not hold a run)."""
    progress: bool = True
    """Show a progress bar."""
    force: bool = False
    """Take over the run directory's claim even if it names a live process or another host
    (only when that process is known to be gone: two writers corrupt a run)."""


def usage() -> str:
    from mcep.registry import entries

    lines = [
        "usage: mcep train ALGO [OPTIONS]             train ALGO (its flags: mcep train ALGO -h)",
        "       mcep train --resume DIR [--steps M]   continue a killed run, or extend one",
        "       mcep train --config RUN/config.json --out NEW   re-create a recorded run",
        "",
        "A run directory has one writer: a second process is refused (--force takes over a",
        "claim whose process is gone; a dead one on this host is taken over by itself). A seed",
        "whose critic diverges (--q-bound) stops being recorded; the run then exits with 3.",
        "",
        "algorithms (X-mcep: X's target policy and critic, plus MCEP evaluation policies):",
    ]
    lines += [f"  {name:<11} {e.summary}" for name, e in entries().items()]
    return "\n".join(lines)


def _note_schedule_horizon(cfg: TrainConfig) -> None:
    """IQL/EQL: extending past the recorded cosine-decay horizon trains the actor at lr 0."""
    p = cfg.params
    if getattr(p, "actor_lr_decay", False) and p.decay_steps and cfg.run.steps > p.decay_steps:
        print(
            f"mcep: note: {cfg.algo}'s actor learning rate decays to 0 over its recorded "
            f"decay_steps {p.decay_steps}; past that step its policies no longer change (a fresh "
            f"--steps {cfg.run.steps} run would decay over {cfg.run.steps})",
            file=sys.stderr,
        )


def main(argv: list[str]) -> int:
    import tyro

    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    if any(a == "--resume" or a.startswith("--resume=") for a in argv):
        rc = tyro.cli(ResumeConfig, args=argv, prog="mcep train")
        cfg = load_run_config(rc.resume)
        run = dataclasses.replace(cfg.run, out=rc.resume)
        if rc.steps is not None:
            run = dataclasses.replace(run, steps=rc.steps)
        cfg = dataclasses.replace(cfg, run=run)
        _note_schedule_horizon(cfg)
        out = train(cfg, resume=True, progress=rc.progress, force=rc.force)
    elif any(a == "--config" or a.startswith("--config=") for a in argv):
        fc = tyro.cli(FromConfig, args=argv, prog="mcep train")
        from mcep.config import from_json
        from mcep.rundir import read_json

        cfg = from_json(read_json(Path(fc.config)), where=fc.config)
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=fc.out))
        out = train(cfg, progress=fc.progress, force=fc.force)
    elif argv[0].startswith("-"):
        if argv[0] == "--algo" or argv[0].startswith("--algo="):
            raise UserError("mcep train takes the algorithm as its first word: mcep train ALGO ...")
        raise UserError(
            f"{argv[0]}: expected an algorithm first (mcep train ALGO ...; mcep train --help)"
        )
    else:
        from mcep.config import parse_train

        force = "--force" in argv  # not a setting of the run: never recorded
        cfg = parse_train(argv[0], [a for a in argv[1:] if a != "--force"])
        out = train(cfg, force=force)
    print(f"run written to {out}")
    return 0
