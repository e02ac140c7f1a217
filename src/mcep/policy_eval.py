"""Policy evaluation: every policy of every seed on vectorised environments, and the critic's
Q diagnostics on fixed dataset states."""

from __future__ import annotations

import numpy as np


def make_policy_fn(agent, obs_mean, obs_std):
    """jit(f)(stacked deploy params (P,...), obs (P, E, obs_dim), key) -> actions (P, E, A)."""
    import jax

    mean, std = jax.numpy.asarray(obs_mean), jax.numpy.asarray(obs_std)

    def act_all(params, obs, key):
        keys = jax.random.split(key, obs.shape[0])
        return jax.vmap(agent.base.act)(params, (obs - mean) / std, keys)

    return jax.jit(act_all)


Q_PROBE_ROWS = 2048  # dataset states behind the Q diagnostics of every evaluation
Q_PROBE_STREAM = 0x0A9  # fold-in constant: the probe's key never touches the returns' key


def q_probe_rows(n: int, size: int = Q_PROBE_ROWS) -> np.ndarray:
    """Fixed, evenly spaced dataset rows (the same at every evaluation and on resume)."""
    return np.unique(np.linspace(0, n - 1, min(size, n)).astype(np.int64))


def make_q_probe_fn(agent):
    """jit(f)(states (S, ...), obs (B, obs_dim), actions (B, A), key) -> (q_pi, q_gap), both
    (S, P): per seed and policy slot, the mean over the probe states of the critic's
    pessimistic value Q(s, pi(s)) and of Q(s, pi(s)) - Q(s, a_data) (the paper's Q difference
    between policy and data actions, appendix "Estimated Q values"). None without a critic.

    ``obs`` are already standardised like the training data; values are in the (possibly
    scaled) reward units the critic was trained on.
    """
    import jax

    base = agent.base
    if base.q_value is None or base.critic_params is None:
        return None

    def one_seed(state, obs, actions, key):
        critic = base.critic_params(state.base)
        deploy = agent.deploy_params(state)  # leading slot axis
        q_data = base.q_value(critic, obs, actions)
        n_slots = jax.tree.leaves(deploy)[0].shape[0]

        def slot(params, k):
            return base.q_value(critic, obs, base.act(params, obs, k))

        q_pi = jax.vmap(slot)(deploy, jax.random.split(key, n_slots))  # (P, B)
        return q_pi.mean(axis=-1), (q_pi - q_data[None]).mean(axis=-1)

    def probe(states, obs, actions, key):
        n_seeds = jax.tree.leaves(states)[0].shape[0]
        keys = jax.random.split(key, n_seeds)
        return jax.vmap(one_seed, in_axes=(0, None, None, 0))(states, obs, actions, keys)

    return jax.jit(probe)


def evaluate_states(agent, states, policy_fn, env_id, episodes, seed, key, deploy=None):
    """Returns (S, 1+K, E) of every seed's every policy, all episodes stepped together.

    ``deploy(state)`` -> what ``policy_fn`` takes per slot, stacked on a leading slot axis
    (default ``agent.deploy_params``; ``mcep.selection.selection_params`` adds the critic).
    """
    import jax

    from mcep.rollout import evaluate_policies

    params = jax.vmap(deploy or agent.deploy_params)(states)
    n_seeds, n_slots = jax.tree.leaves(params)[0].shape[:2]
    flat = jax.tree.map(lambda x: x.reshape((n_seeds * n_slots, *x.shape[2:])), params)
    calls = [0]

    def act(obs):
        calls[0] += 1
        actions = np.asarray(policy_fn(flat, obs, jax.random.fold_in(key, calls[0])))
        # A diverged seed's policy may act NaN; its rows are dropped, and its environments
        # get zeros so that the others' episodes are stepped unchanged.
        return np.nan_to_num(actions, nan=0.0, posinf=0.0, neginf=0.0)

    result = evaluate_policies(env_id, act, n_seeds * n_slots, episodes, seed)
    returns = np.asarray(getattr(result, "returns", result))
    return returns.reshape(n_seeds, n_slots, episodes)
