"""Networks bound to the data's dimensions when an algorithm is initialised, and the actors that
several algorithms share.

An algorithm is built (``make_*``) before its data is known, yet ``act(params, obs, key)`` gets
no :class:`~mcep.algos.base.Spec`. So the module (or whatever else depends on the spec) is built
by the algorithm's ``init`` and kept: every later apply uses that one module, under ``vmap`` as
well (the module is static; only the parameters are traced).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Generic, TypeVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from mcep.algos.base import Params, Spec
from mcep.nets import (
    DeterministicActor,
    TanhGaussianActor,
    scale_action,
    tanh_gaussian_log_prob,
    tanh_gaussian_sample,
    tanh_gaussian_samples,
)

T = TypeVar("T")


class SpecBound(Generic[T]):
    """``build(spec)``, made by :meth:`bind` at ``init`` and read back by :attr:`value`."""

    def __init__(self, build: Callable[[Spec], T]):
        self._build = build
        self._value: T | None = None
        self._spec: Spec | None = None

    def bind(self, spec: Spec) -> T:
        value = self._build(spec)
        if self._value is None:
            self._value, self._spec = value, spec
        elif value != self._value:
            # Functions traced (and jitted) with the first value would silently keep it.
            raise ValueError(
                f"this algorithm was initialised for {self._spec} and cannot also serve {spec}; "
                "build another one"
            )
        return self._value

    @property
    def value(self) -> T:
        if self._value is None:
            raise RuntimeError("the algorithm's networks are used before its init or init_actor")
        return self._value

    @property
    def spec(self) -> Spec:
        """The spec the first :meth:`bind` was given."""
        self.value  # noqa: B018 (raises before the first bind)
        return self._spec


class BoundActor:
    """An actor network ``build(spec)`` of observations, built by the first :meth:`init`."""

    def __init__(self, build: Callable[[Spec], nn.Module]):
        self._net = SpecBound(build)

    def init(self, key: jax.Array, spec: Spec) -> Params:
        return self._net.bind(spec).init(key, jnp.zeros((1, spec.obs_dim)))

    def apply(self, params: Params, obs: jax.Array):
        return self._net.value.apply(params, obs)

    @property
    def max_action(self) -> float:
        """The action bound of the spec it was initialised for: actions lie in [-it, it]."""
        return self._net.spec.max_action


def deterministic_actor(hidden: Sequence[int]) -> BoundActor:
    """a = max_action * tanh(MLP(s)): TD3+BC's actor, and BC's."""
    return BoundActor(lambda spec: DeterministicActor(spec.act_dim, hidden, spec.max_action))


HEAD_KEYS = ("head_mean_abs", "head_std")  # the keys of head_scale


def head_scale(mean: jax.Array, log_std: jax.Array) -> dict[str, jax.Array]:
    """A tanh-Gaussian head's scale on a batch, for metrics.jsonl: the medians over states and
    dimensions of the pre-tanh |mean| and std. A head whose mean runs off to the tens deploys
    max_action * tanh(mean) at the bound (mcep.train.HEAD_SATURATED)."""
    return {"head_mean_abs": jnp.median(jnp.abs(mean)), "head_std": jnp.median(jnp.exp(log_std))}


# head -> (the std head's floor, 0 = the clipped log-std; the log-prob tail threshold)
POLICY_HEADS = {"clipped": (0.0, None), "acme": (1e-3, 0.999)}


class TanhGaussianPolicy(BoundActor):
    """The tanh-Gaussian actor of AWAC, CRR and CQL, a = max_action * tanh(z); deployed as
    max_action * tanh(mean). Its samples and log-probabilities are in the environment's units
    (``max_action`` from the spec it was initialised for)."""

    def __init__(self, hidden: Sequence[int], head: str = "clipped"):
        """``head``: "clipped" (log-std clipped to [-20, 2]) or "acme" (Acme's
        NormalTanhDistribution: std = softplus(x) + 1e-3, and log-probabilities with its
        tails beyond 0.999 of the bound; :class:`~mcep.nets.TanhGaussianActor`,
        :func:`~mcep.nets.tanh_gaussian_log_prob`)."""
        if head not in POLICY_HEADS:
            raise ValueError(f"policy head {head!r}: expected one of {sorted(POLICY_HEADS)}")
        min_std, self._threshold = POLICY_HEADS[head]
        super().__init__(lambda spec: TanhGaussianActor(spec.act_dim, hidden, min_std=min_std))

    def dist(self, params: Params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The pre-tanh Gaussian: (mean, log_std)."""
        return self.apply(params, obs)

    def act(self, params: Params, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        mean, _ = self.dist(params, obs)
        return scale_action(jnp.tanh(mean), self.max_action)

    def sample(self, params: Params, obs: jax.Array, key: jax.Array) -> jax.Array:
        return self.sample_dist(*self.dist(params, obs), key)[0]

    def sample_dist(self, mean: jax.Array, log_std: jax.Array, key: jax.Array):
        """A reparameterised sample of the distribution (mean, log_std) and its log-prob."""
        return tanh_gaussian_sample(mean, log_std, key, max_action=self.max_action)

    def samples_dist(self, mean: jax.Array, log_std: jax.Array, n: int, key: jax.Array):
        """``n`` samples per state, (n, B, A), and their log-probs (n, B)."""
        return tanh_gaussian_samples(mean, log_std, n, key, max_action=self.max_action)

    def log_prob(self, mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
        """log pi(action|s) of (dataset) actions in [-max_action, max_action]."""
        return tanh_gaussian_log_prob(
            mean, log_std, action, max_action=self.max_action, threshold=self._threshold
        )
