"""The MCEP plug-in identity, for every base algorithm with an MCEP variant: evaluation policies
train on the base's critic but never change it. The same batches through the same scan give
the base state (critic, its target, target policy, EMA or V, optimiser states) and the base's
metrics bitwise as a run of the base alone, while the evaluation policies do learn."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import synthetic_arrays

from mcep.algos.awac import AWACConfig, make_awac
from mcep.algos.base import Batch, Spec
from mcep.algos.crr import CRRConfig, make_crr
from mcep.algos.dql import DQLConfig, make_dql
from mcep.algos.eql import EQLConfig, make_eql
from mcep.algos.iql import IQLConfig, make_iql
from mcep.algos.td3bc import TD3BCConfig, make_td3bc
from mcep.mcep import AgentState, with_mcep
from mcep.train import initial_states

SPEC = Spec(obs_dim=3, act_dim=2)
HIDDEN = (16, 16)
STEPS = 20  # ten TD3BC policy steps (delay 2); DQL's EMA moves from step 4 on
SEEDS = (0, 1)

# name -> (a fresh base algorithm, the evaluation strengths of its MCEP variant)
BASES = {
    "td3bc": (lambda: make_td3bc(TD3BCConfig(hidden=HIDDEN, alpha_target=2.5)), (5.0, 10.0)),
    "awac": (lambda: make_awac(AWACConfig(hidden=HIDDEN, lambda_target=1.0)), (0.3, 0.6)),
    "dql": (
        lambda: make_dql(
            DQLConfig(hidden=HIDDEN, t_dim=4, ema_start=4, ema_every=2, eta_target=1.0)
        ),
        (2.5, 5.0),
    ),
    "iql": (
        lambda: make_iql(IQLConfig(hidden=HIDDEN, beta_target=3.0, decay_steps=STEPS)),
        (5.0, 10.0),
    ),
    "eql": (
        lambda: make_eql(EQLConfig(hidden=HIDDEN, beta_target=3.0, decay_steps=STEPS)),
        (5.0, 10.0),
    ),
    "crr": (lambda: make_crr(CRRConfig(hidden=HIDDEN, beta_target=1.0)), (0.3, 0.6)),
}


def test_every_base_with_an_mcep_variant_is_covered():
    from mcep.registry import entries

    assert set(BASES) == {n.removesuffix("-mcep") for n in entries() if n.endswith("-mcep")}


KEYS = jnp.stack([jax.random.PRNGKey(s) for s in SEEDS])


def without_evaluation_policies(state: AgentState) -> AgentState:
    """The initial state of the base alone (``with_mcep(base)``, no strengths) from that of an
    MCEP agent: ``init`` gives its base the same state either way (one compile instead of two,
    which for DQL is most of this test's time)."""
    empty = lambda tree: jax.tree.map(lambda x: x[:, :0], tree)  # noqa: E731 (seeds, k, ...)
    return AgentState(state.base, empty(state.eval_actors), empty(state.eval_opt))


def run(agent, initial):
    """(final state, per-step metrics) of STEPS updates of both seeds from ``initial``,
    vmapped, on batches drawn as the training loop draws them (fold_in(seed key, step))."""
    data = tuple(jnp.asarray(x) for x in synthetic_arrays(256, SPEC.obs_dim, SPEC.act_dim))

    def one_seed(state, seed_key, step):
        k_sample, k_update = jax.random.split(jax.random.fold_in(seed_key, step))
        idx = jax.random.randint(k_sample, (32,), 0, data[0].shape[0])
        return agent.update(state, Batch(*(x[idx] for x in data)), k_update, step)

    def scan(states):
        def body(states, step):
            return jax.vmap(one_seed, in_axes=(0, 0, None))(states, KEYS, step)

        return jax.lax.scan(body, states, jnp.arange(STEPS, dtype=jnp.int32))

    return jax.jit(scan)(initial)


@pytest.mark.parametrize("name", list(BASES))
def test_evaluation_policies_leave_the_base_bitwise_unchanged(name):
    make_base, strengths = BASES[name]
    agent = with_mcep(make_base(), strengths)
    start = initial_states(agent, KEYS, SPEC)
    mcep, m_mcep = run(agent, start)
    plain_agent = with_mcep(make_base())
    plain_start = without_evaluation_policies(start)
    own = jax.eval_shape(lambda k: plain_agent.init(k, SPEC), KEYS[0])  # its own init
    assert jax.tree.structure(plain_start) == jax.tree.structure(own)
    shapes = [(x.shape[1:], x.dtype) for x in jax.tree.leaves(plain_start)]
    assert shapes == [(x.shape, x.dtype) for x in jax.tree.leaves(own)]
    plain, m_plain = run(plain_agent, plain_start)

    assert jax.tree.structure(plain.base) == jax.tree.structure(mcep.base)
    named = jax.tree_util.tree_flatten_with_path(plain.base)[0]
    for (path, a), b in zip(named, jax.tree.leaves(mcep.base), strict=True):
        np.testing.assert_array_equal(a, b, err_msg=jax.tree_util.keystr(path))
    assert set(m_plain) < set(m_mcep)
    for k in m_plain:
        np.testing.assert_array_equal(m_plain[k], m_mcep[k], err_msg=k)

    # ... while every evaluation policy of every seed did learn, and from the target policy.
    target = mcep.base.actor
    for i in range(len(strengths)):
        moved = [
            not np.array_equal(e[:, i], s[:, i])
            for e, s in zip(
                jax.tree.leaves(mcep.eval_actors), jax.tree.leaves(start.eval_actors), strict=True
            )
        ]
        assert all(moved), f"evaluation policy {i} did not move"
        assert not all(
            np.array_equal(e[:, i], t)
            for e, t in zip(jax.tree.leaves(mcep.eval_actors), jax.tree.leaves(target), strict=True)
        )
    assert np.isfinite(np.asarray(m_mcep["eval_actor_loss"])).all()
