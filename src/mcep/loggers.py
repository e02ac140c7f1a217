"""``--logger tensorboard|wandb``: the rows of metrics.jsonl, also sent to TensorBoard or W&B.

metrics.jsonl stays the record. A logger sees exactly the rows the training loop appends to it
(:class:`LoggedMetrics` wraps :class:`mcep.rundir.MetricsLog`), after the divergence guard, and
adds one number of its own: updates per second, the wall-clock rate between training rows.
Nothing here feeds back into training, so no number of the run changes.

Scalars (the same names in both):

- ``train/<metric>`` of every training row (``critic_loss``, ``actor_loss``, ``q_mean`` and
  the algorithm's own); a per-strength metric (``eval_actor_loss``) as
  ``train/<metric>/<name>_<strength>`` (``train/eval_actor_loss/alpha_10``);
  ``train/updates_per_s``;
- per policy, ``normalized_score/<policy>_<name>_<strength>`` (``.../evaluation_alpha_10``,
  ``.../target_alpha_2.5``) and likewise ``return``, ``return_std``, ``q_policy``, ``q_gap``
  of every evaluation row. Tags keep to TensorBoard's characters (letters, digits, ``_.-/``).

TensorBoard: one event-file folder per seed, ``OUT/tensorboard/seed_<S>/`` (TensorBoard draws
the seeds as runs on one chart), written by tensorboardX (no TensorFlow or PyTorch); a resumed
run purges what the previous segment wrote after its resume step. W&B: one W&B run per
``mcep train`` process, keys prefixed ``seed_<S>/``, files under ``OUT/wandb/``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mcep.errors import UserError

ROW_KEYS = ("step", "seed")
EVAL_SCALARS = (
    ("normalized_score", "normalized_score"),
    ("return_mean", "return"),
    ("return_std", "return_std"),
    ("q_policy", "q_policy"),
    ("q_gap", "q_gap"),
)


def scalars(row: dict, eval_names: Sequence[str]) -> dict[str, float]:
    """One metrics row as ``{tag: value}`` (event rows and null values give none)."""
    out: dict[str, float] = {}
    if "event" in row:
        return out
    if "policy" in row:
        name = f"{row['policy']}_{row.get('strength_name', 'strength')}_{row['strength']:g}"
        for key, tag in EVAL_SCALARS:
            if row.get(key) is not None:
                out[f"{tag}/{name}"] = float(row[key])
        return out
    for key, value in row.items():
        if key in ROW_KEYS or value is None:
            continue
        if isinstance(value, list | tuple):
            labels = list(eval_names) if len(eval_names) == len(value) else range(len(value))
            for label, v in zip(labels, value, strict=True):
                if v is not None:
                    out[f"train/{key}/{label}"] = float(v)
        else:
            out[f"train/{key}"] = float(value)
    return out


class Logger:
    """A destination for rows: ``log(seed, step, {tag: value})``, ``text(...)``, ``close()``."""

    def log(self, seed: int, step: int, values: dict[str, float]) -> None:
        raise NotImplementedError

    def text(self, seed: int, step: int, tag: str, text: str) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class TensorBoardLogger(Logger):
    def __init__(self, out: Path, seeds: Sequence[int], start: int):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise UserError(
                "--logger tensorboard needs tensorboardX: pip install 'mcep[tensorboard]'"
            ) from None
        self.root = Path(out) / "tensorboard"
        # purge_step: TensorBoard drops what an interrupted segment wrote past the resume step
        # (those rows are written again), as metrics.jsonl is truncated.
        self.writers = {
            s: SummaryWriter(str(self.root / f"seed_{s}"), purge_step=start or None, flush_secs=10)
            for s in seeds
        }

    def log(self, seed: int, step: int, values: dict[str, float]) -> None:
        w = self.writers[seed]
        for tag, value in values.items():
            w.add_scalar(tag, value, step)

    def text(self, seed: int, step: int, tag: str, text: str) -> None:
        self.writers[seed].add_text(tag, text, step)

    def close(self) -> None:
        for w in self.writers.values():
            w.close()


class WandbLogger(Logger):
    def __init__(self, out: Path, cfg: Any):
        try:
            import wandb
        except ImportError:
            raise UserError("--logger wandb needs wandb: pip install 'mcep[wandb]'") from None
        from mcep.config import to_json

        run = cfg.run
        directory = Path(out) / "wandb"
        directory.mkdir(parents=True, exist_ok=True)
        self.run = wandb.init(
            project=run.wandb_project,
            name=run.wandb_name or Path(out).resolve().name,
            group=run.wandb_group or None,
            dir=str(Path(out).resolve()),
            config=to_json(cfg),
            reinit="create_new",
        )
        self.pending: dict[int, dict[str, float]] = {}

    def log(self, seed: int, step: int, values: dict[str, float]) -> None:
        # W&B's step only grows: every seed's values of one step go in one call (flush).
        self.pending.setdefault(step, {}).update({f"seed_{seed}/{k}": v for k, v in values.items()})

    def flush(self) -> None:
        for step in sorted(self.pending):
            self.run.log(self.pending[step], step=step)
        self.pending = {}

    def text(self, seed: int, step: int, tag: str, text: str) -> None:
        self.run.summary[f"seed_{seed}/{tag}"] = text

    def close(self) -> None:
        self.flush()
        self.run.finish()


class LoggedMetrics:
    """A :class:`~mcep.rundir.MetricsLog` whose every written row also goes to ``loggers``."""

    def __init__(self, log, loggers: Sequence[Logger], eval_names: Sequence[str], start: int):
        self.log = log
        self.loggers = list(loggers)
        self.eval_names = list(eval_names)
        self._last = (start, time.perf_counter())

    def __getattr__(self, name: str):
        return getattr(self.log, name)

    def write(self, rows: list[dict]) -> None:
        self.log.write(rows)  # the record first: a logger that fails loses nothing of it
        if not rows:
            return
        train_steps = {r["step"] for r in rows if "policy" not in r and "event" not in r}
        rate = {}
        for step in sorted(train_steps):
            last_step, last_time = self._last
            now = time.perf_counter()
            if step > last_step and now > last_time:
                rate[step] = (step - last_step) / (now - last_time)
            self._last = (step, now)
        for row in rows:
            values = scalars(row, self.eval_names)
            if row["step"] in rate and "policy" not in row and "event" not in row:
                values["train/updates_per_s"] = rate[row["step"]]
            for logger in self.loggers:
                if "event" in row:
                    logger.text(row["seed"], row["step"], "events", f"{row['event']}: "
                                f"{row.get('reason', '')}")  # fmt: skip
                elif values:
                    logger.log(row["seed"], row["step"], values)
        for logger in self.loggers:
            if isinstance(logger, WandbLogger):
                logger.flush()

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


def check_available(names: Sequence[str]) -> None:
    """A one-line error, before anything is written, for a logger whose package is missing."""
    import importlib.util

    packages = {"tensorboard": ("tensorboardX", "tensorboard"), "wandb": ("wandb", "wandb")}
    for name in names:
        module, extra = packages[name]
        if importlib.util.find_spec(module) is None:
            raise UserError(f"--logger {name} needs {module}: pip install 'mcep[{extra}]'")


def make_loggers(cfg: Any, out: Path, seeds: Sequence[int], start: int) -> list[Logger]:
    """The loggers ``cfg.run.logger`` names (none: an empty list, nothing imported)."""
    loggers: list[Logger] = []
    for name in cfg.run.logger:
        if name == "tensorboard":
            loggers.append(TensorBoardLogger(out, seeds, start))
        elif name == "wandb":
            loggers.append(WandbLogger(out, cfg))
    return loggers
