"""No number changes: every algorithm's fixed-seed rows equal those recorded before the
configuration refactor (``tests/golden/record.py``, with the old command form), byte for byte.

The same runs in today's form: ``mcep train NAME`` with that algorithm's own flags.

Re-recorded since, each after a change meant to move its numbers to rounding only and held to
the formulation it replaced by its own test: ``dql-mcep`` (issue 16's faster DQL; its losses,
gradients and actions against the old formulation's: tests/test_dql.py; the old and new rows
differ by at most 3.4e-6 relative). Fields logged since a recording (AWAC's and CRR's
head_mean_abs and head_std) are left out of the comparison (:func:`recorded_fields`); every
recorded field is still held to it.

Bit for bit holds on one kind of CPU (``mcep.cores.cpu_kind``): XLA, numpy and MuJoCo round
otherwise on another vector ISA. The rows above were recorded on the project's first machines
(their kind was not recorded); ``golden/cpu/<kind>/`` holds the same runs recorded on another
kind (``record.py --cpu-kind``, with code that gives the rows above on the first machines). A
run must equal one of the recorded sets byte for byte where its kind has one, and elsewhere
agree with the first rows to ``RTOL`` (rounding over 40 updates; a changed formula moves them
by far more).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from golden.record import RUNS, TODAY_FLAGS, recorded_name, today_argv

from mcep.cli import main
from mcep.cores import cpu_kind

GOLDEN = Path(__file__).parent / "golden"
RTOL = 1e-3


def numbers(line: str) -> list[float]:
    """Every number of a metrics row, in order (None for a null)."""
    out: list = []

    def walk(x):
        if isinstance(x, dict):
            for k in sorted(x):
                walk(x[k])
        elif isinstance(x, list):
            for v in x:
                walk(v)
        elif x is None or isinstance(x, int | float):
            out.append(x)

    walk(json.loads(line))
    return out


def rows_agree(got: list[str], want: list[str], rtol: float) -> str | None:
    """None when every number agrees to ``rtol``; else the first disagreement."""
    if len(got) != len(want):
        return f"{len(got)} rows, recorded {len(want)}"
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        a, b = numbers(g), numbers(w)
        if len(a) != len(b) or any((x is None) != (y is None) for x, y in zip(a, b, strict=True)):
            return f"row {i}: other fields: {g} vs {w}"
        for x, y in zip(a, b, strict=True):
            if x is not None and abs(x - y) > rtol * max(abs(x), abs(y), 1e-6):
                return f"row {i}: {x!r} vs recorded {y!r}"
    return None


def recorded_fields(rows: list[str], recorded: list[str]) -> list[str]:
    """Each row with only the fields of its recorded row: a field logged since the recording
    (AWAC's and CRR's head_mean_abs and head_std) is a new diagnostic, not a changed number,
    and every recorded field must still match. A row with no new field is left as written."""
    out = []
    for got, want in zip(rows, recorded, strict=False):
        g, w = json.loads(got), json.loads(want)
        out.append(got if g.keys() <= w.keys() else json.dumps({k: g[k] for k in g if k in w}))
    return out + rows[len(recorded) :]


def test_recorded_fields_drop_new_fields_only():
    want = '{"step": 20, "actor_loss": 1.5}'
    assert recorded_fields(['{"step": 20, "actor_loss": 1.5, "head_std": 0.3}'], [want]) == [want]
    # a changed recorded number still shows; a lost field is not filled in
    assert recorded_fields(['{"step": 20, "actor_loss": 1.6, "x": 1}'], [want]) != [want]
    assert recorded_fields(['{"step": 20}'], [want]) == ['{"step": 20}']


def test_rows_agree_catches_a_changed_number():
    row = '{"step": 20, "seed": 0, "critic_loss": 57.5606, "eval": [1.0, 2.0]}'
    assert rows_agree([row], [row.replace("57.5606", "57.5607")], RTOL) is None
    assert "57.7" in rows_agree([row.replace("57.5606", "57.7")], [row], RTOL)
    assert rows_agree([row, row], [row], RTOL) == "2 rows, recorded 1"


def test_every_recorded_run_has_todays_command():
    assert set(TODAY_FLAGS) == set(RUNS)


@pytest.mark.parametrize("name", list(RUNS))
def test_rows_equal_the_recorded_ones(name, hopper_random, tmp_path, capsys):
    out = tmp_path / name
    argv = today_argv(name, str(hopper_random))
    assert main([*argv, "--out", str(out)]) == 0, capsys.readouterr().err
    header, *expected = (GOLDEN / f"{name}.jsonl").read_text().splitlines()
    assert recorded_name(json.loads(header)) == name
    written = (out / "metrics.jsonl").read_text().splitlines()
    rows = recorded_fields(written, expected)
    here = GOLDEN / "cpu" / cpu_kind() / f"{name}.jsonl"
    if rows != expected and here.is_file():
        kind_header, *kind_rows = here.read_text().splitlines()
        assert recorded_name(json.loads(kind_header)) == name
        # this CPU kind's own recording, byte for byte
        assert recorded_fields(written, kind_rows) == kind_rows
    elif rows != expected:
        # a kind with no rows of its own: the first rows, to rounding
        assert rows_agree(rows, expected, RTOL) is None, rows_agree(rows, expected, RTOL)
    # and its record leaves nothing for the code to pick: every value resolved
    record = json.loads((out / "config.json").read_text())
    assert [k for k, v in record.items() if v is None] == [] and record["algo"] == name
