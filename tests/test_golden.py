"""No number changes: every algorithm's fixed-seed rows equal those recorded before the
configuration refactor (``tests/golden/record.py``, with the old command form), byte for byte.

The same runs in today's form: ``mcep train NAME`` with that algorithm's own flags.

Re-recorded since, each after a change meant to move its numbers to rounding only and held to
the formulation it replaced by its own test: ``dql-mcep`` (issue 16's faster DQL; its losses,
gradients and actions against the old formulation's: tests/test_dql.py; the old and new rows
differ by at most 3.4e-6 relative).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from golden.record import RUNS, TODAY_FLAGS, recorded_name, today_argv

from mcep.cli import main

GOLDEN = Path(__file__).parent / "golden"


def test_every_recorded_run_has_todays_command():
    assert set(TODAY_FLAGS) == set(RUNS)


@pytest.mark.parametrize("name", list(RUNS))
def test_rows_equal_the_recorded_ones(name, hopper_random, tmp_path, capsys):
    out = tmp_path / name
    argv = today_argv(name, str(hopper_random))
    assert main([*argv, "--out", str(out)]) == 0, capsys.readouterr().err
    header, *expected = (GOLDEN / f"{name}.jsonl").read_text().splitlines()
    assert recorded_name(json.loads(header)) == name
    assert (out / "metrics.jsonl").read_text().splitlines() == expected
    # and its record leaves nothing for the code to pick: every value resolved
    record = json.loads((out / "config.json").read_text())
    assert [k for k, v in record.items() if v is None] == [] and record["algo"] == name
