"""Record this CPU kind's first-episode returns of the committed behaviour policies, the numbers
``tests/test_collect.py::test_committed_policies_reproduce_their_recorded_returns`` holds them
to on this kind (a NumPy policy's rollouts round otherwise on other BLAS kernels and part ways)::

    .venv/bin/python tests/golden/policy_returns_record.py [--kind NAME]

NAME (default: the most specific of golden.kind_names()) names ``cpu/NAME/policy_returns.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from golden import HERE, kind_names  # noqa: E402


def main(argv: list[str]) -> int:
    from mcep.collect.policies import (
        ASSETS,
        EVAL_SEED_BASE,
        episode_returns,
        load_policy,
        numpy_policy,
    )

    kind = argv[argv.index("--kind") + 1] if "--kind" in argv else kind_names()[0]
    returns: dict[str, dict[str, float]] = {}
    for env_dir in sorted(p for p in ASSETS.iterdir() if p.is_dir()):
        for role in ("medium", "expert"):
            if not (env_dir / f"{role}.npz").exists():
                continue
            arrays, info = load_policy(env_dir / role)
            policy = numpy_policy(arrays, info).act
            rets, _ = episode_returns(info["env_id"], policy, 1, EVAL_SEED_BASE)
            returns.setdefault(env_dir.name, {})[role] = float(rets[0])
            print(env_dir.name, role, float(rets[0]))
    out = {
        "recorded_with": "the first evaluation episode of each committed policy "
        "(mcep.collect.policies.episode_returns, seed EVAL_SEED_BASE), on this CPU kind, by "
        "tests/golden/policy_returns_record.py",
        "cpu_kind": kind,
        "returns": returns,
    }
    path = HERE / "cpu" / kind / "policy_returns.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
