"""`mcep data make NAME`: the D4RL locomotion recipes on Gymnasium MuJoCo v5.

- random: uniform-random actions.
- medium: stochastic actions of the committed medium policy (the first SAC snapshot whose
  deterministic return reached about 1/3 of the expert's).
- medium-replay: the SAC run's replay buffer up to the medium snapshot (remade by re-running
  the deterministic SAC training, or read from a local ``mcep data collect`` run).
- expert: stochastic actions of the committed final SAC policy.
- medium-expert: medium cut at its last complete episode, then expert (both ``size`` rows,
  with the same seeds as the stand-alone datasets, so about 2x ``size`` rows as in D4RL).

Every random draw comes from numpy Generators seeded from (seed, recipe part), episodes are
reset with seeds drawn from them, and the policies run in numpy float32, so the same name and
seed give byte-identical arrays on machines of the same kind.
"""

from __future__ import annotations

import dataclasses
import os
import re
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from mcep.collect.policies import (
    ASSETS,
    REF_SEED,
    arrays_sha256,
    deterministic_reference,
    env_slug,
    load_policy,
    numpy_policy,
    random_reference,
    write_json,
)
from mcep.cores import use_xla_threads, xla_threads
from mcep.data.episodes import flagged_episode_bounds
from mcep.errors import UserError

ENVS = {
    "hopper": "Hopper-v5",
    "halfcheetah": "HalfCheetah-v5",
    "walker2d": "Walker2d-v5",
    "humanoid": "Humanoid-v5",
}
KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")
_NAME_RE = re.compile(
    r"(hopper|halfcheetah|walker2d|humanoid)-(random|medium-replay|medium-expert|medium|expert)-v5"
)
# seed-stream tags of the recipe parts (medium and expert keep theirs inside medium-expert)
_TAGS = {"random": 1, "medium": 2, "expert": 3}
DEFAULT_SIZE = 1_000_000
DEFAULT_CACHE = Path(os.environ.get("MCEP_CACHE_DIR", Path.home() / ".cache" / "mcep"))


def parse_name(name: str) -> tuple[str, str]:
    """``"hopper-medium-v5"`` -> ``("Hopper-v5", "medium")``."""
    m = _NAME_RE.fullmatch(name)
    if not m:
        raise UserError(
            f"unknown dataset name {name!r}; expected "
            "{hopper,halfcheetah,walker2d,humanoid}-{" + ",".join(KINDS) + "}-v5"
        )
    return ENVS[m.group(1)], m.group(2)


def collect_hint(env_id: str) -> str:
    slug = env_slug(env_id).split("-")[0]
    return (
        f"make it with `mcep data collect {env_id} --steps 1000000 --out runs/collect/{slug}` "
        f"then `mcep data collect {env_id} --out runs/collect/{slug} --export-only "
        f"--export {ASSETS}`"
    )


def policy_stem(env_id: str, role: str, policies: Path | None = None) -> Path:
    return Path(policies or ASSETS) / env_slug(env_id) / role


def require_policy(env_id: str, role: str, policies: Path | None = None):
    stem = policy_stem(env_id, role, policies)
    for path in (stem.with_suffix(".npz"), stem.with_suffix(".json")):
        if not path.exists():
            raise UserError(f"policy file {path} is missing; {collect_hint(env_id)}")
    arrays, info = load_policy(stem)
    if info.get("provisional"):
        print(f"warning: {stem}.npz is provisional: {info.get('selection')}", file=sys.stderr)
    return arrays, info


# ---------------------------------------------------------------- reference scores


def ref_min_score(env_id: str, episodes: int = 100, policies: Path | None = None) -> float:
    """Uniform-random mean return, cached in ``<policies>/<env>/random.json``."""
    path = policy_stem(env_id, "random", policies).with_suffix(".json")
    if path.exists():
        import json

        info = json.loads(path.read_text())
        if info.get("ref_episodes") == episodes and info.get("ref_seed") == REF_SEED:
            return float(info["ref_min_score"])
    return random_reference(env_id, episodes)


def ref_max_score(env_id: str, episodes: int = 100, policies: Path | None = None):
    """Expert deterministic mean return (cached in expert.json); None without an expert."""
    stem = policy_stem(env_id, "expert", policies)
    if not stem.with_suffix(".npz").exists():
        return None
    arrays, info = load_policy(stem)
    if info.get("ref_episodes") == episodes and "ref_max_score" in info:
        return float(info["ref_max_score"])
    return deterministic_reference(env_id, numpy_policy(arrays, info), episodes)


def expert_is_provisional(env_id: str, policies: Path | None = None) -> bool:
    js = policy_stem(env_id, "expert", policies).with_suffix(".json")
    if not js.exists():
        return False
    import json

    return bool(json.loads(js.read_text()).get("provisional"))


# ---------------------------------------------------------------- rollouts


def rollout_rows(
    env_id: str,
    policy=None,
    size: int = DEFAULT_SIZE,
    seed: int = 0,
    tag: int = 0,
    progress: bool = False,
    desc: str = "",
) -> dict[str, np.ndarray]:
    """``size`` transitions in the D4RL layout from consecutive seeded episodes.

    ``policy`` is a :class:`~mcep.algos.sac.NumpyPolicy` whose actions are *sampled*
    (stochastic, as D4RL); ``None`` means uniform-random actions. The last episode is cut at
    ``size`` rows with neither flag set, as in D4RL.
    """
    from tqdm import tqdm

    from mcep.envs import make_env

    env = make_env(env_id)
    low = env.action_space.low.astype(np.float32)
    high = env.action_space.high.astype(np.float32)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(low.shape[0])
    data = env.unwrapped.data
    nq, nv = data.qpos.shape[0], data.qvel.shape[0]
    reset_ss, noise_ss = np.random.SeedSequence([seed, tag]).spawn(2)
    reset_rng, noise_rng = np.random.default_rng(reset_ss), np.random.default_rng(noise_ss)
    out = {
        "observations": np.zeros((size, obs_dim), np.float32),
        "actions": np.zeros((size, act_dim), np.float32),
        "rewards": np.zeros(size, np.float32),
        "terminals": np.zeros(size, bool),
        "timeouts": np.zeros(size, bool),
        "next_observations": np.zeros((size, obs_dim), np.float32),
        "infos/qpos": np.zeros((size, nq), np.float64),
        "infos/qvel": np.zeros((size, nv), np.float64),
        "infos/action_log_probs": np.zeros(size, np.float32),
    }
    uniform_logp = np.float32(-np.sum(np.log(high - low)))
    obs = None
    bar = tqdm(total=size, desc=desc, disable=not progress, unit="step", mininterval=1.0)
    for i in range(size):
        if obs is None:
            obs, _ = env.reset(seed=int(reset_rng.integers(2**31)))
            obs = np.asarray(obs, np.float32)
        out["infos/qpos"][i] = data.qpos
        out["infos/qvel"][i] = data.qvel
        if policy is None:
            act, logp = noise_rng.uniform(low, high).astype(np.float32), uniform_logp
        else:
            eps = noise_rng.standard_normal(act_dim, dtype=np.float32)
            act, logp = policy.sample(obs, eps)
        nxt, r, term, trunc, _ = env.step(act)
        nxt = np.asarray(nxt, np.float32)
        out["observations"][i], out["actions"][i], out["rewards"][i] = obs, act, r
        out["terminals"][i], out["timeouts"][i] = term, trunc and not term
        out["next_observations"][i], out["infos/action_log_probs"][i] = nxt, logp
        obs = None if (term or trunc) else nxt
        if i % 1000 == 999:
            bar.update(1000)
    bar.close()
    env.close()
    return out


def cut_at_last_episode(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    ends = np.flatnonzero(rows["terminals"] | rows["timeouts"])
    n = int(ends[-1]) + 1 if ends.size else 0
    return {k: v[:n] for k, v in rows.items()}


def episodes_of(rows: dict[str, np.ndarray]) -> list[tuple[int, int]]:
    """(start, end) of every episode; a trailing unfinished run counts as one."""
    starts, stops = flagged_episode_bounds(rows["terminals"] | rows["timeouts"])
    return list(zip(starts.tolist(), stops.tolist(), strict=True))


# ---------------------------------------------------------------- datasets


@dataclass
class MadeDataset:
    """A made dataset in memory: D4RL arrays, file attributes and metadata."""

    name: str
    arrays: dict[str, np.ndarray]
    attrs: dict[str, Any]
    metadata: dict[str, Any]

    def __len__(self) -> int:
        return int(self.arrays["observations"].shape[0])

    @property
    def episode_returns(self) -> np.ndarray:
        r = self.arrays["rewards"].astype(np.float64)
        return np.array([r[a:b].sum() for a, b in episodes_of(self.arrays)])

    def write_d4rl(self, path: str | os.PathLike) -> str:
        from mcep.data import write_d4rl

        return write_d4rl(path, self.arrays, self.attrs, self.metadata)

    def to_dataset(self):
        """The :class:`mcep.data.Dataset` view, exactly as the loader reads the file."""
        from mcep.data import load_d4rl

        with tempfile.TemporaryDirectory() as tmp:
            ds = load_d4rl(self.write_d4rl(Path(tmp) / f"{self.name}.hdf5"))
        return dataclasses.replace(ds, source=f"mcep.collect.make_dataset({self.name!r})")

    def episodes(self) -> list[dict[str, Any]]:
        """Minari-style episodes: T+1 observations; a cut last episode counts as truncated."""
        a = self.arrays
        out = []
        for s, e in episodes_of(a):
            trunc = a["timeouts"][s:e].copy()
            if not (a["terminals"][e - 1] or trunc[-1]):
                trunc[-1] = True
            out.append(
                {
                    "observations": np.concatenate(
                        [a["observations"][s:e], a["next_observations"][e - 1 : e]]
                    ),
                    "actions": a["actions"][s:e],
                    "rewards": a["rewards"][s:e],
                    "terminations": a["terminals"][s:e],
                    "truncations": trunc,
                }
            )
        return out

    def write_minari(self, root: str | os.PathLike | None = None, overwrite: bool = True) -> str:
        from mcep.data import write_minari

        meta = {k: v for k, v in self.metadata.items() if k != "policy_weights"}
        meta.update({k: v for k, v in self.attrs.items() if not k.startswith("ref_")})
        return write_minari(
            minari_id(self.name),
            self.episodes(),
            self.attrs["env_id"],
            root,
            ref_min_score=self.attrs.get("ref_min_score"),
            ref_max_score=self.attrs.get("ref_max_score"),
            metadata=meta,
            algorithm_name=str(self.metadata.get("algorithm")),
            description=f"{self.name}: the D4RL recipe on {self.attrs['env_id']} (mcep)",
            overwrite=overwrite,
        )


def minari_id(name: str) -> str:
    """``"hopper-medium-v5"`` -> ``"mcep/hopper-medium-v5"``."""
    return f"mcep/{name}"


def _policy_meta(arrays: dict[str, np.ndarray], info: dict[str, Any]) -> dict[str, Any]:
    return {
        "policy": f"{env_slug(info['env_id'])}/{info.get('role', '?')} (SAC actor, "
        f"step {info['training_step']}, sha256 {info['weights_sha256'][:12]})",
        "training_step": int(info["training_step"]),
        "policy_return": float(info.get("policy_return", info["eval_return_mean"])),
        "policy_weights": {k.replace("/", "."): v for k, v in arrays.items()},
        "policy_sha256": info["weights_sha256"],
    }


def _replay_rows(env_id: str, info: dict[str, Any], run: Path | None, progress: bool):
    """Replay rows [0, medium step) of the SAC run behind the medium policy."""
    from mcep.algos.sac import SACConfig
    from mcep.collect.sac_run import CollectConfig, read_rows, row_files, train_sac

    step = int(info["training_step"])
    rc = dict(info["run_config"])
    run = Path(run) if run else DEFAULT_CACHE / "collect" / f"{env_slug(env_id)}-seed{rc['seed']}"
    have = max((b for _, b, _ in row_files(run / "buffer")), default=0)
    if have < step:
        # The SAC re-run reproduces the original only on its XLA thread count (mcep.cores).
        warning = use_xla_threads(info.get("xla_threads"), f"the SAC run behind {env_id}")
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
        print(
            f"re-running SAC on {env_id} to step {step} in {run} to rebuild its replay buffer "
            f"(~{step / 150 / 60:.0f} min at ~150 steps/s; resumable)",
            file=sys.stderr,
        )
        sac = SACConfig(**{**rc.pop("sac"), "hidden": tuple(info["run_config"]["sac"]["hidden"])})
        cfg = CollectConfig(**rc, sac=sac, out=run, steps=step, progress=progress)
        train_sac(cfg)
    snap = run / "policies" / f"step_{step:09d}.npz"
    if snap.exists():
        with np.load(snap) as f:
            sha = arrays_sha256({k: f[k] for k in f.files})
        if sha != info["weights_sha256"]:
            print(
                f"warning: {snap} differs from the committed medium policy; the replay rows "
                "may differ from the original run's. XLA's CPU numerics depend on the machine "
                f"kind and on its CPU thread count ({xla_threads()} here, "
                f"{info.get('xla_threads', 'not recorded')} in the original run; "
                "results/datasets/README.md): remove the re-run's folder and run again with "
                "the original's count (PJRT_NPROC=N)",
                file=sys.stderr,
            )
    rows = read_rows(run, step)
    rows["terminals"] = rows["terminals"].astype(bool)  # float32 in the replay buffer
    return rows


def make_dataset(
    name: str,
    size: int | None = None,
    seed: int = 0,
    *,
    policies: Path | None = None,
    ref_episodes: int = 100,
    run: Path | None = None,
    progress: bool = False,
) -> MadeDataset:
    """Make dataset ``name`` (e.g. ``"hopper-medium-v5"``) in memory.

    ``size``: transitions (default 1M; medium-expert has up to ``size`` of each part;
    medium-replay defaults to the whole buffer). ``policies``: folder of behaviour policies
    (default: the committed ones). ``run``: a ``mcep data collect`` run directory to take
    medium-replay rows from. Returns a :class:`MadeDataset`.
    """
    env_id, kind = parse_name(name)
    if size is not None and size <= 0:
        raise UserError(f"--size is {size}; expected a positive number of transitions")
    n = DEFAULT_SIZE if size is None else size
    metadata: dict[str, Any] = {"env_id": env_id, "recipe": kind}
    if kind == "random":
        rows = rollout_rows(env_id, None, n, seed, _TAGS["random"], progress, name)
        metadata.update(algorithm="uniform-random", training_step=0)
    elif kind in ("medium", "expert"):
        arrays, info = require_policy(env_id, kind, policies)
        rows = rollout_rows(
            env_id, numpy_policy(arrays, info), n, seed, _TAGS[kind], progress, name
        )
        metadata.update(algorithm="SAC", **_policy_meta(arrays, info))
    elif kind == "medium-replay":
        arrays, info = require_policy(env_id, "medium", policies)
        rows = _replay_rows(env_id, info, run, progress)
        if size is not None:
            rows = {k: v[:size] for k, v in rows.items()}
        metadata.update(algorithm="SAC (replay buffer)", **_policy_meta(arrays, info))
    else:
        parts, metas = [], {}
        for role in ("medium", "expert"):
            arrays, info = require_policy(env_id, role, policies)
            pol = numpy_policy(arrays, info)
            part = rollout_rows(env_id, pol, n, seed, _TAGS[role], progress, f"{name} ({role})")
            parts.append(cut_at_last_episode(part) if role == "medium" else part)
            metas[role] = _policy_meta(arrays, info)
        # one key at a time, dropping the parts' arrays as they are joined: 2M Humanoid rows
        # would otherwise be held twice (about 13 GB at the peak)
        medium_rows = int(parts[0]["observations"].shape[0])
        rows = {k: np.concatenate([p.pop(k) for p in parts]) for k in list(parts[0])}
        metadata.update(
            algorithm="SAC",
            training_step=np.array([metas[r]["training_step"] for r in ("medium", "expert")]),
            policy_return=np.array([metas[r]["policy_return"] for r in ("medium", "expert")]),
            policies="medium,expert",
            policy=" then ".join(metas[r]["policy"] for r in ("medium", "expert")),
            medium_rows=medium_rows,
            policy_weights={r: metas[r]["policy_weights"] for r in ("medium", "expert")},
            policy_sha256=",".join(metas[r]["policy_sha256"] for r in ("medium", "expert")),
        )
    lo = ref_min_score(env_id, ref_episodes, policies)
    hi = ref_max_score(env_id, ref_episodes, policies)
    attrs = {
        "env_id": env_id,
        "dataset_name": name,
        "seed": seed,
        "ref_min_score": lo,
        "ref_max_score": hi,
        "ref_episodes": ref_episodes,
        "ref_score_source": (
            f"measured on {env_id}: min = uniform-random mean return, max = expert SAC policy "
            f"deterministic mean return, {ref_episodes} episodes each"
            + ("" if hi is not None else " (no expert policy yet: ref_max_score missing)")
            + (
                " (PROVISIONAL expert: the SAC run had not finished)"
                if expert_is_provisional(env_id, policies)
                else ""
            )
        ),
        "mcep_recipe": "D4RL locomotion recipe (mcep.collect.recipes)",
        "arrays_sha256": arrays_sha256(rows),
    }
    metadata = {k: v for k, v in metadata.items() if v is not None}
    if kind == "random":
        metadata["policy_return"] = lo
    return MadeDataset(name, rows, attrs, metadata)


@dataclass
class MakeConfig:
    """Make a D4RL-style dataset for Gymnasium MuJoCo v5 (no downloads)."""

    name: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="NAME")]
    """{hopper,halfcheetah,walker2d,humanoid}-{random,medium,medium-replay,expert,medium-expert}-v5"""
    out: Path
    """Output: the .hdf5 file (d4rl) or the Minari datasets root (minari)."""
    size: int | None = None
    """Transitions (default 1M; per part for medium-expert; whole buffer for medium-replay)."""
    seed: int = 0
    """Seed of episode resets and action noise."""
    format: Literal["d4rl", "minari"] = "d4rl"
    """d4rl: one HDF5 file; minari: <out>/mcep/<name>/data/ that minari.load_dataset reads."""
    ref_episodes: int = 100
    """Episodes behind ref_min_score / ref_max_score (cached values are used for 100)."""
    policies: Path | None = None
    """Folder of behaviour policies (<env-slug>/{medium,expert}.npz); default: the committed."""
    run: Path | None = None
    """medium-replay: a `mcep data collect` run to read replay rows from (default: a cache dir,
    where SAC is re-run to the medium step when it lacks them)."""
    progress: bool = True
    """Show progress bars."""
    results: Path | None = None
    """Also write a dataset card RESULTS/<name>.json and regenerate RESULTS/table.md."""


def dataset_card(made: MadeDataset, command: str) -> dict[str, Any]:
    """Summary of a made dataset: counts, returns, normalised return, the policy behind it."""
    from mcep.envs.scores import normalized_score, reference_scores

    rets = made.episode_returns
    lo, hi = made.attrs["ref_min_score"], made.attrs["ref_max_score"]
    ref = reference_scores(made.attrs["env_id"], lo, hi) if hi is not None else None
    steps = made.metadata.get("training_step", 0)
    return {
        "name": made.name,
        "env_id": made.attrs["env_id"],
        "transitions": len(made),
        "episodes": int(rets.size),
        "return_mean": float(rets.mean()),
        "return_std": float(rets.std()),
        "normalized_return": None if ref is None else float(normalized_score(rets.mean(), ref)),
        "ref_min_score": lo,
        "ref_max_score": hi,
        "sac_steps": np.asarray(steps).tolist(),
        "algorithm": made.metadata.get("algorithm"),
        "policy_return": np.asarray(made.metadata.get("policy_return")).tolist(),
        "seed": made.attrs["seed"],
        "arrays_sha256": made.attrs["arrays_sha256"],
        "command": command,
    }


def write_results_table(results: Path) -> Path:
    """``table.md`` from every ``*.json`` card in ``results``."""
    import json

    cards = [json.loads(p.read_text()) for p in sorted(Path(results).glob("*.json"))]
    fmt = lambda v, f="{:.1f}": "-" if v is None else f.format(v)
    lines = [
        "| dataset | transitions | episodes | mean return | normalised | SAC steps | command |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for c in cards:
        steps = c["sac_steps"]
        steps = " + ".join(map(str, steps)) if isinstance(steps, list) else str(steps)
        lines.append(
            f"| {c['name']} | {c['transitions']} | {c['episodes']} | {fmt(c['return_mean'])} | "
            f"{fmt(c['normalized_return'])} | {steps} | `{c['command']}` |"
        )
    path = Path(results) / "table.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def make_main(argv: list[str]) -> int:
    cfg = tyro.cli(MakeConfig, args=argv, prog="mcep data make")
    made = make_dataset(
        cfg.name,
        cfg.size,
        cfg.seed,
        policies=cfg.policies,
        ref_episodes=cfg.ref_episodes,
        run=cfg.run,
        progress=cfg.progress,
    )
    if cfg.format == "d4rl":
        where = made.write_d4rl(cfg.out)
    else:
        where = made.write_minari(cfg.out)
    if cfg.results is not None:
        cfg.results.mkdir(parents=True, exist_ok=True)
        command = "mcep data make " + " ".join(
            a for a in argv if not a.startswith("--results") and a != str(cfg.results)
        )
        write_json(cfg.results / f"{cfg.name}.json", dataset_card(made, command))
        write_results_table(cfg.results)
    rets = made.episode_returns
    print(
        f"{where}: {len(made)} transitions, {rets.size} episodes, "
        f"mean return {rets.mean():.1f}, ref scores ({made.attrs['ref_min_score']}, "
        f"{made.attrs['ref_max_score']})"
    )
    return 0
