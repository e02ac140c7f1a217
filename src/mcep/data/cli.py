"""``mcep data info PATH_OR_ID [--json]``: describe a D4RL file or a Minari dataset."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
import tyro

from mcep.data.dataset import Dataset
from mcep.data.load import dataset_format, load_dataset

# metadata keys shown first on the card, in this order, when present
CARD_FIRST = ("env_id", "algorithm", "training_step", "policy_return")


@dataclass
class InfoArgs:
    """Describe a D4RL HDF5 file or a local Minari dataset: size, episode returns, env id,
    reference scores and whatever metadata it carries (generating policy, training step, ...).
    Reads only; writes nothing."""

    path_or_id: Annotated[tyro.conf.Positional[str], tyro.conf.arg(metavar="PATH_OR_ID")]
    """D4RL .hdf5/.h5 file, Minari dataset directory, or Minari id (e.g. mujoco/hopper/medium-v0,
    looked up under $MINARI_DATASETS_PATH, default ~/.minari/datasets)."""
    json: bool = False
    """Print one JSON object instead of a table."""


def _num(x: Any) -> float | None:
    return None if x is None else float(x)


def summarize(ds: Dataset, fmt: str | None = None) -> dict[str, Any]:
    """The facts ``mcep data info`` prints, as a JSON-able dict."""
    r = ds.episode_returns
    have = r.size > 0
    out: dict[str, Any] = {
        "transitions": len(ds),
        "episodes": ds.num_episodes,
        "obs_dim": ds.obs_dim,
        "act_dim": ds.act_dim,
        "return_mean": float(np.mean(r)) if have else None,
        "return_min": float(np.min(r)) if have else None,
        "return_max": float(np.max(r)) if have else None,
        "env_id": ds.env_id,
        "ref_min_score": _num(ds.ref_min_score),
        "ref_max_score": _num(ds.ref_max_score),
    }
    lo, hi = ds.ref_min_score, ds.ref_max_score
    if have and lo is not None and hi is not None and hi != lo:
        out["normalized_return_mean"] = 100.0 * (out["return_mean"] - lo) / (hi - lo)
    out["source"] = ds.source
    out["format"] = fmt
    card = {k: ds.metadata[k] for k in CARD_FIRST if k in ds.metadata}
    card.update({k: v for k, v in ds.metadata.items() if k not in card})
    out["card"] = json.loads(json.dumps(card, default=str))  # JSON-safe copy
    return out


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}" if math.isfinite(value) else str(value)
    if isinstance(value, list) and len(value) > 8:  # e.g. a small bias vector of policy weights
        return f"array ({len(value)},)"
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return str(value)


def format_table(summary: dict[str, Any]) -> str:
    rows = [(k, _fmt(v)) for k, v in summary.items() if k != "card"]
    card = summary.get("card") or {}
    width = max([len(k) for k, _ in rows] + [len(k) + 2 for k in card])
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    if card:
        lines.append("metadata:")
        lines += [f"  {k:<{width - 2}}  {_fmt(v)}" for k, v in card.items()]
    return "\n".join(lines)


def info_main(argv: list[str]) -> int:
    args = tyro.cli(InfoArgs, args=argv, prog="mcep data info")
    ds = load_dataset(args.path_or_id)
    summary = summarize(ds, dataset_format(args.path_or_id))
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(format_table(summary))
    return 0
