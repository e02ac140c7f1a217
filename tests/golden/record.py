"""Record the fixed-seed rows that ``tests/test_golden.py`` holds every algorithm to.

Run once, before a refactor that must change no number:

    .venv/bin/python tests/golden/record.py

or, after a change that is meant to move one algorithm's numbers (to rounding, say) and has
been shown to by its own test, re-record that one in today's command form:

    .venv/bin/python tests/golden/record.py dql-mcep

or, on a kind of CPU where the rows hold to rounding only (``mcep.cores.cpu_kind``), record
that kind's own rows under ``cpu/<kind>/``, with code that gives the stored rows on theirs:

    .venv/bin/python tests/golden/record.py --cpu-kind

Each algorithm trains 40 updates on the suite's 3000-row random Hopper-v5 file (two seeds,
vectorised; two evaluation strengths for X-mcep) and its ``metrics.jsonl`` is stored as
``tests/golden/<name>.jsonl`` beside the exact command that wrote it.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE.parent))

# name -> flags of the command that recorded the rows, in the form of that time (mcep 0.1:
# `mcep train --algo NAME --FAMILY.hidden ...`; tests/test_golden.py has the same runs in
# today's form)
RUNS: dict[str, list[str]] = {
    "td3bc-mcep": ["--td3bc.hidden", "16", "16", "--alpha-eval", "5", "10"],
    "awac-mcep": ["--awac.hidden", "16", "16", "--lambda-eval", "0.3", "0.6"],
    "dql-mcep": ["--dql.hidden", "16", "16", "--eta-eval", "2", "4"],
    "iql-mcep": ["--iql.hidden", "16", "16", "--beta-eval", "5", "10"],
    "eql-mcep": ["--eql.hidden", "16", "16", "--beta-eval", "5", "10"],
    "crr-mcep": ["--crr.hidden", "16", "16", "--crr-beta-eval", "0.3", "0.6"],
    "cql": ["--cql.hidden", "16", "16"],
    "bc": ["--bc.hidden", "16", "16"],
    "bc-10": ["--bc.hidden", "16", "16", "--bc-top-fraction", "0.2"],
}
COMMON = [
    "--steps", "40", "--seeds", "0", "1", "--log-every", "20", "--eval-every", "40",
    "--eval-episodes", "1", "--batch-size", "32", "--no-progress",
]  # fmt: skip


# The same runs in today's form, `mcep train NAME` with that algorithm's own flags (what
# tests/test_golden.py runs, and what a re-recording uses).
TODAY_COMMON = [
    "--steps", "40", "--seeds", "0", "1", "--log-every", "20", "--eval-every", "40",
    "--eval-episodes", "1", "--batch-size", "32", "--no-progress", "--hidden", "16", "16",
]  # fmt: skip
TODAY_FLAGS: dict[str, list[str]] = {
    "td3bc-mcep": ["--alpha-eval", "5", "10"],
    "awac-mcep": ["--lambda-eval", "0.3", "0.6"],
    "dql-mcep": ["--eta-eval", "2", "4"],
    "iql-mcep": ["--beta-eval", "5", "10"],
    "eql-mcep": ["--beta-eval", "5", "10"],
    # the policy head these rows ran with (CRR's default became Acme's head since)
    "crr-mcep": ["--beta-eval", "0.3", "0.6", "--policy-head", "clipped"],
    "cql": [],
    "bc": [],
    "bc-10": ["--top-fraction", "0.2"],
}


def today_argv(name: str, data: str) -> list[str]:
    return ["train", name, "--dataset", data, *TODAY_COMMON, *TODAY_FLAGS[name]]


def recorded_name(header: dict) -> str:
    """The algorithm a golden file's header says it ran: `mcep train --algo NAME ...` (the
    first recordings) or `mcep train NAME ...` (re-recordings)."""
    argv = header["recorded_with"]
    return argv[3] if argv[2] == "--algo" else argv[2]


def main(names: list[str]) -> int:
    from helpers import write_random_d4rl

    from mcep.cli import main as mcep
    from mcep.cores import cpu_kind

    # --cpu-kind: this machine's own rows (today's command form) under cpu/<kind>/, for a CPU
    # kind on which the first rows hold to rounding only (tests/test_golden.py)
    kind = "--cpu-kind" in names
    names = [n for n in names if n != "--cpu-kind"]
    into = HERE / "cpu" / cpu_kind() if kind else HERE
    into.mkdir(parents=True, exist_ok=True)

    unknown = sorted(set(names) - set(RUNS))
    if unknown:
        print(f"record.py: unknown run(s) {unknown}; known: {sorted(RUNS)}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        data = write_random_d4rl(Path(tmp) / "hopper-random.hdf5")
        for name in names or RUNS:
            out = Path(tmp) / name
            if names or kind:
                argv = today_argv(name, str(data))
            else:
                argv = ["train", "--algo", name, "--dataset", str(data), *COMMON, *RUNS[name]]
            assert mcep([*argv, "--out", str(out)]) == 0, name
            rows = (out / "metrics.jsonl").read_text()
            shown = ["mcep", *(("DATA" if a == str(data) else a) for a in argv)]
            header = {"recorded_with": shown, **({"cpu_kind": cpu_kind()} if kind else {})}
            (into / f"{name}.jsonl").write_text(json.dumps(header) + "\n" + rows)
            print(name, len(rows.splitlines()), "rows")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
