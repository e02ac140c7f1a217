"""mcep export: the ONNX model acts as mcep deploys, for every family, and runs without JAX."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcep.cli import main

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

TOL = 1e-5


def dataset_states(path, n: int = 256) -> np.ndarray:
    from mcep.data import load_dataset

    ds = load_dataset(str(path))
    idx = np.linspace(0, len(ds) - 1, n).astype(int)
    return np.asarray(ds.observations[idx], np.float32)


def dql_inputs(cfg, key, batch: int, act_dim: int) -> dict[str, np.ndarray]:
    """The numbers DQL's ``act`` draws from ``key``, laid out as the ONNX inputs."""
    import jax

    if cfg.eval_selection == "sample":
        z = jax.random.normal(key, (cfg.timesteps + 1, batch, act_dim))
        return {"noise": np.asarray(z).reshape(cfg.timesteps + 1, batch, 1, act_dim)}
    n = cfg.eval_candidates
    k_sample, k_pick = jax.random.split(key)
    z = np.asarray(jax.random.normal(k_sample, (cfg.timesteps + 1, batch * n, act_dim)))
    feeds = {"noise": z.reshape(cfg.timesteps + 1, batch, n, act_dim)}
    if cfg.eval_selection == "softmax":
        feeds["gumbel"] = np.asarray(jax.random.gumbel(k_pick, (batch, n)))
    return feeds


CASES = {
    "td3bc": {},
    "bc": {},
    "awac": {},
    "crr": {},
    "cql": {},
    "iql": {},
    "eql": {},
    "dql-softmax": {"eval_selection": "softmax", "eval_candidates": 7},
    "dql-argmax": {"eval_selection": "argmax", "eval_candidates": 7},
    "dql-sample": {"eval_selection": "sample"},
    # Humanoid-v5's action bound: every family scales its actions to it (README, Action bounds)
    "td3bc-b0.4": {"max_action": 0.4},
    "awac-b0.4": {"max_action": 0.4},
    "iql-b0.4": {"max_action": 0.4},
    "dql-argmax-b0.4": {"eval_selection": "argmax", "eval_candidates": 7, "max_action": 0.4},
}


@pytest.mark.parametrize("case", list(CASES))
def test_onnx_actions_equal_mcep_actions(case, hopper_random):
    """Freshly initialised networks of every family, a non-trivial state normalisation: the
    ONNX model's actions are mcep's deployed actions (clipped as the rollout clips them)."""
    import jax

    from mcep.algos.base import Spec
    from mcep.export import build_model
    from mcep.registry import build_agent, default_config

    algo = case.split("-")[0]
    hidden = (32, 32, 32) if algo == "dql" else (32, 32)
    settings = dict(CASES[case])
    bound = settings.pop("max_action", 1.0)
    cfg = dataclasses.replace(default_config(algo), hidden=hidden, **settings)
    agent = build_agent(algo, cfg)
    obs = dataset_states(hopper_random)
    spec = Spec(obs.shape[1], 3, bound)
    state = jax.jit(agent.init, static_argnums=1)(jax.random.PRNGKey(7), spec)
    params = jax.tree.map(lambda x: np.asarray(x[0]), agent.deploy_params(state))
    mean, std = obs.mean(0), obs.std(0) + 0.1
    low, high = -np.full(3, 0.8, np.float32), np.full(3, 0.9, np.float32)  # a real clip
    low, high = bound * low, bound * high
    model = build_model(agent.base.name, cfg, params, mean, std, low, high, max_action=bound)
    session = ort.InferenceSession(model.SerializeToString())

    key = jax.random.PRNGKey(11)
    expected = np.clip(np.asarray(agent.base.act(params, (obs - mean) / std, key)), low, high)
    feeds = {"observations": obs}
    if algo == "dql":
        feeds.update(dql_inputs(cfg, key, len(obs), 3))
    (got,) = session.run(["actions"], feeds)
    assert got.shape == expected.shape == (len(obs), 3)
    assert np.abs(got - expected).max() <= TOL
    # not a constant: the clip and the policy both shape the actions
    assert got.std(axis=0).min() > 1e-3
    assert (got <= high).all() and (got >= low).all()


@pytest.fixture(scope="module")
def td3bc_run(hopper_random, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "td3bc"
    argv = [
        "train", "td3bc-mcep", "--dataset", str(hopper_random), "--steps", "60",
        "--seeds", "0", "1", "--alpha-eval", "5", "10", "--hidden", "32", "32",
        "--batch-size", "32", "--eval-every", "30", "--log-every", "30",
        "--eval-episodes", "1", "--keep-checkpoints", "2", "--no-progress", "--out", str(out),
    ]  # fmt: skip
    assert main(argv) == 0
    return out


ROLLOUT = r"""
import sys, json
sys.modules["jax"] = None  # any import of JAX (or of Flax, which needs it) now fails
sys.modules["flax"] = None
import gymnasium as gym, numpy as np
from mcep.onnx_policy import OnnxPolicy
policy = OnnxPolicy(sys.argv[1])
env = gym.make(policy.info["env_id"])
returns = []
for j in range(2):
    obs, _ = env.reset(seed=int(sys.argv[2]) + j)
    total, done = 0.0, False
    while not done:
        obs, r, term, trunc, _ = env.step(policy(obs))
        total += float(r)
        done = term or trunc
    returns.append(total)
print(json.dumps({"returns": returns, "jax": sys.modules.get("jax") is not None}))
"""


@pytest.mark.slow
def test_export_command_trained_run(td3bc_run, hopper_random, tmp_path, capsys):
    import jax

    from mcep.policy_eval import make_policy_fn
    from mcep.rollout import evaluate_policies
    from mcep.rundir import load_latest

    out = tmp_path / "deploy" / "policy.onnx"
    argv = ["export", str(td3bc_run), "--policy", "evaluation:10", "--seed", "1"]
    assert main([*argv, "--step", "30", "--out", str(out)]) == 0, capsys.readouterr().err
    info = json.loads((tmp_path / "deploy" / "policy.json").read_text())
    assert info["obs_dim"] == 11 and info["act_dim"] == 3 and info["env_id"] == "Hopper-v5"
    assert (info["policy"], info["strength"], info["strength_name"]) == ("evaluation", 10, "alpha")
    assert (info["seed"], info["step"], info["algo"]) == (1, 30, "td3bc-mcep")
    assert Path(info["run"]) == td3bc_run.resolve()
    assert list(info["inputs"]) == ["observations"] and info["state_normalization"]

    # mcep's own action of that policy (seed 1, slot evaluation:10) at that checkpoint
    cfg, facts, agent, states, mean, std, step = load_latest(td3bc_run, step=30)
    assert step == 30
    params = jax.tree.map(lambda x: x[1:2, 2], jax.vmap(agent.deploy_params)(states))
    policy_fn = make_policy_fn(agent, mean, std)
    obs = dataset_states(hopper_random)
    mine = np.asarray(policy_fn(params, obs[None], jax.random.PRNGKey(0)))[0]
    (got,) = ort.InferenceSession(str(out)).run(["actions"], {"observations": obs})
    assert np.abs(got - np.clip(mine, -1, 1)).max() <= TOL
    # ...and not the latest checkpoint's, nor another seed's
    _, _, _, latest, *_ = load_latest(td3bc_run)
    other = jax.tree.map(lambda x: x[1:2, 2], jax.vmap(agent.deploy_params)(latest))
    assert (
        np.abs(np.asarray(policy_fn(other, obs[None], jax.random.PRNGKey(0)))[0] - got).max() > 1e-3
    )

    # A Gymnasium rollout with onnxruntime alone: JAX cannot be imported in that process.
    src = Path(__file__).resolve().parents[1] / "src"
    proc = subprocess.run(
        [sys.executable, "-c", ROLLOUT, str(out), "500"],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(src), "PATH": "/usr/bin:/bin"},
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not result["jax"]
    # mcep's rollout of the JAX policy from the same start states gives the same returns
    act = lambda o: np.asarray(policy_fn(params, o, jax.random.PRNGKey(0)))  # noqa: E731
    theirs = evaluate_policies("Hopper-v5", act, 1, 2, seed=500)[0]
    np.testing.assert_allclose(result["returns"], theirs, rtol=1e-4)


def test_export_bad_input(td3bc_run, tmp_path, capsys):
    def error(*args) -> str:
        capsys.readouterr()
        assert main(["export", str(td3bc_run), *args, "--out", str(tmp_path / "p.onnx")]) == 2
        return capsys.readouterr().err.strip()

    assert "matches no policy of this run" in error("--policy", "evaluation:7")
    assert "evaluation:5, evaluation:10" in error("--policy", "evaluation")
    assert "several evaluation policies" in error()
    assert "expected target, evaluation" in error("--policy", "best")
    assert "has seeds 0 1" in error("--policy", "target", "--seed", "4")
    assert "no checkpoint there (it has 30, 60)" in error("--policy", "target", "--step", "45")
    assert not (tmp_path / "p.onnx").exists() and not (tmp_path / "p.json").exists()

    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", "run.json"):
        (bare / name).write_text((td3bc_run / name).read_text())
    capsys.readouterr()
    assert main(["export", str(bare), "--out", str(tmp_path / "p.onnx")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mcep: error: ") and "no checkpoint yet" in err and err.count("\n") == 1


def test_export_cli_help(capsys):
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    text = capsys.readouterr().out
    for flag in ("--policy", "--seed", "--step", "--out"):
        assert flag in text
