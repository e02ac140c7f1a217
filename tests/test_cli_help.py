"""`--help` reads as flowing text and names every algorithm the registry builds."""

import re

from mcep.cli import _tidy_tyro_help, main


def test_continuation_lines_of_field_docstrings_are_joined():
    from tyro import _strings

    _tidy_tyro_help()
    _tidy_tyro_help()  # idempotent
    assert _strings.remove_single_line_breaks("one two,\n    three four.") == "one two, three four."
    # paragraphs (blank lines) still separate
    assert _strings.remove_single_line_breaks("a\n\n    b") == "a\n\nb"


def test_train_help_lists_every_base_algorithm(capsys):
    from mcep.registry import BASES

    try:
        main(["train", "--help"])
    except SystemExit as e:
        assert e.code == 0
    text = re.sub(r"[│\s]+", " ", capsys.readouterr().out)
    algo_help = text.split("--algo STR", 1)[1].split("(default: td3bc-mcep)", 1)[0]
    for base in BASES:
        assert re.search(rf"\b{re.escape(base)}\b", algo_help), base
