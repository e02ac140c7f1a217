"""`mcep data collect`: online SAC that keeps policy snapshots and its replay buffer.

Run directory::

    config.json                 the exact run config (resuming checks it)
    checkpoint/                 full state at an episode boundary: SAC pytree, numpy RNG
                                states, counters, the pending action (replaced atomically)
    buffer/rows_<a>_<b>.npz     replay rows [a, b): obs, actions, rewards, next obs, terminals,
                                timeouts, infos/qpos, infos/qvel, infos/action_log_probs
    policies/step_<k>.npz/json  actor snapshot every ``eval_every`` steps with its
                                deterministic evaluation return
    progress.jsonl              one line per evaluation (step, returns, steps/s)

Exact resume: full checkpoints are taken only at episode boundaries, where the next
episode's state is a function of the episode index alone (episode ``e`` is reset with a seed
derived from ``(seed, e)``). Everything else that drives the run - the SAC pytree with its
PRNG key, the two numpy Generators (random actions, batch indices) and the buffer - is saved,
so a resumed run repeats, bit for bit, what the killed one did after that checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from mcep.algos.sac import SACConfig
from mcep.collect.policies import EVAL_SEED_BASE, episode_returns, save_policy, write_json
from mcep.cores import use_xla_threads, xla_threads
from mcep.errors import UserError
from mcep.io_util import atomic_write_bytes

ROW_KEYS = (
    "observations",
    "actions",
    "rewards",
    "next_observations",
    "terminals",
    "timeouts",
    "infos/qpos",
    "infos/qvel",
    "infos/action_log_probs",
)
_ROWS_RE = re.compile(r"rows_(\d+)_(\d+)\.npz")


@dataclass
class CollectConfig:
    """Train SAC online on a Gymnasium env; keep policy snapshots and the replay buffer."""

    env_id: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV_ID")]
    """Gymnasium id, e.g. Hopper-v5."""
    out: Path
    """Run directory; an existing one is resumed from its last checkpoint."""
    steps: int = 1_000_000
    """Total environment steps (a resumed run may be given more than it was started with)."""
    seed: int = 0
    """Seed of everything: network init, exploration, batches, episode resets."""
    start_steps: int = 10_000
    """Uniform-random steps before learning starts (then one update per step)."""
    buffer_size: int = 1_000_000
    """Replay capacity (oldest rows overwritten beyond it; all rows stay on disk)."""
    eval_every: int = 10_000
    """Save the actor and evaluate it deterministically every this many steps."""
    eval_episodes: int = 10
    """Episodes per deterministic evaluation."""
    checkpoint_every: int = 10_000
    """Full checkpoint at the first episode end after every this many steps."""
    sac: SACConfig = field(default_factory=SACConfig)
    """SAC hyper-parameters."""
    progress: bool = True
    """Show a progress bar (steps/s, recent returns)."""
    export: Path | None = None
    """After training, write medium.* and expert.* into EXPORT/<env-slug>/ (e.g. the package's
    src/mcep/assets/policies); expert only once the run has reached --steps."""
    export_only: bool = False
    """Do not train: only export from the snapshots the run already has."""
    expert_return: float | None = None
    """Return that defines medium (medium_fraction of it) before the run has finished;
    default: the final snapshot's evaluation return."""
    expert_step: int | None = None
    """Export the snapshot at this step as expert instead of the final one (before the run
    has finished it is marked provisional in its .json)."""
    medium_fraction: float = 1 / 3
    """Medium = first snapshot whose deterministic return reaches this fraction of expert's."""
    ref_episodes: int = 100
    """Episodes for the exported policies' measured returns and reference scores."""

    def run_fields(self) -> dict[str, Any]:
        """The fields that define the run (must match to resume; ``steps`` may grow)."""
        d = dataclasses.asdict(self)
        for k in ("out", "steps", "progress", "export", "export_only", "expert_return"):
            d.pop(k)
        for k in ("expert_step", "medium_fraction", "ref_episodes"):
            d.pop(k)
        d["sac"]["hidden"] = list(d["sac"]["hidden"])
        return d


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of training episode ``episode``: a pure function of (seed, episode)."""
    return int(np.random.SeedSequence([seed, 7, episode]).generate_state(1)[0])


class Buffer:
    """Replay rows in numpy: a ring for sampling plus the rows not yet written to disk."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity = capacity
        shapes = {
            "observations": ((obs_dim,), np.float32),
            "actions": ((act_dim,), np.float32),
            "rewards": ((), np.float32),
            "next_observations": ((obs_dim,), np.float32),
            "terminals": ((), np.float32),
        }
        self.ring = {k: np.zeros((capacity, *s), d) for k, (s, d) in shapes.items()}
        self.total = 0  # rows ever added
        self.pending: dict[str, list] = {k: [] for k in ROW_KEYS}
        self.pending_start = 0

    def add(self, row: dict[str, Any]) -> None:
        i = self.total % self.capacity
        for k in self.ring:
            self.ring[k][i] = row[k]
        for k in ROW_KEYS:
            self.pending[k].append(row[k])
        self.total += 1

    def sample_indices(
        self, rng: np.random.Generator, batch_size: int, ahead: int = 0
    ) -> np.ndarray:
        """Uniform batch indices into the ring as it will be once ``ahead`` more rows are added
        (the same draw from ``rng`` as sampling after those adds)."""
        return rng.integers(0, min(self.total + ahead, self.capacity), size=batch_size)

    def holds_next_slot(self, idx: np.ndarray) -> bool:
        """Whether ``idx`` reads the slot that the next :meth:`add` writes."""
        return bool((idx == self.total % self.capacity).any())

    def gather(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """The batch at ``idx`` (fresh arrays: JAX may read them after this returns)."""
        return {k: v[idx] for k, v in self.ring.items()}

    def flush(self, directory: Path) -> None:
        """Write the pending rows as ``rows_<start>_<end>.npz`` (atomic) and clear them."""
        if self.total == self.pending_start:
            return
        directory.mkdir(parents=True, exist_ok=True)
        name = f"rows_{self.pending_start:09d}_{self.total:09d}.npz"
        arrays = {k.replace("/", "."): np.asarray(v) for k, v in self.pending.items()}
        atomic_write_bytes(directory / name, lambda f: np.savez(f, **arrays))
        self.pending = {k: [] for k in ROW_KEYS}
        self.pending_start = self.total

    def load(self, directory: Path, upto: int) -> None:
        """Refill from disk rows [0, upto); delete row files past ``upto``."""
        for start, end, path in row_files(directory):
            if start >= upto:
                path.unlink()
                continue
            if end > upto:
                raise UserError(f"{path}: rows run past the checkpoint at step {upto}")
            with np.load(path) as f:
                rows = {k: f[k.replace("/", ".")] for k in self.ring}
            lo = max(start, upto - self.capacity)
            idx = np.arange(lo, end) % self.capacity
            for k, v in rows.items():
                self.ring[k][idx] = v[lo - start :]
        self.total = self.pending_start = upto


def row_files(directory: Path) -> list[tuple[int, int, Path]]:
    out = []
    if directory.is_dir():
        for p in directory.iterdir():
            m = _ROWS_RE.fullmatch(p.name)
            if m:
                out.append((int(m.group(1)), int(m.group(2)), p))
    return sorted(out)


def read_rows(run_dir: Path, upto: int) -> dict[str, np.ndarray]:
    """Replay rows [0, upto) of a run, concatenated (keys as in :data:`ROW_KEYS`)."""
    files = [(a, b, p) for a, b, p in row_files(Path(run_dir) / "buffer") if a < upto]
    have = 0
    parts: dict[str, list] = {k: [] for k in ROW_KEYS}
    for a, b, p in files:
        if a != have:
            raise UserError(f"{p}: expected replay rows to start at {have}, found {a}")
        with np.load(p) as f:
            for k in ROW_KEYS:
                parts[k].append(f[k.replace("/", ".")][: upto - a])
        have = b
    if have < upto:
        raise UserError(f"{run_dir}: replay rows end at step {have}; need {upto}")
    return {k: np.concatenate(v) for k, v in parts.items()}


def list_snapshots(run_dir: Path) -> list[dict[str, Any]]:
    """Info of every policy snapshot of a run, by step."""
    out = []
    pdir = Path(run_dir) / "policies"
    if pdir.is_dir():
        for p in sorted(pdir.glob("step_*.json")):
            out.append(json.loads(p.read_text()))
    return sorted(out, key=lambda d: d["training_step"])


# ---------------------------------------------------------------- checkpoint


def _save_checkpoint(run: Path, state, meta: dict, pending_action: np.ndarray) -> None:
    from flax import serialization

    new, cur, old = run / "checkpoint.new", run / "checkpoint", run / "checkpoint.old"
    shutil.rmtree(new, ignore_errors=True)
    new.mkdir()
    (new / "state.msgpack").write_bytes(serialization.to_bytes(state))
    np.save(new / "pending_action.npy", pending_action)
    (new / "meta.json").write_text(json.dumps(meta))
    if cur.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(cur, old)
    os.replace(new, cur)
    shutil.rmtree(old, ignore_errors=True)


def _find_checkpoint(run: Path) -> Path | None:
    for name in ("checkpoint", "checkpoint.old"):  # .old survives a kill between renames
        if (run / name / "meta.json").exists():
            return run / name
    return None


def _truncate_progress(path: Path, step: int) -> None:
    """Drop progress lines past ``step`` (a resumed run writes them again)."""
    if path.exists():
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
        keep = [ln for ln in lines if json.loads(ln)["step"] <= step]
        path.write_text("".join(ln + "\n" for ln in keep))


# ---------------------------------------------------------------- the loop


def _check_config(cfg: CollectConfig) -> int | None:
    """Refuse a resume with other settings; return the run's recorded XLA thread count."""
    path = cfg.out / "config.json"
    if not path.exists():
        return None
    saved = json.loads(path.read_text())
    threads = saved.pop("xla_threads", None)  # not a setting: put back by train_sac
    mine = json.loads(json.dumps(cfg.run_fields()))
    diff = [k for k in sorted(set(saved) | set(mine)) if saved.get(k) != mine.get(k)]
    if diff:
        detail = ", ".join(f"{k}={saved.get(k)!r} (given {mine.get(k)!r})" for k in diff)
        raise UserError(
            f"{path}: run was started with {detail}; pass the same flags or a new --out"
        )
    return threads


def _on_host(act_out) -> tuple[np.ndarray, np.float32]:
    """``[*action, log_prob]`` on the device -> ``(action, log_prob)`` on the host."""
    out = np.asarray(act_out)
    return out[:-1], out[-1]


def train_sac(cfg: CollectConfig, stop_at: int | None = None) -> dict[str, Any]:
    """Run (or resume) SAC until ``cfg.steps``; return a summary. ``stop_at`` stops early
    at that step without a final save (used by tests to simulate a kill)."""
    import jax
    from flax import serialization
    from tqdm import tqdm

    from mcep.algos import sac as S
    from mcep.envs import make_env

    if min(cfg.steps, cfg.eval_every, cfg.checkpoint_every, cfg.start_steps) <= 0:
        raise UserError(
            "--steps, --start-steps, --eval-every and --checkpoint-every must be positive"
        )
    run = Path(cfg.out)
    run.mkdir(parents=True, exist_ok=True)
    # XLA's CPU thread count changes the numbers (mcep.cores): a resumed run keeps its own.
    warning = use_xla_threads(_check_config(cfg), str(run))
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    write_json(run / "config.json", {**cfg.run_fields(), "xla_threads": xla_threads()})

    env = make_env(cfg.env_id)
    low = env.action_space.low.astype(np.float32)
    high = env.action_space.high.astype(np.float32)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(low.shape[0])
    data = getattr(env.unwrapped, "data", None)
    uniform_logp = np.float32(-np.sum(np.log(high - low)))

    sac = S.make_sac(cfg.sac, obs_dim, low, high)
    update, act = S.compile_update(sac), S.compile_act(sac)
    state = S.init(sac, jax.random.PRNGKey(cfg.seed))
    buffer = Buffer(cfg.buffer_size, obs_dim, act_dim)
    act_rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 1]))
    batch_rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 2]))
    t, episode, returns = 0, 0, []
    # the next step's action and its log-density: on the host (pending, pending_logp) or,
    # right after an update, still on the device as one array [*action, log_prob] (act_out)
    pending = np.zeros(act_dim, np.float32)
    pending_logp = None
    act_out = None

    ckpt = _find_checkpoint(run)
    if ckpt is not None:
        meta = json.loads((ckpt / "meta.json").read_text())
        state = serialization.from_bytes(state, (ckpt / "state.msgpack").read_bytes())
        act_rng.bit_generator.state = meta["act_rng"]
        batch_rng.bit_generator.state = meta["batch_rng"]
        t, episode, returns = meta["step"], meta["episode"], meta["returns"]
        pending = np.load(ckpt / "pending_action.npy")
        pending_logp = None if meta["pending_logp"] is None else np.float32(meta["pending_logp"])
        buffer.load(run / "buffer", t)
        _truncate_progress(run / "progress.jsonl", t)
    else:
        for _, _, p in row_files(run / "buffer"):
            p.unlink()
        _truncate_progress(run / "progress.jsonl", 0)
    next_ckpt = (t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
    if t >= cfg.steps:
        env.close()
        return _summary(cfg, t, returns)

    def qpos_qvel():
        if data is None:
            return np.zeros(0), np.zeros(0)
        return data.qpos.copy(), data.qvel.copy()

    eval_env_returns = lambda policy: episode_returns(
        cfg.env_id, policy.act, cfg.eval_episodes, EVAL_SEED_BASE
    )

    obs, _ = env.reset(seed=episode_seed(cfg.seed, episode))
    obs = np.asarray(obs, np.float32)
    ep_ret, ep_len = 0.0, 0
    recent = deque((r for _, r, _ in returns[-10:]), maxlen=10)
    last_eval = None
    bar = tqdm(
        total=cfg.steps,
        initial=t,
        disable=not cfg.progress,
        unit="step",
        mininterval=1.0 if sys.stderr.isatty() else 30.0,
        dynamic_ncols=True,
        file=sys.stderr,
    )
    t0, t_start = time.perf_counter(), t
    stop = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    while t < stop:
        # One update per step once learning has started, on a batch drawn after this step's
        # row is added. The draw only needs the row count, so it is made first; when the batch
        # does not read the slot this step writes (all but ~batch_size/rows of the steps), the
        # update is dispatched now, before this step's action is even read: XLA queues it
        # right behind the previous action and computes it on its own threads while this
        # thread steps the env and stores the row (JAX dispatch is asynchronous). Same draws,
        # same batches, same computations: only the host's order of work changes.
        learns = t + 1 >= cfg.start_steps
        updated = False
        if learns:
            idx = buffer.sample_indices(batch_rng, cfg.sac.batch_size, ahead=1)
            if not buffer.holds_next_slot(idx):
                state, _ = update(state, buffer.gather(idx))
                updated = True
        if t < cfg.start_steps:
            action = act_rng.uniform(low, high).astype(np.float32)
            logp = uniform_logp
        else:
            if act_out is not None:  # the one device-to-host read of the step
                (pending, pending_logp), act_out = _on_host(act_out), None
            action, logp = pending, pending_logp
        qpos, qvel = qpos_qvel()
        next_obs, reward, term, trunc, _ = env.step(action)
        next_obs = np.asarray(next_obs, np.float32)
        buffer.add(
            {
                "observations": obs,
                "actions": action,
                "rewards": np.float32(reward),
                "next_observations": next_obs,
                "terminals": np.float32(term),
                "timeouts": bool(trunc and not term),
                "infos/qpos": qpos,
                "infos/qvel": qvel,
                "infos/action_log_probs": np.float32(logp),
            }
        )
        t += 1
        ep_ret, ep_len = ep_ret + float(reward), ep_len + 1
        done = term or trunc
        if done:
            returns.append((t, ep_ret, ep_len))
            recent.append(ep_ret)
            episode += 1
            obs, _ = env.reset(seed=episode_seed(cfg.seed, episode))
            obs = np.asarray(obs, np.float32)
            ep_ret, ep_len = 0.0, 0
        else:
            obs = next_obs
        if learns:
            if not updated:  # the batch reads the new row: update only now
                state, _ = update(state, buffer.gather(idx))
            # the next action, from the updated actor; read at the next step (or checkpoint)
            key, act_out = act(state.actor, state.key, obs)
            state = state._replace(key=key)
        if t % cfg.eval_every == 0 or t == cfg.steps:
            arrays = S.actor_arrays(state.actor)
            policy = S.NumpyPolicy(arrays, low, high)
            rets, lens = eval_env_returns(policy)
            last_eval = float(rets.mean())
            sps = (t - t_start) / (time.perf_counter() - t0)
            info = {
                "env_id": cfg.env_id,
                "algorithm": "SAC",
                "training_step": t,
                "eval_return_mean": last_eval,
                "eval_return_std": float(rets.std()),
                "eval_returns": rets.tolist(),
                "eval_lengths": lens.tolist(),
                "eval_episodes": cfg.eval_episodes,
                "eval_seed_base": EVAL_SEED_BASE,
                "eval_mode": "deterministic (tanh of the mean)",
                "action_low": low.tolist(),
                "action_high": high.tolist(),
                "obs_dim": obs_dim,
                "run_config": cfg.run_fields(),
                "xla_threads": xla_threads(),
            }
            save_policy(run / "policies" / f"step_{t:09d}", arrays, info)
            line = {
                "step": t,
                "eval_return": last_eval,
                "eval_std": float(rets.std()),
                "train_return_recent": float(np.mean(recent)) if recent else None,
                "episodes": episode,
                "steps_per_s": round(sps, 1),
                "alpha": float(np.exp(np.asarray(state.log_alpha))),
                "time": time.time(),
            }
            with open(run / "progress.jsonl", "a") as f:
                f.write(json.dumps(line) + "\n")
            bar.write(
                f"step {t}: eval {last_eval:.1f} +- {rets.std():.1f}, "
                f"train {line['train_return_recent']}, {sps:.0f} steps/s"
            )
        if done and t >= next_ckpt:
            if act_out is not None:
                (pending, pending_logp), act_out = _on_host(act_out), None
            buffer.flush(run / "buffer")
            meta = {
                "step": t,
                "episode": episode,
                "returns": returns,
                "act_rng": act_rng.bit_generator.state,
                "batch_rng": batch_rng.bit_generator.state,
                "pending_logp": None if pending_logp is None else float(pending_logp),
                "time": time.time(),
            }
            _save_checkpoint(run, state, meta, pending)
            next_ckpt = (t // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        bar.update(1)
        if t % 200 == 0:
            elapsed = time.perf_counter() - t0
            bar.set_postfix(
                sps=f"{(t - t_start) / max(elapsed, 1e-9):.0f}",
                ret=f"{np.mean(recent):.0f}" if recent else "-",
                eval=f"{last_eval:.0f}" if last_eval is not None else "-",
                refresh=False,
            )
    bar.close()
    env.close()
    if stop_at is None or stop_at >= cfg.steps:
        buffer.flush(run / "buffer")  # the tail past the last checkpoint, for replay datasets
    return _summary(cfg, t, returns, state=state)


def _summary(cfg: CollectConfig, t: int, returns: list, state=None) -> dict[str, Any]:
    snaps = list_snapshots(cfg.out)
    return {
        "step": t,
        "episodes": len(returns),
        "recent_return": float(np.mean([r for _, r, _ in returns[-10:]])) if returns else None,
        "last_eval": snaps[-1]["eval_return_mean"] if snaps else None,
        "state": state,
    }


# ---------------------------------------------------------------- export


def export_policies(cfg: CollectConfig) -> list[Path]:
    """Pick the medium and (once finished) expert snapshots and write them to ``cfg.export``.

    Expert = the snapshot at ``cfg.steps`` (the final policy, as D4RL). Medium = the first
    snapshot whose deterministic evaluation return reaches ``medium_fraction`` of the
    expert's return (or of ``expert_return`` when given). Each exported ``.json`` gets the
    policy's deterministic return over ``ref_episodes`` episodes (``policy_return``) and the
    expert's also ``ref_min_score`` / ``ref_max_score``.
    """
    from mcep.collect.policies import (
        deterministic_reference,
        env_slug,
        load_policy,
        numpy_policy,
        random_reference,
    )

    assert cfg.export is not None
    snaps = list_snapshots(cfg.out)
    if not snaps:
        raise UserError(f"{cfg.out}: no policy snapshots yet (policies/step_*.json)")
    finished = snaps[-1]["training_step"] >= cfg.steps
    final = snaps[-1] if finished else None
    provisional = False
    if cfg.expert_step is not None:
        final = next((s for s in snaps if s["training_step"] == cfg.expert_step), None)
        if final is None:
            raise UserError(f"{cfg.out}: no snapshot at step {cfg.expert_step} (--expert-step)")
        provisional = not finished
    target = cfg.expert_return
    if target is None:
        if final is None:
            raise UserError(
                f"{cfg.out}: run is at step {snaps[-1]['training_step']} of {cfg.steps}; "
                "pass --expert-return R to pick a medium policy before it finishes"
            )
        target = final["eval_return_mean"]
    threshold = cfg.medium_fraction * target
    medium = next((s for s in snaps if s["eval_return_mean"] >= threshold), None)
    dest = Path(cfg.export) / env_slug(cfg.env_id)
    written = []
    picks = [("medium", medium)] + ([("expert", final)] if final is not None else [])
    rule = {
        "medium": f"first snapshot with deterministic eval return >= {cfg.medium_fraction:.4f}"
        f" x {target:.1f} = {threshold:.1f}"
        + (" (expert_return given)" if cfg.expert_return is not None else " (expert eval return)"),
        "expert": f"final SAC policy at step {cfg.steps}"
        if cfg.expert_step is None
        else f"snapshot at step {cfg.expert_step} chosen with --expert-step"
        + (
            f" (PROVISIONAL: the run had not reached its {cfg.steps} steps; to be replaced)"
            if provisional
            else ""
        ),
    }
    for role, snap in picks:
        if snap is None:
            print(f"no snapshot reaches {threshold:.1f} yet: no {role} policy exported")
            continue
        stem = Path(cfg.out) / "policies" / f"step_{snap['training_step']:09d}"
        arrays, info = load_policy(stem)
        rets = deterministic_reference(cfg.env_id, numpy_policy(arrays, info), cfg.ref_episodes)
        info.update(
            role=role,
            selection=rule[role],
            medium_threshold=threshold,
            policy_return=rets,
            policy_return_episodes=cfg.ref_episodes,
            policy_return_mode="deterministic, episode i reset with ref_seed + i",
        )
        # medium is provisional too while its threshold does not come from the final expert
        info["provisional"] = provisional or (role == "medium" and cfg.expert_return is not None)
        if role == "expert":
            info.update(
                ref_max_score=rets,
                ref_min_score=random_reference(cfg.env_id, cfg.ref_episodes),
                ref_episodes=cfg.ref_episodes,
            )
        from mcep.collect.policies import REF_SEED, save_policy

        info["ref_seed"] = REF_SEED
        info.pop("weights_sha256", None)
        save_policy(dest / role, arrays, info)
        written.append(dest / role)
        print(f"{dest / role}.npz: step {snap['training_step']}, return {rets:.1f} ({role})")
    return written
