"""Where a tanh-Gaussian policy (CRR's) acts at the action bound, on its dataset's own states.

    PJRT_NPROC=1 .venv/bin/python results/humanoid-v5/checks/crr_head.py RUN_DIR [STEP] \
        > results/humanoid-v5/checks/crr-head/<job>.json

On a fixed sample of the dataset's states (8192 rows, numpy seed 0), for the run's latest
checkpoint (or the one at STEP) and each seed and policy slot, per action dimension, the share
of states on which

- the deployed action, max_action * tanh(mean), is at the bound (|a| >= 0.995 max_action,
  tanh's argument past 3),
- one sample of the policy is at the bound,
- the dataset's own action is at the bound,

and the share of states on which some dimension's deployed action is, with each dimension's
actuator name from the environment's MuJoCo model. A policy whose deployed
actions sit at the bound on many more states than the data's do has learnt, in those
dimensions, a pre-tanh Gaussian so wide that its tanh piles its mass at both ends; its mean
then decides which end is deployed. Every number comes from the checkpoint and the dataset file
(`mcep results` tables the files in crr-head/).
"""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcep.data import load_dataset
from mcep.envs.mujoco import make_env
from mcep.rundir import load_latest

AT_BOUND = 0.995
STATES = 8192


def at_bound(actions: np.ndarray, bound: float) -> np.ndarray:
    """Per dimension, the share of rows with |action| >= AT_BOUND * bound."""
    return (np.abs(np.asarray(actions)) >= AT_BOUND * bound).mean(axis=0)


def main(run: Path, step: int | None) -> dict:
    cfg, facts, agent, states, obs_mean, obs_std, step = load_latest(run, step)
    ds = load_dataset(cfg.run.dataset)
    rows = np.sort(np.random.default_rng(0).choice(len(ds), min(STATES, len(ds)), replace=False))
    obs = jnp.asarray((ds.observations[rows] - obs_mean) / obs_std, jnp.float32)
    bound = float(cfg.run.max_action)
    data = at_bound(ds.actions[rows], bound)
    seeds = []
    for i, seed in enumerate(cfg.run.seeds):
        params = agent.deploy_params(jax.tree.map(lambda x, i=i: x[i], states))
        for j, slot in enumerate(agent.slots):
            actor = jax.tree.map(lambda x, j=j: x[j], params)
            deployed = np.asarray(agent.base.act(actor, obs, None))
            sampled = np.asarray(agent.base.sample(actor, obs, jax.random.PRNGKey(seed)))
            seeds.append(
                {
                    "seed": seed,
                    "policy": slot.role,
                    "strength": slot.strength,
                    "deployed_at_bound": at_bound(deployed, bound).round(4).tolist(),
                    "sample_at_bound": at_bound(sampled, bound).round(4).tolist(),
                    "states_with_a_deployed_dim_at_bound": round(
                        float((np.abs(deployed) >= AT_BOUND * bound).any(axis=1).mean()), 4
                    ),
                }
            )
    env = make_env(ds.env_id)
    model = env.unwrapped.model
    names = [model.actuator(i).name for i in range(model.nu)]
    env.close()
    return {
        "run": str(run),
        "step": step,
        "dataset": cfg.run.dataset,
        "normalize_states": json.loads((run / "config.json").read_text()).get("normalize_states"),
        "states": len(rows),
        "env_id": ds.env_id,
        "action_names": names,
        "at_bound": f"|a| >= {AT_BOUND} * {bound:g}",
        "data_at_bound": data.round(4).tolist(),
        "states_with_a_data_dim_at_bound": round(
            float((np.abs(ds.actions[rows]) >= AT_BOUND * bound).any(axis=1).mean()), 4
        ),
        "policies": seeds,
    }


if __name__ == "__main__":
    step = int(sys.argv[2]) if len(sys.argv) > 2 else None
    print(json.dumps(main(Path(sys.argv[1]), step), indent=1))
