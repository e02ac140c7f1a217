"""Record the digests of short SAC collection runs that ``tests/test_sac.py`` holds the online
loop to, byte for byte.

Run once with the code whose numbers must not change (here: the loop before the
collection-speed work, commit 590fbfb, checked out at OLD)::

    PYTHONPATH=OLD/src .venv/bin/python tests/golden/sac_record.py

Each case is a ``mcep data collect`` run (``train_sac``) to its ``steps``; its digest is the
sha256 of the final SAC state and of every file the run leaves (replay rows, policy snapshots,
checkpoint, progress rows), wall-clock fields dropped. The same case stopped at ``stop_at``
and resumed is recorded too and must give the same digest. Bits depend on the machine kind
and the JAX/XLA build, so the fixture names them and the test is skipped on others.
"""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).parent
FIXTURE = HERE / "sac_collect.json"
# wall-clock fields: the only ones that differ between two runs of the same seed
CLOCK_KEYS = ("time", "steps_per_s")

# fields of every case's CollectConfig
COMMON = dict(env_id="Hopper-v5", eval_every=500, eval_episodes=1, progress=False)
# name -> (its other CollectConfig fields, SACConfig fields, step of the simulated kill)
CASES: dict[str, tuple[dict[str, Any], dict[str, Any], int]] = {
    # the recipe's networks and batch; learning starts early, so a batch often holds the
    # newest row (the loop must not start an update before that row exists)
    "hopper": (dict(steps=2000, start_steps=200, checkpoint_every=500), {}, 1300),
    # a 300-row ring that wraps many times: the slot being written holds an old row
    "hopper-ring": (
        dict(steps=1500, start_steps=100, buffer_size=300, checkpoint_every=400),
        dict(hidden=(64, 64), batch_size=64),
        1100,
    ),
}


def case_config(name: str, out: Path):
    from mcep.algos.sac import SACConfig
    from mcep.collect.sac_run import CollectConfig

    fields, sac, _ = CASES[name]
    return CollectConfig(out=out, sac=SACConfig(**sac), **COMMON, **fields)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _without_clock(text: str) -> bytes:
    """JSON lines (or one JSON object) with the wall-clock fields removed."""
    rows = [json.loads(ln) for ln in text.splitlines() if ln.strip()]
    rows = [{k: v for k, v in r.items() if k not in CLOCK_KEYS} for r in rows]
    return "\n".join(json.dumps(r, sort_keys=True) for r in rows).encode()


def run_digest(run: Path, state=None) -> dict[str, str]:
    """sha256 of every file of ``run`` and of the final state (``train_sac``'s summary)."""
    from flax import serialization

    digest = {} if state is None else {"final_state": _sha(serialization.to_bytes(state))}
    for path in sorted(p for p in run.rglob("*") if p.is_file()):
        rel = path.relative_to(run).as_posix()
        clocked = path.name in ("progress.jsonl", "meta.json")
        if clocked:
            data = _without_clock(path.read_text())
        elif path.suffix == ".json":
            data = _without_added_keys(path.read_text())
        else:
            data = path.read_bytes()
        digest[rel] = _sha(data)
    return digest


# Keys that records gained after the fixture was recorded (with the code before the speed
# work); each file is hashed as it would be without them, written as the run writes its JSON.
ADDED_KEYS = ("xla_threads",)


def _without_added_keys(text: str) -> bytes:
    obj = json.loads(text)
    if isinstance(obj, dict):
        obj = {k: v for k, v in obj.items() if k not in ADDED_KEYS}
    return json.dumps(obj, indent=1, sort_keys=True).encode()


def run_case(name: str, out: Path, interrupted: bool = False) -> dict[str, str]:
    from mcep.collect.sac_run import train_sac

    cfg = case_config(name, out)
    if interrupted:
        train_sac(cfg, stop_at=CASES[name][2])  # dies with no final save
    return run_digest(out, train_sac(cfg)["state"])


def machine() -> dict[str, str]:
    """What the bits depend on besides the code."""
    import jax
    import jaxlib
    import mujoco
    import numpy

    return {
        "machine": platform.machine(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": numpy.__version__,
        "mujoco": mujoco.__version__,
    }


def main(argv: list[str]) -> int:
    """``--cpu-kind KIND``: record that kind's own digests (under cpu/KIND/, KIND one of
    golden.kind_names(); the old code may not know mcep.cores, so the kind is given)."""
    import mcep

    kind = argv[argv.index("--cpu-kind") + 1] if "--cpu-kind" in argv else None
    out = {"recorded_with": "PYTHONPATH=OLD/src python tests/golden/sac_record.py"}
    if kind:
        out["recorded_with"] += f" --cpu-kind {kind}"
    src = Path(mcep.__file__).parent
    head = subprocess.run(["git", "-C", src, "rev-parse", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", src, "status", "--porcelain", "."], capture_output=True)
    out["code_commit"] = head.stdout.strip() + (" (modified)" if dirty.stdout.strip() else "")
    out["versions"] = machine() | ({"cpu_kind": kind} if kind else {})
    out["cases"] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in CASES:
            full = run_case(name, Path(tmp) / name)
            resumed = run_case(name, Path(tmp) / f"{name}-resumed", interrupted=True)
            assert full == resumed, f"{name}: the resumed run differs from the full one"
            out["cases"][name] = full
            print(name, len(full), "digests")
    path = HERE / "cpu" / kind / "sac_collect.json" if kind else FIXTURE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
