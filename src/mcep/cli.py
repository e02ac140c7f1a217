"""The ``mcep`` command: a thin dispatcher over per-command modules.

Each command lives in its own module as ``main(argv: list[str]) -> int`` and builds its own
flags from a dataclass with tyro, so ``mcep CMD --help`` documents every flag. Modules are
imported lazily: ``mcep --help`` must not pay for importing JAX.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

from mcep.errors import UserError

# command words -> (module, function, one-line summary)
COMMANDS: dict[tuple[str, ...], tuple[str, str, str]] = {
    ("train",): (
        "mcep.train",
        "main",
        "train an algorithm (td3bc, awac, dql, ...), plain or with MCEP",
    ),
    ("evaluate",): ("mcep.evaluate", "main", "evaluate the latest checkpoint of a run"),
    ("export",): ("mcep.export", "main", "one deployed policy of a run as an ONNX model"),
    ("demo",): ("mcep.demo", "main", "make a small dataset, train TD3BC-MCEP, print scores"),
    ("bench",): ("mcep.bench", "main", "measure update throughput at the paper's sizes"),
    ("sweep",): ("mcep.sweep", "main", "a grid of training runs from a TOML file, here or on Ray"),
    ("choose",): ("mcep.choose", "main", "choose the evaluation strength offline (FQE)"),
    ("report",): ("mcep.report", "main", "score table over seeds and training curves of a run"),
    ("table",): ("mcep.report", "table_main", "datasets x algorithms score table over runs"),
    ("maze",): ("mcep.experiments.maze", "main", "the paper's toy maze (Figure 3)"),
    ("results",): ("mcep.results", "main", "regenerate results/ tables and figures from raw files"),
    ("data", "info"): ("mcep.data.cli", "info_main", "describe a D4RL file or Minari dataset"),
    ("data", "collect"): ("mcep.collect", "collect_main", "train SAC, keep checkpoints+buffer"),
    ("data", "make"): ("mcep.collect", "make_main", "make a D4RL-style dataset"),
    ("data", "runs"): ("mcep.collect.progress", "runs_main", "where SAC collection runs stand"),
    ("data", "policies"): (
        "mcep.collect.progress",
        "policies_main",
        "committed behaviour policies",
    ),
}


def _usage() -> str:
    lines = ["usage: mcep COMMAND [options]   (mcep COMMAND --help for its options)", ""]
    lines.append("commands:")
    for words, (_, _, summary) in COMMANDS.items():
        lines.append(f"  {' '.join(words):<14} {summary}")
    return "\n".join(lines)


def _tidy_tyro_help() -> None:
    """Make tyro join the continuation lines of multi-line field docstrings.

    tyro 1.0 removes single line breaks *before* it dedents a field's docstring, so every
    indented continuation line starts a new line in ``--help``. Dedenting first (what
    ``inspect.cleandoc`` does) gives flowing paragraphs. Harmless if tyro changes.
    """
    import inspect

    try:
        from tyro import _strings
    except ImportError:  # pragma: no cover
        return
    original = getattr(_strings, "remove_single_line_breaks", None)
    if original is None or getattr(original, "_mcep_tidy", False):
        return

    def tidy(helptext: str) -> str:
        return original(inspect.cleandoc(helptext))

    tidy._mcep_tidy = True  # type: ignore[attr-defined]
    _strings.remove_single_line_breaks = tidy


def _short_warnings() -> None:
    """mcep's own warnings as one line each, ``mcep: warning: ...``."""
    import warnings

    from mcep.errors import McepWarning

    plain = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, McepWarning):
            print(f"mcep: warning: {message}", file=file or sys.stderr)
        else:
            plain(message, category, filename, lineno, file, line)

    warnings.showwarning = show


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        from mcep import __version__

        print(__version__)
        return 0
    # Compiled XLA programs are cached on disk, so a second run of the same shapes starts in
    # seconds; set MCEP_NO_COMPILE_CACHE=1 to turn it off.
    if not os.environ.get("MCEP_NO_COMPILE_CACHE"):
        default = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mcep" / "xla"
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(default))
    for n in (2, 1):
        words = tuple(argv[:n])
        if words in COMMANDS:
            module_name, func_name, _ = COMMANDS[words]
            rest = argv[n:]
            break
    else:
        print(f"mcep: error: unknown command {' '.join(argv[:2])!r}\n", file=sys.stderr)
        print(_usage(), file=sys.stderr)
        return 2
    _tidy_tyro_help()
    _short_warnings()
    try:
        func = getattr(importlib.import_module(module_name), func_name)
        return int(func(rest) or 0)
    except UserError as err:
        print(f"mcep: error: {err}", file=sys.stderr)
        return getattr(err, "exit_code", 2)
    except BrokenPipeError:  # e.g. `mcep data info X | head`
        sys.stderr.close()
        return 0
    except OSError as err:  # a write that failed: full or read-only disk, permissions
        where = f"{err.filename}: " if err.filename else ""
        print(f"mcep: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mcep: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
