"""Prints the state of one `mcep train` run directory, for the finish scripts beside it.

    .venv/bin/python results/job_state.py RUN_DIR   ->   finished | diverged | unfinished

diverged: the divergence guard stopped every seed of the run (``mcep.report.every_seed_diverged``
finds a "diverged" event for each in its metrics.jsonl), so the run is over, with no healthy
final policy; its records up to there are its result. finished: the checkpoint of the last step
exists. unfinished: anything else (running, or cut off and waiting to be resumed).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from mcep.report import every_seed_diverged, read_metrics


def job_state(run: Path) -> str:
    config = json.loads((run / "config.json").read_text())
    rows = read_metrics(run / "metrics.jsonl") if (run / "metrics.jsonl").is_file() else []
    if every_seed_diverged(rows, config["seeds"]):
        return "diverged"  # even when the last chunk wrote the last checkpoint
    # the name mcep.checkpoint.checkpoint_path gives (that module would import JAX)
    if (run / "checkpoints" / f"step_{int(config['steps']):09d}.npz").is_file():
        return "finished"
    return "unfinished"


if __name__ == "__main__":
    print(job_state(Path(sys.argv[1])))
