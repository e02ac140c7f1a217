"""No number changes: every algorithm's fixed-seed rows equal those recorded before the
configuration refactor (``tests/golden/record.py``, with the old command form), byte for byte.

The same runs in today's form: ``mcep train NAME`` with that algorithm's own flags.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from golden.record import RUNS

from mcep.cli import main

GOLDEN = Path(__file__).parent / "golden"
COMMON = [
    "--steps", "40", "--seeds", "0", "1", "--log-every", "20", "--eval-every", "40",
    "--eval-episodes", "1", "--batch-size", "32", "--no-progress", "--hidden", "16", "16",
]  # fmt: skip
FLAGS = {
    "td3bc-mcep": ["--alpha-eval", "5", "10"],
    "awac-mcep": ["--lambda-eval", "0.3", "0.6"],
    "dql-mcep": ["--eta-eval", "2", "4"],
    "iql-mcep": ["--beta-eval", "5", "10"],
    "eql-mcep": ["--beta-eval", "5", "10"],
    "crr-mcep": ["--beta-eval", "0.3", "0.6"],
    "cql": [],
    "bc": [],
    "bc-10": ["--top-fraction", "0.2"],
}


def test_every_recorded_run_has_todays_command():
    assert set(FLAGS) == set(RUNS)


@pytest.mark.parametrize("name", list(RUNS))
def test_rows_equal_the_recorded_ones(name, hopper_random, tmp_path, capsys):
    out = tmp_path / name
    argv = ["train", name, "--dataset", str(hopper_random), *COMMON, *FLAGS[name]]
    assert main([*argv, "--out", str(out)]) == 0, capsys.readouterr().err
    header, *expected = (GOLDEN / f"{name}.jsonl").read_text().splitlines()
    assert json.loads(header)["recorded_with"][3] == name
    assert (out / "metrics.jsonl").read_text().splitlines() == expected
    # and its record leaves nothing for the code to pick: every value resolved
    record = json.loads((out / "config.json").read_text())
    assert [k for k, v in record.items() if v is None] == [] and record["algo"] == name
