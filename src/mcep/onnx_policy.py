"""Run a policy exported by ``mcep export`` with onnxruntime and numpy only (no JAX).

``OnnxPolicy("policy.onnx")(obs)`` -> actions. For a DQL policy it draws the graph's noise
inputs (standard normals, standard Gumbels) from its own numpy generator; pass ``noise=...``
(and ``gumbel=...``) to supply them. This module must not import JAX, Flax or anything of mcep
that does: it is what a deployment machine runs (tests/test_export.py checks it with JAX
made unimportable).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class OnnxPolicy:
    """An exported policy and its ``policy.json`` (``info``)."""

    def __init__(self, onnx_path: str | Path, seed: int = 0):
        import onnxruntime as ort

        self.path = Path(onnx_path)
        self.info: dict = json.loads(self.path.with_suffix(".json").read_text())
        self.session = ort.InferenceSession(str(self.path), providers=["CPUExecutionProvider"])
        self.rng = np.random.default_rng(seed)

    def noise_inputs(self, batch: int) -> dict[str, np.ndarray]:
        """Fresh draws for every input besides the observations (none for MLP actors)."""
        feeds = {}
        for name, spec in self.info["inputs"].items():
            if name == "observations":
                continue
            shape = [batch if d == "batch" else int(d) for d in spec["shape"]]
            if name == "gumbel":
                feeds[name] = self.rng.gumbel(size=shape).astype(np.float32)
            else:
                feeds[name] = self.rng.standard_normal(shape, dtype=np.float32)
        return feeds

    def __call__(self, observations: np.ndarray, **inputs: np.ndarray) -> np.ndarray:
        """Actions (batch, act_dim) for observations (batch, obs_dim) or one (obs_dim,)."""
        obs = np.asarray(observations, np.float32)
        single = obs.ndim == 1
        obs = obs.reshape(1, -1) if single else obs
        feeds = {**self.noise_inputs(len(obs)), **inputs, "observations": obs}
        actions = self.session.run(["actions"], feeds)[0]
        return actions[0] if single else actions
