"""`--help` reads as flowing text and names every algorithm the registry builds."""

from mcep.cli import _tidy_tyro_help, main


def test_continuation_lines_of_field_docstrings_are_joined():
    from tyro import _strings

    _tidy_tyro_help()
    _tidy_tyro_help()  # idempotent
    assert _strings.remove_single_line_breaks("one two,\n    three four.") == "one two, three four."
    # paragraphs (blank lines) still separate
    assert _strings.remove_single_line_breaks("a\n\n    b") == "a\n\nb"


def test_train_help_lists_every_algorithm(capsys):
    from mcep.registry import entries

    assert main(["train", "--help"]) == 0
    text = capsys.readouterr().out.split("algorithms", 1)[1]
    listed = [ln.split()[0] for ln in text.splitlines()[1:] if ln.startswith("  ")]
    assert listed == list(entries())
    assert {"td3bc", "td3bc-mcep", "cql", "bc-10"} <= set(listed) and "cql-mcep" not in listed
