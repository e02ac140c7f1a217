"""Record DQL-MCEP's losses, gradients and actions on fixed inputs, for
``tests/test_dql_speed.py`` to hold a faster formulation of the same math to.

Run once with the formulation that is the reference (it was: mcep at 590fbfb, before the DQL
speed work of issue 16):

    .venv/bin/python tests/golden/record_dql.py

Every gradient that one update of ``dql-mcep`` takes (the critic's, the target policy's and
both evaluation policies') is caught where it is taken, by wrapping ``gradient_step`` in the
module that calls it, and returned from the jitted update beside its results; so the
recording reads only the public update, whatever the implementation inside looks like.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
OUT = HERE / "dql-reference.npz"
sys.path.insert(0, str(HERE.parent))

OBS_DIM, ACT_DIM, BATCH = 11, 3, 64
HIDDEN, T_DIM = (64, 64, 64), 16
ETA_EVAL = (2.5, 5.0)
CANDIDATES = 9


def agent():
    from mcep.algos.dql import DQLConfig, make_dql
    from mcep.mcep import with_mcep

    cfg = DQLConfig(hidden=HIDDEN, t_dim=T_DIM, eval_candidates=CANDIDATES, grad_norm=1.0)
    return with_mcep(make_dql(cfg), list(ETA_EVAL), name="dql-mcep")


def inputs():
    """(initial state, batch, update key) from fixed seeds; the state is one step away from
    its initial values (one recorded-free update) so that the critic and its target differ."""
    import jax
    import jax.numpy as jnp
    from helpers import synthetic_arrays

    from mcep.algos.base import Batch, Spec

    algo = agent()
    # jitted: the same values as the eager init the file was recorded with (bitwise), in half
    # the time
    state = jax.jit(algo.init, static_argnums=1)(jax.random.PRNGKey(5), Spec(OBS_DIM, ACT_DIM))
    arrays = synthetic_arrays(BATCH, OBS_DIM, ACT_DIM, seed=7)
    batch = Batch(*(jnp.asarray(x) for x in arrays))
    # the program caught_update runs next (its gradients unused here)
    state, _, _ = caught_update(algo, state, batch, jax.random.PRNGKey(1), step=1000)
    return algo, state, batch, jax.random.PRNGKey(2)


def caught_update(algo, state, batch, key, step: int = 1005):
    """One update of ``algo`` (DQL-MCEP) with the base's gradients caught where they are taken:
    (new state, metrics, [(name, loss, gradient)] of the critic and target-policy steps)."""
    import jax
    import jax.numpy as jnp

    from mcep.algos import base, dql

    names = []
    original = base.gradient_step

    def run(state, batch, key, step):
        caught = []

        def catching(loss_fn, params, optimizer, opt_state, *args):
            grads, info = jax.grad(loss_fn, has_aux=True)(params, *args)
            name = "critic_loss" if "critic_loss" in info else "actor_loss"
            names.append(name)
            caught.append((info[name], grads))
            return original(loss_fn, params, optimizer, opt_state, *args)

        dql.gradient_step = catching
        try:
            new, metrics = algo.update(state, batch, key, step)
        finally:
            dql.gradient_step = original
        return new, metrics, caught  # the caught values leave the trace as outputs

    # ``step`` traced: the warm-up update of inputs() and the recorded one are one program
    # (compiled once; the tests' persistent cache finds the second)
    new, metrics, caught = jax.jit(run)(state, batch, key, jnp.int32(step))
    return new, metrics, [(n, loss, g) for n, (loss, g) in zip(names, caught, strict=True)]


def eval_gradients(algo, state, new_state, batch, key) -> list:
    """(loss, gradient) of each evaluation policy's step in that update: the base's
    ``policy_loss`` of the evaluation actor before the update (in ``state``) at its strength,
    against the updated critic (in ``new_state``), with the plug-in's keys."""
    import jax

    from mcep.mcep import EVAL_STREAM

    keys = jax.random.split(jax.random.fold_in(key, EVAL_STREAM), algo.num_eval)
    grad = jax.jit(jax.grad(algo.base.policy_loss, has_aux=True))  # one compile for all
    out = []
    for k, strength in enumerate(algo.eval_strengths):
        actor = jax.tree.map(lambda x, k=k: x[k], state.eval_actors)
        grads, info = grad(actor, new_state.base, batch, keys[k], strength)
        out.append((info["actor_loss"], grads))
    return out


def flat(tree) -> np.ndarray:
    import jax

    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(tree)])


def record() -> dict[str, np.ndarray]:
    import jax

    algo, state, batch, key = inputs()
    new, metrics, caught = caught_update(algo, state, batch, key)
    out = {f"metric/{k}": np.asarray(v) for k, v in metrics.items()}
    for name, loss, grads in caught:
        out[f"loss/{name}"] = np.asarray(loss)
        out[f"grad/{name}"] = flat(grads)
    for k, (loss, grads) in enumerate(eval_gradients(algo, state, new, batch, key)):
        out[f"loss/eval{k}"] = np.asarray(loss)
        out[f"grad/eval{k}"] = flat(grads)
    target = algo.base.deploy_params(state.base, algo.base.target_actor(state.base))
    obs = batch.observations[:8]
    act_key = jax.random.PRNGKey(3)
    out["act/target"] = np.asarray(jax.jit(algo.base.act)(target, obs, act_key))
    out["sample/target"] = np.asarray(jax.jit(algo.base.sample)(target, obs, act_key))
    return out


def main() -> int:
    out = record()
    np.savez(OUT, **out)
    for k, v in out.items():
        print(k, v.shape)
    return 0


if __name__ == "__main__":
    sys.exit(main())
