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

from mcep.config import TrainConfig
from mcep.engine import make_chunk_fn, prepare_data, schedule
from mcep.errors import UserError
from mcep.policy_eval import (
    Q_PROBE_STREAM,
    evaluate_states,
    make_policy_fn,
    make_q_probe_fn,
    q_probe_rows,
)
from mcep.rundir import MetricsLog, load_run_config, write_record


class Run:
    """Everything a training run needs, built from its config (fresh or resumed)."""

    def __init__(self, cfg: TrainConfig):
        import jax

        from mcep.algos.base import Spec
        from mcep.config import resolve, validate
        from mcep.data import load_dataset
        from mcep.envs import env_family, make_env
        from mcep.envs.scores import reference_scores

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
        env.close()
        if (obs_dim, act_dim) != (self.dataset.obs_dim, self.dataset.act_dim):
            raise UserError(
                f"{opts.dataset}: observations/actions are {self.dataset.obs_dim}/"
                f"{self.dataset.act_dim}-dimensional but {self.env_id} expects {obs_dim}/{act_dim}"
            )
        self.cfg = cfg = resolve(cfg, self.env_id, act_dim)
        from mcep.registry import build_agent

        self.agent = build_agent(cfg.algo, cfg.params)
        self.prepared = prepare_data(
            self.dataset,
            self.agent.base.uses_state_normalization,
            self.agent.base.scales_rewards,
            env_family(self.env_id),
        )
        self.ref = reference_scores(
            self.env_id, self.dataset.ref_min_score, self.dataset.ref_max_score
        )
        self.spec = Spec(obs_dim, act_dim)
        self.seeds = cfg.run.seeds
        roots = [jax.random.PRNGKey(s) for s in self.seeds]
        self.init_keys = jax.numpy.stack([jax.random.fold_in(k, 0) for k in roots])
        self.seed_keys = jax.numpy.stack([jax.random.fold_in(k, 1) for k in roots])
        self.eval_keys = [jax.random.fold_in(k, 2) for k in roots]
        self.out = Path(cfg.run.out)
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


def train(cfg: TrainConfig, resume: bool = False, progress: bool | None = None) -> Path:
    """Run (or continue) training; returns the run directory."""
    import jax

    from mcep import checkpoint as ckpt
    from mcep.envs.scores import normalized_score

    run = Run(cfg)
    cfg, opts = run.cfg, run.cfg.run  # resolved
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
    write_record(out, cfg, run.facts())

    data = tuple(jax.device_put(a) for a in run.prepared.arrays)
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
    prev = start
    for boundary in schedule(start, opts.steps, opts.log_every, opts.eval_every):
        states, metrics = chunk_fn(states, run.seed_keys, np.int32(prev), np.int32(boundary), data)
        length = boundary - prev
        due = np.asarray(agent.base.policy_update_due(np.arange(prev, boundary)), bool)
        window.add(jax.tree.map(np.asarray, metrics), length, due)
        if boundary % opts.log_every == 0 or boundary == opts.steps:
            log.write(window.rows(boundary, run.seeds))
            if boundary % opts.log_every == 0:
                window.clear()
        bar.update(length)
        prev = boundary
        if boundary % opts.eval_every == 0 or boundary == opts.steps:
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
        agent, states, policy_fn, run.env_id, run.cfg.run.eval_episodes, seed=10_000, key=key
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
        "steps": run.cfg.run.steps,
        "seeds": list(run.seeds),
        "algo": run.cfg.algo,
        "window": window.to_json(),
    }
    ckpt.save(path, run.checkpoint_tree(states), meta)
    for _, old in ckpt.list_checkpoints(run.ckpt_dir)[: -max(run.cfg.run.keep_checkpoints, 1)]:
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


@dataclass
class FromConfig:
    """Train a new run with exactly the settings of a recorded one."""

    config: str
    """A run's config.json (every resolved setting; its dataset must still be there)."""
    out: str
    """Run directory of the new run (must not hold a run)."""
    progress: bool = True
    """Show a progress bar."""


def usage() -> str:
    from mcep.registry import entries

    lines = [
        "usage: mcep train ALGO [OPTIONS]             train ALGO (its flags: mcep train ALGO -h)",
        "       mcep train --resume DIR [--steps M]   continue a killed run, or extend one",
        "       mcep train --config RUN/config.json --out NEW   re-create a recorded run",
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
        out = train(cfg, resume=True, progress=rc.progress)
    elif any(a == "--config" or a.startswith("--config=") for a in argv):
        fc = tyro.cli(FromConfig, args=argv, prog="mcep train")
        from mcep.config import from_json
        from mcep.rundir import read_json

        cfg = from_json(read_json(Path(fc.config)), where=fc.config)
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, out=fc.out))
        out = train(cfg, progress=fc.progress)
    elif argv[0].startswith("-"):
        if argv[0] == "--algo" or argv[0].startswith("--algo="):
            raise UserError("mcep train takes the algorithm as its first word: mcep train ALGO ...")
        raise UserError(
            f"{argv[0]}: expected an algorithm first (mcep train ALGO ...; mcep train --help)"
        )
    else:
        from mcep.config import parse_train

        cfg = parse_train(argv[0], argv[1:])
        out = train(cfg)
    print(f"run written to {out}")
    return 0
