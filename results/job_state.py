"""Prints the state of one `mcep train` run directory, for the finish scripts beside it.

    python3 results/job_state.py RUN_DIR   ->   finished | diverged | unfinished

diverged: the divergence guard stopped every seed of the run (its metrics.jsonl has a
"diverged" event for each), so the run is over, with no healthy final policy; its records up to
there are its result. finished: the checkpoint of the last step exists. unfinished: anything
else (running, or cut off and waiting to be resumed). Standard library only, so it runs outside
the project's environment.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def job_state(run: Path) -> str:
    config = json.loads((run / "config.json").read_text())
    metrics = run / "metrics.jsonl"
    gone = set()
    if metrics.is_file():
        for line in metrics.read_text().splitlines():
            if '"diverged"' in line:
                row = json.loads(line)
                if row.get("event") == "diverged":
                    gone.add(int(row["seed"]))
    seeds = {int(s) for s in config["seeds"]}
    if seeds and seeds <= gone:
        return "diverged"  # even when the last chunk wrote the last checkpoint
    if (run / "checkpoints" / f"step_{int(config['steps']):09d}.npz").is_file():
        return "finished"
    return "unfinished"


if __name__ == "__main__":
    print(job_state(Path(sys.argv[1])))
