"""Run directories: the record (config.json, run.json), metrics.jsonl and checkpoints.

A run directory holds ``config.json`` (every resolved setting, :mod:`mcep.config`),
``run.json`` (environment, dimensions, reference scores, dataset summary, policy slots),
``metrics.jsonl`` (training and evaluation rows) and ``checkpoints/step_XXXXXXXXX.npz``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from mcep.checkpoint import atomic_write_bytes
from mcep.config import TrainConfig
from mcep.errors import UserError


def write_json(path: Path, record: dict) -> None:
    text = json.dumps(record, indent=2, sort_keys=True) + "\n"
    atomic_write_bytes(path, lambda f: f.write(text.encode()))


def write_record(out: Path, cfg: TrainConfig, facts: dict) -> None:
    """config.json and run.json of a run (rewritten at every start: steps may have grown)."""
    from mcep.config import to_json

    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", to_json(cfg))
    write_json(out / "run.json", facts)


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise UserError(f"{path}: no such file")
    try:
        record = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise UserError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(record, dict):
        raise UserError(f"{path}: expected a JSON object")
    return record


def read_facts(directory: Path) -> dict:
    path = Path(directory) / "run.json"
    if not path.is_file():
        raise UserError(f"{directory}: no run.json; was it written by mcep train?")
    return read_json(path)


def load_run_config(directory: str | Path) -> TrainConfig:
    """A run's config, resolved as it ran (older records included: see mcep.config)."""
    from mcep.config import from_json, resolve, with_record_defaults

    directory = Path(directory)
    path = directory / "config.json"
    if not path.is_file():
        raise UserError(f"{directory}: not a run directory (no config.json)")
    try:
        cfg = from_json(with_record_defaults(json.loads(path.read_text())), where=str(path))
    except (json.JSONDecodeError, TypeError, KeyError) as err:
        raise UserError(f"{path}: unreadable run config ({err})") from None
    if cfg.run.max_action is None:
        # Recorded before runs kept their action bound (mcep 0.2's first Humanoid jobs): the
        # policies of that code acted in [-1, 1] whatever the environment's bounds.
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, max_action=1.0))
    if (directory / "run.json").is_file():
        facts = read_facts(directory)
        cfg = resolve(cfg, facts["env_id"], facts["act_dim"])
    return cfg


def checkpoint_template(agent, spec, seeds) -> dict:
    """The pytree a checkpoint of ``agent`` with these seeds restores into (shapes only)."""
    import jax

    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in seeds])
    return {
        "agent": jax.eval_shape(lambda k: jax.vmap(agent.init, in_axes=(0, None))(k, spec), keys),
        "obs_mean": np.zeros(spec.obs_dim, np.float32),
        "obs_std": np.zeros(spec.obs_dim, np.float32),
    }


def load_latest(run_dir: Path, step: int | None = None):
    """(config, run facts, agent, states, obs_mean, obs_std, step) of the latest checkpoint,
    or of the one at ``step``."""
    from mcep import checkpoint as ckpt
    from mcep.algos.base import Spec
    from mcep.registry import build_agent

    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    facts = read_facts(run_dir)
    found = ckpt.list_checkpoints(run_dir / "checkpoints")
    if not found:
        raise UserError(
            f"{run_dir}/checkpoints: no checkpoint yet (one is written at every evaluation)"
        )
    if step is not None:
        at = [f for f in found if f[0] == step]
        if not at:
            have = ", ".join(str(s) for s, _ in found)
            raise UserError(f"--step {step}: {run_dir} has no checkpoint there (it has {have})")
        found = at
    step, path = found[-1]
    agent = build_agent(cfg.algo, cfg.params, warn_stricter=False)  # warned when trained
    spec = Spec(facts["obs_dim"], facts["act_dim"], cfg.run.max_action)
    try:
        tree, _ = ckpt.load(path, checkpoint_template(agent, spec, cfg.run.seeds))
    except (ValueError, OSError) as err:
        raise UserError(f"{path}: cannot restore checkpoint ({err})") from None
    return cfg, facts, agent, tree["agent"], tree["obs_mean"], tree["obs_std"], step


def _jsonable(x: Any) -> Any:
    """Plain JSON: numpy floats as floats; a non-finite one (which valid JSON cannot hold) as
    null. The divergence guard keeps them out of every row it lets through."""
    if isinstance(x, np.floating | float):
        return float(x) if np.isfinite(x) else None
    return x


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
        """Append ``rows`` in one write(2) call: a kill lands before or after it, never in the
        middle of a line (a run resumed after a kill also drops a cut line, see drop_rows)."""
        import os

        if not rows:
            return
        text = "".join(
            json.dumps({k: _jsonable(v) for k, v in row.items()}, allow_nan=False) + "\n"
            for row in rows
        ).encode()
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            view = memoryview(text)
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)


# ----------------------------------------------------------------------------------------------
# one writer per run directory

CLAIM = ".claim"  # the file that says which process writes a run directory


class Claimed(UserError):
    """The run directory is claimed by another process."""


def claim_owner(directory: Path) -> dict | None:
    """The claim of a run directory ({pid, host, since, command}), or None."""
    try:
        owner = json.loads((Path(directory) / CLAIM).read_text())
    except FileNotFoundError:
        return None
    except (OSError, json.JSONDecodeError):
        return {"pid": None, "host": None, "since": None}  # unreadable: treat as held
    return owner if isinstance(owner, dict) else {"pid": None, "host": None, "since": None}


def owner_alive(owner: dict) -> bool:
    """False only for a claim whose process is known to be gone: same host, no such pid."""
    import os
    import socket

    if owner.get("host") != socket.gethostname() or not isinstance(owner.get("pid"), int):
        return True
    try:
        os.kill(owner["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe_owner(owner: dict) -> str:
    return f"pid {owner.get('pid')} on {owner.get('host')} since {owner.get('since')}"


class RunClaim:
    """``with RunClaim(directory):`` this process is the directory's only writer.

    The claim is a file created atomically (O_EXCL) with this process's pid, host and start
    time, removed on exit. A claim left by a process that is gone (same host; after kill -9 or
    a power cut) is taken over with a warning. A live claim, or one from another host (whose
    process this host cannot see), is refused with :class:`Claimed`; ``force`` takes it anyway.
    """

    def __init__(self, directory: str | Path, force: bool = False):
        self.directory = Path(directory)
        self.force = force
        self.path = self.directory / CLAIM
        self.held = False

    def __enter__(self) -> RunClaim:
        import os
        import socket
        import sys
        import time
        import warnings

        from mcep.errors import McepWarning

        self.directory.mkdir(parents=True, exist_ok=True)
        record = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": " ".join(sys.argv),
        }
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = claim_owner(self.directory)
                if owner is None:
                    continue  # released in between
                local = owner.get("host") == socket.gethostname()
                if self.force or (local and not owner_alive(owner)):
                    why = "--force" if self.force else "its process is gone"
                    warnings.warn(
                        f"{self.directory}: taking over the claim of {describe_owner(owner)} "
                        f"({why})",
                        McepWarning,
                        stacklevel=2,
                    )
                    self.path.unlink(missing_ok=True)
                    continue
                if local:
                    raise Claimed(
                        f"{self.directory}: being written by {describe_owner(owner)}; wait for "
                        "it to finish or stop it"
                    ) from None
                raise Claimed(
                    f"{self.directory}: claimed by {describe_owner(owner)}, a process this host "
                    f"cannot see; if it is gone, pass --force or delete {self.path}"
                ) from None
            with os.fdopen(fd, "w") as f:
                json.dump(record, f)
            self.held = True
            return self
        raise Claimed(f"{self.directory}: could not claim it ({self.path} keeps reappearing)")

    def __exit__(self, *exc) -> None:
        if self.held:
            import os

            owner = claim_owner(self.directory)
            if owner is not None and owner.get("pid") == os.getpid():
                self.path.unlink(missing_ok=True)
            self.held = False
