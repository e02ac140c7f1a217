"""``mcep export``: one deployed policy of a run as an ONNX model, runnable without JAX.

The graph is written node by node with ``onnx.helper`` from the checkpoint's Flax parameters
(an MLP is MatMul + Add + activation), not traced from JAX: every network here is a few dense
layers, so the graph is small, its ops are the plainest ONNX has (opset 17, any runtime), and
the only packages needed are ``onnx`` to write it and ``onnxruntime`` to run it.

What the model computes is what ``mcep evaluate`` deploys (``Algorithm.act``), then the clip to
the environment's action range that the rollout applies:

- input ``observations``: raw observations, float32 (batch, obs_dim); the run's state
  normalisation ``(s - mean) / std`` is inside the graph;
- output ``actions``: float32 (batch, act_dim), in the environment's action range;
- TD3+BC, BC: ``tanh(MLP(s))``; AWAC, CRR, CQL (tanh-Gaussian): ``tanh(mean(s))``; IQL, EQL
  (Gaussian with a tanh'd mean): ``mean(s)``. No randomness: these take no other input;
- DQL: the 5-step reverse diffusion chain, unrolled, for N candidate actions per state, then
  the pick the run was configured with (``eval_selection``): ``softmax`` (N = eval_candidates,
  one candidate drawn with probability softmax(min-Q / temperature), by the Gumbel-max trick),
  ``argmax`` (the highest min-Q) or ``sample`` (N = 1, the chain's single draw, no critic).
  The randomness is explicit: input ``noise`` (T + 1, batch, N, act_dim) of standard normals
  (``noise[0]`` is x_T, ``noise[t + 1]`` the noise added by the reverse step from diffusion
  time t, as ``mcep.algos.dql.reverse_sample`` reads it; t = 0 adds none) and, for softmax only,
  ``gumbel`` (batch, N) of standard Gumbel draws ``-log(-log(U))``. Given the same numbers the
  model's action equals mcep's own; ``policy.json`` lists the inputs and their shapes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from mcep.errors import UserError

OPSET = 17
IR_VERSION = 8  # the IR of opset 17: loadable by onnxruntime >= 1.12
DETERMINISTIC = ("td3bc", "bc", "bc-10")
TANH_GAUSSIAN = ("awac", "crr", "cql")
GAUSSIAN = ("iql", "eql")


class Graph:
    """An ONNX graph under construction: named constants, nodes with one output each."""

    def __init__(self):
        self.nodes: list = []
        self.initializers: dict[str, Any] = {}
        self._count = 0

    def const(self, name: str, value) -> str:
        from onnx import numpy_helper

        if name not in self.initializers:
            arr = np.asarray(value)
            arr = arr.astype(np.int64 if arr.dtype.kind in "iu" else np.float32)
            self.initializers[name] = numpy_helper.from_array(arr, name)
        return name

    def op(self, op_type: str, *inputs: str, **attrs) -> str:
        from onnx import helper

        self._count += 1
        out = f"{op_type.lower()}_{self._count}"
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def dense(self, x: str, layer: dict, name: str) -> str:
        kernel = self.const(f"{name}/kernel", layer["kernel"])
        bias = self.const(f"{name}/bias", layer["bias"])
        return self.op("Add", self.op("MatMul", x, kernel), bias)

    def mish(self, x: str) -> str:
        # x * tanh(softplus(x)), as jax.nn.mish; the composed form runs on any opset.
        return self.op("Mul", x, self.op("Tanh", self.op("Softplus", x)))

    def mlp(self, x: str, layers: dict, name: str, activation: str, activate_final: bool) -> str:
        ordered = _ordered_layers(layers)
        for i, (key, layer) in enumerate(ordered):
            x = self.dense(x, layer, f"{name}/{key}")
            if i + 1 < len(ordered) or activate_final:
                x = self.mish(x) if activation == "mish" else self.op("Relu", x)
        return x


def _ordered_layers(layers: dict) -> list[tuple[str, dict]]:
    """Flax's ``Dense_0, Dense_1, ...`` (or ``TorchDense_i``) in index order, not name order
    (``Dense_10`` sorts before ``Dense_2``)."""
    return sorted(layers.items(), key=lambda kv: int(kv[0].rsplit("_", 1)[1]))


# ----------------------------------------------------------------------------------------------
# the deployed policy of each family, from its deploy parameters (numpy, one policy)


def _actor_graph(g: Graph, family: str, params: dict, s: str, max_action: float) -> str:
    p = params["params"]
    if family in DETERMINISTIC:
        a = g.op("Tanh", g.mlp(s, p["MLP_0"], "actor", "relu", activate_final=False))
    else:
        h = g.mlp(s, p["MLP_0"], "actor", "relu", activate_final=True)
        mean = g.dense(h, p["Dense_0"], "actor/mean")
        # AWAC/CRR/CQL deploy tanh of the pre-squash mean; IQL/EQL's mean is tanh'd in the net.
        a = g.op("Tanh", mean)
    if max_action != 1.0:  # every family: max_action * tanh(.)
        a = g.op("Mul", a, g.const("max_action", np.float32(max_action)))
    return a


def _dql_graph(
    g: Graph, cfg, params: dict, s: str, obs_dim: int, act_dim: int, max_action: float
) -> tuple[str, list]:
    """The reverse chain for N candidates per state and the configured pick; returns the
    action and the extra graph inputs (noise, gumbel)."""
    import jax.numpy as jnp
    from onnx import TensorProto, helper

    from mcep.algos.dql import make_schedule
    from mcep.nets import TorchMLP, sinusoidal_embedding

    steps = cfg.timesteps
    n = 1 if cfg.eval_selection == "sample" else cfg.eval_candidates
    actor = params["actor"]["params"]
    sched = make_schedule(steps, cfg.beta_min, cfg.beta_max)
    noise = "noise"
    inputs = [
        helper.make_tensor_value_info(noise, TensorProto.FLOAT, [steps + 1, "batch", n, act_dim])
    ]

    # Candidate c of state b is row b * N + c, as jnp.repeat(obs, N, axis=0) orders them.
    rep = g.op(
        "Expand", g.op("Unsqueeze", s, g.const("axes_1", [1])), g.const("shape_1n1", [1, n, 1])
    )
    obs_rep = g.op("Reshape", rep, g.const("shape_rows_obs", [-1, obs_dim]))
    chain = g.op("Reshape", noise, g.const("shape_chain", [steps + 1, -1, act_dim]))
    x = g.op("Gather", chain, g.const("idx_0", np.asarray(0, np.int64)), axis=0)
    rows = g.op("Shape", x, start=0, end=1)
    lim_lo, lim_hi = g.const("-max_action", -max_action), g.const("max_action", max_action)
    time_mlp = TorchMLP((2 * cfg.t_dim, cfg.t_dim))
    for i in range(steps - 1, -1, -1):
        # The time features depend on the step only: computed here by the net's own layers.
        temb = time_mlp.apply(
            {"params": actor["time_mlp"]}, sinusoidal_embedding(jnp.full((1,), i), cfg.t_dim)
        )
        t_shape = g.op("Concat", rows, g.const("t_dim", [cfg.t_dim]), axis=0)
        t_feat = g.op("Expand", g.const(f"temb_{i}", np.asarray(temb)), t_shape)
        h = g.op("Concat", x, t_feat, obs_rep, axis=1)
        h = g.mlp(h, actor["mid"], "actor/mid", "mish", activate_final=True)
        eps = g.dense(h, actor["final"], "actor/final")
        x0 = g.op(
            "Sub",
            g.op("Mul", x, g.const(f"c_recip_{i}", sched.sqrt_recip_alphas_cumprod[i])),
            g.op("Mul", eps, g.const(f"c_recipm1_{i}", sched.sqrt_recipm1_alphas_cumprod[i])),
        )
        x0 = g.op("Clip", x0, lim_lo, lim_hi)
        mean = g.op(
            "Add",
            g.op("Mul", x0, g.const(f"c_pm1_{i}", sched.posterior_mean_coef1[i])),
            g.op("Mul", x, g.const(f"c_pm2_{i}", sched.posterior_mean_coef2[i])),
        )
        if i > 0:  # the last step adds no noise
            std = jnp.exp(0.5 * sched.posterior_log_variance[i])
            z = g.op("Gather", chain, g.const(f"idx_{i + 1}", np.asarray(i + 1)), axis=0)
            mean = g.op("Add", mean, g.op("Mul", z, g.const(f"std_{i}", std)))
        x = mean
    candidates = g.op("Clip", x, lim_lo, lim_hi)  # (B * N, A)
    if cfg.eval_selection == "sample":
        return candidates, inputs

    critic = params["critic"]["params"]["VmapMishCritic_0"]["TorchMLP_0"]
    h = g.op("Concat", obs_rep, candidates, axis=1)
    ordered = _ordered_layers(critic)
    for k, (key, layer) in enumerate(ordered):
        # Both critics at once: kernels (2, in, out) broadcast over the rows (numpy matmul).
        bias = np.asarray(layer["bias"])[:, None, :]
        h = g.op("Add", g.op("MatMul", h, g.const(f"critic/{key}/kernel", layer["kernel"])),
                 g.const(f"critic/{key}/bias", bias))  # fmt: skip
        if k + 1 < len(ordered):
            h = g.mish(h)
    q = g.op("ReduceMin", h, axes=[0], keepdims=0)  # (B * N, 1): the pessimistic value
    q = g.op("Reshape", q, g.const("shape_bn", [-1, n]))
    if cfg.eval_selection == "softmax":
        inputs.append(helper.make_tensor_value_info("gumbel", TensorProto.FLOAT, ["batch", n]))
        # jax.random.categorical: argmax(gumbel + logits)
        q = g.op("Add", "gumbel", g.op("Div", q, g.const("temperature", cfg.eval_temperature)))
    idx = g.op("ArgMax", q, axis=1, keepdims=1)  # (B, 1)
    idx = g.op(
        "Expand",
        g.op("Unsqueeze", idx, g.const("axes_2", [2])),
        g.const("shape_11a", [1, 1, act_dim]),
    )
    per_state = g.op("Reshape", candidates, g.const("shape_bna", [-1, n, act_dim]))
    picked = g.op("GatherElements", per_state, idx, axis=1)  # (B, 1, A)
    return g.op("Reshape", picked, g.const("shape_ba", [-1, act_dim])), inputs


def build_model(
    algo_family: str,
    cfg: Any,
    params: dict,
    obs_mean: np.ndarray,
    obs_std: np.ndarray,
    action_low: np.ndarray,
    action_high: np.ndarray,
    metadata: dict | None = None,
    max_action: float = 1.0,
):
    """The ONNX model of one deployed policy (``params``: its deploy parameters as numpy;
    ``max_action``: the run's action bound, what its policies scale their actions to)."""
    import onnx
    from onnx import TensorProto, helper

    obs_dim, act_dim = int(np.size(obs_mean)), int(np.size(action_low))
    g = Graph()
    s = g.op("Sub", "observations", g.const("obs_mean", obs_mean))
    s = g.op("Div", s, g.const("obs_std", obs_std))
    inputs = [helper.make_tensor_value_info("observations", TensorProto.FLOAT, ["batch", obs_dim])]
    if algo_family == "dql":
        a, extra = _dql_graph(g, cfg, params, s, obs_dim, act_dim, max_action)
        inputs += extra
    elif algo_family in (*DETERMINISTIC, *TANH_GAUSSIAN, *GAUSSIAN):
        a = _actor_graph(g, algo_family, params, s, max_action)
    else:
        raise UserError(f"no ONNX export for {algo_family} (supported: {', '.join(FAMILIES)})")
    # np.clip(a, low, high), as the rollout sends actions to the environment.
    a = g.op("Max", a, g.const("action_low", action_low))
    g.nodes.append(helper.make_node("Min", [a, g.const("action_high", action_high)], ["actions"]))
    outputs = [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["batch", act_dim])]
    graph = helper.make_graph(
        g.nodes, "mcep_policy", inputs, outputs, list(g.initializers.values())
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name="mcep",
        ir_version=IR_VERSION,
    )
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value if isinstance(value, str) else json.dumps(value)
    onnx.checker.check_model(model, full_check=True)
    return model


FAMILIES = (*DETERMINISTIC, *TANH_GAUSSIAN, *GAUSSIAN, "dql")


def deploy_description(family: str, cfg: Any, max_action: float = 1.0) -> str:
    """What the exported graph computes, in words (policy.json's ``deploy``)."""
    b = "" if max_action == 1.0 else f"{max_action:g} "  # the run's action bound
    if family in DETERMINISTIC:
        return f"{b}tanh(MLP(s)): the deterministic actor"
    if family in TANH_GAUSSIAN:
        return f"{b}tanh(mean(s)): the tanh-Gaussian actor's mode, as mcep deploys it"
    if family in GAUSSIAN:
        return f"mean(s): the Gaussian actor's ({b}tanh'd) mean, as mcep deploys it"
    if cfg.eval_selection == "sample":
        return f"one draw of the {cfg.timesteps}-step reverse diffusion chain, noise as input"
    pick = (
        f"one drawn with probability softmax(min-Q / {cfg.eval_temperature:g}) by Gumbel-max "
        "(gumbel as input)"
        if cfg.eval_selection == "softmax"
        else "the one of highest min-Q"
    )
    return (
        f"{cfg.eval_candidates} draws of the {cfg.timesteps}-step reverse diffusion chain (noise "
        f"as input), {pick}"
    )


def input_description(family: str, cfg: Any, obs_dim: int, act_dim: int) -> dict:
    inputs = {
        "observations": {
            "shape": ["batch", obs_dim],
            "dtype": "float32",
            "what": "raw environment observations (the run's state normalisation is inside)",
        }
    }
    if family == "dql":
        n = 1 if cfg.eval_selection == "sample" else cfg.eval_candidates
        inputs["noise"] = {
            "shape": [cfg.timesteps + 1, "batch", n, act_dim],
            "dtype": "float32",
            "what": "standard normal draws: [0] is x_T, [t + 1] the noise added by the reverse "
            "step from diffusion time t (t = 0 adds none)",
        }
        if cfg.eval_selection == "softmax":
            inputs["gumbel"] = {
                "shape": ["batch", n],
                "dtype": "float32",
                "what": "standard Gumbel draws -log(-log(U)), U ~ Uniform(0, 1)",
            }
    return inputs


# ----------------------------------------------------------------------------------------------
# the command


@dataclass
class ExportConfig:
    """Export one deployed policy of a run as an ONNX model (and policy.json beside it)."""

    run: Annotated[str, tyro.conf.Positional]
    """Run directory written by ``mcep train``."""
    policy: str | None = None
    """Which policy: "target", "evaluation" (the run's only one) or "evaluation:STRENGTH" (e.g.
    evaluation:10). Default: the only evaluation policy, or the target of a plain run."""
    seed: int | None = None
    """Which of the run's seeds (default: its first)."""
    step: int | None = None
    """The checkpoint at this step (default: the latest)."""
    out: str = "policy.onnx"
    """The ONNX file to write; policy.json (what it is, where from) goes beside it as
    OUT with the suffix .json."""


def choose_slot(slots, policy: str | None) -> int:
    """The index of ``policy`` among the run's slots (one-line errors for no or many)."""
    from mcep.evaluate import select_slots

    if policy is None:
        evals = [i for i, s in enumerate(slots) if s.role == "evaluation"]
        if len(evals) > 1:
            names = ", ".join(f"evaluation:{slots[i].strength:g}" for i in evals)
            raise UserError(f"the run has several evaluation policies; give --policy ({names})")
        return evals[0] if evals else 0
    role = policy.partition(":")[0]
    if role not in ("target", "evaluation"):
        raise UserError(f"--policy {policy!r}: expected target, evaluation or evaluation:STRENGTH")
    try:
        chosen = select_slots(slots, policy)
    except ValueError:
        raise UserError(f"--policy {policy!r}: strength must be a number") from None
    if len(chosen) > 1:
        names = ", ".join(f"{slots[i].role}:{slots[i].strength:g}" for i in chosen)
        raise UserError(f"--policy {policy!r} matches several policies ({names}); name one")
    return chosen[0]


def export_policy(
    run_dir: str | Path,
    out: str | Path,
    policy: str | None = None,
    seed: int | None = None,
    step: int | None = None,
) -> dict:
    """Write ``out`` (ONNX) and its policy.json; returns the policy.json record."""
    import jax

    from mcep import __version__
    from mcep.checkpoint import atomic_write_bytes
    from mcep.envs import make_env
    from mcep.rundir import load_latest, write_json

    run_dir, out = Path(run_dir), Path(out)
    cfg, facts, agent, states, obs_mean, obs_std, step = load_latest(run_dir, step)
    seeds = list(cfg.run.seeds)
    seed = seeds[0] if seed is None else seed
    if seed not in seeds:
        raise UserError(f"--seed {seed}: {run_dir} has seeds {' '.join(map(str, seeds))}")
    j = choose_slot(agent.slots, policy)
    slot = agent.slots[j]
    family = agent.base.name
    if family not in FAMILIES:
        raise UserError(f"{run_dir} ({cfg.algo}): no ONNX export for {family}")
    i = seeds.index(seed)
    params = jax.tree.map(
        lambda x: np.asarray(x[i, j], np.float32), jax.vmap(agent.deploy_params)(states)
    )
    if not all(np.isfinite(x).all() for x in jax.tree.leaves(params)):
        raise UserError(
            f"{run_dir}: seed {seed}'s {slot.role} policy at step {step} is not finite (the seed "
            "diverged); export another seed or an earlier --step"
        )
    env = make_env(facts["env_id"])
    low = np.asarray(env.action_space.low, np.float32).reshape(-1)
    high = np.asarray(env.action_space.high, np.float32).reshape(-1)
    env.close()
    record = {
        "format": "mcep-onnx-policy/1",
        "onnx": out.name,
        "run": str(run_dir.resolve()),
        "algo": cfg.algo,
        "env_id": facts["env_id"],
        "obs_dim": int(facts["obs_dim"]),
        "act_dim": int(facts["act_dim"]),
        "action_low": low.tolist(),
        "action_high": high.tolist(),
        "policy": slot.role,
        "strength": slot.strength,
        "strength_name": agent.base.strength_name,
        "seed": seed,
        "step": step,
        "deploy": deploy_description(family, cfg.params, cfg.run.max_action),
        "max_action": cfg.run.max_action,
        "state_normalization": bool(agent.base.uses_state_normalization),
        "inputs": input_description(family, cfg.params, facts["obs_dim"], facts["act_dim"]),
        "outputs": {"actions": {"shape": ["batch", int(facts["act_dim"])], "dtype": "float32"}},
        "opset": OPSET,
        "mcep_version": __version__,
    }
    meta = {k: record[k] for k in ("algo", "env_id", "policy", "strength", "seed", "step")}
    model = build_model(
        family, cfg.params, params, obs_mean, obs_std, low, high, meta, cfg.run.max_action
    )
    data = model.SerializeToString()
    record["sha256"] = hashlib.sha256(data).hexdigest()
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, lambda f: f.write(data))
    write_json(policy_json_path(out), record)
    return record


def policy_json_path(onnx_path: str | Path) -> Path:
    return Path(onnx_path).with_suffix(".json")


def main(argv: list[str]) -> int:
    args = tyro.cli(ExportConfig, args=argv, prog="mcep export")
    try:
        import onnx  # noqa: F401
    except ImportError:
        raise UserError("mcep export needs the onnx package: pip install 'mcep[export]'") from None
    record = export_policy(args.run, args.out, args.policy, args.seed, args.step)
    print(
        f"{args.out}: {record['algo']} {record['policy']} ({record['strength_name']}="
        f"{record['strength']:g}), seed {record['seed']}, step {record['step']}, "
        f"{record['env_id']}; inputs {', '.join(record['inputs'])}; "
        f"described in {policy_json_path(args.out)}"
    )
    return 0
