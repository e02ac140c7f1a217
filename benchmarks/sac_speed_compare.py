"""SAC collection speed, old code against new, side by side; and the two runs' bytes compared.

Runs ``benchmarks/sac_speed.py`` once per round for each source tree (``PYTHONPATH=<tree>``,
in a fresh process), alternating which goes first, on the same machine; reports medians over
rounds, the new/old ratio of the loop's steps/s, and whether each round's two collection runs
(same seed and steps) left identical files (``tests/golden/sac_record.py``'s digest: replay
rows, policy snapshots, checkpoint, progress rows without wall-clock fields). Prints one JSON
object.

    python benchmarks/sac_speed_compare.py --old OLD/src [--new src] [--rounds 3] [--steps 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from golden.sac_record import run_digest  # noqa: E402

SPEEDS = ("env_steps_per_s", "update_per_s", "update_and_act_per_s")


def measure(src: Path, out: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, str(ROOT / "benchmarks" / "sac_speed.py"), "--env", args.env]
    cmd += ["--steps", str(args.steps), "--updates", str(args.updates), "--keep", str(out)]
    env = {**os.environ, "PYTHONPATH": str(src)}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--old", type=Path, required=True, help="src/ of the old code")
    p.add_argument("--new", type=Path, default=ROOT / "src", help="src/ of the new code")
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=2000, help="timed loop steps per run")
    p.add_argument("--updates", type=int, default=500, help="timed calls of the update alone")
    args = p.parse_args()

    srcs = {"old": args.old.resolve(), "new": args.new.resolve()}
    results: dict[str, list[dict]] = {"old": [], "new": []}
    identical = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = ("old", "new") if r % 2 == 0 else ("new", "old")
            for name in order:
                out = Path(tmp) / f"{name}{r}"
                results[name].append(measure(srcs[name], out, args))
                print(name, r, json.dumps(results[name][-1]), file=sys.stderr)
            identical.append(run_digest(Path(tmp) / f"old{r}") == run_digest(Path(tmp) / f"new{r}"))

    medians = {
        name: {k: statistics.median(row[k] for row in rows) for k in SPEEDS}
        for name, rows in results.items()
    }
    old, new = medians["old"]["env_steps_per_s"], medians["new"]["env_steps_per_s"]
    per_round = [
        round(n["env_steps_per_s"] / o["env_steps_per_s"], 3)
        for o, n in zip(results["old"], results["new"], strict=True)
    ]
    print(
        json.dumps(
            {
                "benchmark": "sac_speed_compare",
                "command": "python benchmarks/sac_speed_compare.py " + " ".join(sys.argv[1:]),
                "env": args.env,
                "rounds": args.rounds,
                "timed_steps": args.steps,
                "median": medians,
                "ratio_env_steps_per_s": round(new / old, 3),
                "ratio_per_round": per_round,
                "new_loop_vs_update_alone": round(new / medians["new"]["update_per_s"], 3),
                "runs_identical": identical,
                "rounds_raw": results,
                "cpus": os.cpu_count(),
                "load_avg_1min_end": os.getloadavg()[0],
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
