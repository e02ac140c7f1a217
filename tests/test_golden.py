"""No number changes: every algorithm's fixed-seed rows equal those recorded before the
configuration refactor (``tests/golden/record.py``), byte for byte."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from golden.record import COMMON, RUNS

from mcep.cli import main

GOLDEN = Path(__file__).parent / "golden"


@pytest.mark.parametrize("name", list(RUNS))
def test_rows_equal_the_recorded_ones(name, hopper_random, tmp_path, capsys):
    out = tmp_path / name
    argv = ["train", "--algo", name, "--dataset", str(hopper_random), *COMMON, *RUNS[name]]
    assert main([*argv, "--out", str(out)]) == 0, capsys.readouterr().err
    header, *expected = (GOLDEN / f"{name}.jsonl").read_text().splitlines()
    assert json.loads(header)["recorded_with"][1:3] == ["train", "--algo"]
    assert (out / "metrics.jsonl").read_text().splitlines() == expected
