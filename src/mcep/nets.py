"""Networks shared by the algorithms: MLPs, deterministic and tanh-Gaussian actors, critics.

Every module is a plain Flax linen module; parameters live in explicit pytrees owned by the
algorithm states, so updates stay pure functions.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Params = Any  # a Flax variables dict: {"params": ...}


# Every layer, outputs included, starts orthogonal with gain sqrt(2) and zero bias, as in the
# MCEP authors' code.
def default_init(scale: float = 2.0**0.5):
    return unbatched_orthogonal(scale)


def unbatched_orthogonal(scale: float):
    """Flax's orthogonal initializer, with every QR factorisation done on one matrix.

    Under ``vmap`` (several seeds, critic ensembles, stacks of evaluation actors) Flax's
    initializer issues one batched QR. On CPU, jaxlib 0.10.2's batched LAPACK kernels split the
    batch over XLA's intra-op thread pool and block until the pieces finish; when independent
    batched QRs run at once and fill the pool (two threads on a 2-core machine), each waits for
    work that no free thread can run and the program never finishes. Here a vmapped call becomes
    a ``lax.map`` over the batch instead, so every QR is unbatched. The values are bitwise those
    of Flax's initializer, batched or not (tests/test_nets.py).
    """
    base = nn.initializers.orthogonal(scale)

    def init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
        @jax.custom_batching.custom_vmap
        def one(k):
            return base(k, shape, dtype)

        @one.def_vmap
        def _one_at_a_time(axis_size, in_batched, k):
            return jax.lax.map(one, k), True

        return one(key)

    return init


class MLP(nn.Module):
    """Dense layers with an activation between them (none after the last)."""

    features: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = nn.relu
    activate_final: bool = False
    kernel_scale: float = 2.0**0.5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.features):
            x = nn.Dense(size, kernel_init=default_init(self.kernel_scale))(x)
            if i + 1 < len(self.features) or self.activate_final:
                x = self.activation(x)
        return x


class DeterministicActor(nn.Module):
    """a = max_action * tanh(MLP(s)) (TD3, TD3+BC)."""

    act_dim: int
    hidden: Sequence[int] = (256, 256)
    max_action: float = 1.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return self.max_action * jnp.tanh(MLP((*self.hidden, self.act_dim))(obs))


class Critic(nn.Module):
    """Q(s, a) -> scalar, one network."""

    hidden: Sequence[int] = (256, 256)
    activation: Callable[[jax.Array], jax.Array] = nn.relu

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return MLP((*self.hidden, 1), activation=self.activation)(x)[..., 0]


# The vmapped critics' scope names: what Flax names them automatically, fixed here because
# checkpoints store parameters under them and Q1 alone is read out of them (ensemble_member).
CRITICS = "VmapCritic_0"
MISH_CRITICS = "VmapMishCritic_0"


class CriticEnsemble(nn.Module):
    """``num`` independent critics evaluated together; output shape (num, ...batch)."""

    hidden: Sequence[int] = (256, 256)
    num: int = 2
    activation: Callable[[jax.Array], jax.Array] = nn.relu

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num,
        )
        return ensemble(self.hidden, self.activation, name=CRITICS)(obs, action)


def ensemble_member(ensemble_params: Params, i: int) -> Params:
    """Critic ``i``'s parameters out of a :class:`CriticEnsemble`'s, for a :class:`Critic` of
    the same ``hidden`` and activation (applying it costs one critic, not the whole ensemble)."""
    members = ensemble_params["params"][CRITICS]
    return {"params": jax.tree.map(lambda x: x[i], members)}


LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class TanhGaussianActor(nn.Module):
    """pi(a|s) = tanh(N(mu(s), sigma(s))) with a state-dependent sigma: by default its log
    clipped to [-20, 2]; with ``min_std`` > 0, sigma = softplus(x) + min_std (Acme's
    NormalTanhDistribution head: a floor the loss cannot cross, and a gradient everywhere,
    where the clip's is zero outside its range). Returns (mean, log sigma) either way."""

    act_dim: int
    hidden: Sequence[int] = (256, 256)
    log_std_min: float = LOG_STD_MIN
    log_std_max: float = LOG_STD_MAX
    min_std: float = 0.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = MLP(self.hidden, activate_final=True)(obs)
        mean = nn.Dense(self.act_dim, kernel_init=default_init())(h)
        raw = nn.Dense(self.act_dim, kernel_init=default_init())(h)
        if self.min_std > 0.0:
            return mean, jnp.log(jax.nn.softplus(raw) + self.min_std)
        return mean, jnp.clip(raw, self.log_std_min, self.log_std_max)


def scale_action(action: jax.Array, max_action: float) -> jax.Array:
    """``max_action * action``; at a bound of 1 the array itself (bitwise, by construction)."""
    return action if max_action == 1.0 else max_action * action


def _bound_log_det(act_dim: int, max_action: float) -> float:
    """log |det d(max_action u)/du| = act_dim log max_action: what scaling to the bound
    subtracts from a log-density."""
    return act_dim * math.log(max_action)


def tanh_gaussian_log_prob(
    mean: jax.Array,
    log_std: jax.Array,
    action: jax.Array,
    eps: float = 1e-6,
    max_action: float = 1.0,
    threshold: float | None = None,
) -> jax.Array:
    """log pi(a|s) of a = max_action * tanh(u), u ~ N(mean, exp(log_std)), at ``action`` in
    (-max_action, max_action), summed over dims.

    With b = a / max_action: log N(atanh b; mu, sigma) - sum log(1 - b^2) - act_dim log
    max_action; ``b`` is clipped just inside the open interval so dataset actions at exactly
    the bound stay finite. With ``threshold`` (Acme's tanh distribution: 0.999), a dimension
    with |b| >= threshold scores instead the mean density of its tail,
    log P(|b| beyond threshold on its side) - log(1 - threshold): an action at the bound
    then costs what the tail's mass says, not a Gaussian density at atanh(b) -> infinity.
    """
    if max_action != 1.0:
        action = action / max_action
    if threshold is not None:
        log_prob = _thresholded_log_prob(mean, log_std, action, threshold)
    else:
        a = jnp.clip(action, -1.0 + eps, 1.0 - eps)
        log_prob = jnp.sum(_tanh_log_density(mean, log_std, a, eps), axis=-1)
    if max_action != 1.0:
        log_prob = log_prob - _bound_log_det(action.shape[-1], max_action)
    return log_prob


def _tanh_log_density(mean, log_std, a, eps: float) -> jax.Array:
    """Per dimension, log N(atanh a; mean, exp(log_std)) - log(1 - a^2 + eps), a in (-1, 1)."""
    z = (jnp.arctanh(a) - mean) / jnp.exp(log_std)
    normal = -0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    return normal - jnp.log(1.0 - a**2 + eps)


def _thresholded_log_prob(mean, log_std, b, threshold: float) -> jax.Array:
    """:func:`tanh_gaussian_log_prob` of b in [-1, 1] with Acme's tails beyond ``threshold``."""
    from jax.scipy.special import log_ndtr

    a = jnp.clip(b, -threshold, threshold)
    std = jnp.exp(log_std)
    inside = _tanh_log_density(mean, log_std, a, 0.0)
    edge, log_width = math.atanh(threshold), math.log(1.0 - threshold)
    left = log_ndtr((-edge - mean) / std) - log_width
    right = log_ndtr((mean - edge) / std) - log_width
    per_dim = jnp.where(a <= -threshold, left, jnp.where(a >= threshold, right, inside))
    return jnp.sum(per_dim, axis=-1)


def tanh_gaussian_sample(
    mean: jax.Array, log_std: jax.Array, key: jax.Array, max_action: float = 1.0
) -> tuple[jax.Array, jax.Array]:
    """A reparameterised sample a = max_action * tanh(u) and its log-probability (stable
    log-det form)."""
    std = jnp.exp(log_std)
    pre = mean + std * jax.random.normal(key, mean.shape)
    action = jnp.tanh(pre)
    normal = -0.5 * ((pre - mean) / std) ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    # log(1 - tanh(x)^2) = 2 (log 2 - x - softplus(-2x))
    log_det = 2.0 * (jnp.log(2.0) - pre - jax.nn.softplus(-2.0 * pre))
    log_prob = jnp.sum(normal - log_det, axis=-1)
    if max_action != 1.0:
        log_prob = log_prob - _bound_log_det(action.shape[-1], max_action)
    return scale_action(action, max_action), log_prob


def tanh_gaussian_samples(
    mean: jax.Array, log_std: jax.Array, n: int, key: jax.Array, max_action: float = 1.0
) -> tuple[jax.Array, jax.Array]:
    """``n`` reparameterised samples per state: actions (n, B, A), log-probabilities (n, B)."""
    shape = (n, *mean.shape)
    return tanh_gaussian_sample(
        jnp.broadcast_to(mean, shape), jnp.broadcast_to(log_std, shape), key, max_action
    )


# ---------------------------------------------------------------------------------------------
# Diffusion-QL networks. The public Diffusion-QL code keeps PyTorch's default Linear init and
# uses Mish everywhere, so these layers reproduce both.


def _mish_parts(x: jax.Array):
    # tanh(softplus(x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1) = n / (n + 2), n = e^x (e^x + 2).
    # e^x is capped at x = 20, where n / (n + 2) is already 1 in float32, so nothing overflows.
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    inv = 1.0 / (n + 2.0)
    return e, n * inv, inv


@jax.custom_jvp
def mish(x: jax.Array) -> jax.Array:
    """Mish, x * tanh(softplus(x)), in closed form with its own derivative.

    The same values as ``jax.nn.mish`` to float32 rounding, in a third fewer operations, and a
    derivative that reuses them (autodiff of the composed form goes through softplus and tanh
    again); Mish is about a third of a Diffusion-QL update.
    """
    return x * _mish_parts(x)[1]


@mish.defjvp
def _mish_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    e, t, inv = _mish_parts(x)
    # d/dx x tanh(sp(x)) = tanh(sp) + x (1 - tanh(sp)^2) sigmoid(x), and
    # (1 - t^2) sigmoid(x) = 4 (n + 1) / (n + 2)^2 * e / (1 + e) = 4 e (e + 1) / (n + 2)^2.
    slope = jnp.where(x > 20.0, 1.0, t + 4.0 * x * e * (e + 1.0) * inv * inv)
    return x * t, slope * dx


class TorchDense(nn.Module):
    """Dense layer with PyTorch's default init: kernel and bias ~ U(+-1/sqrt(fan_in))."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        bound = fan_in**-0.5
        # variance_scaling(1/3, fan_in, uniform) is U(+-sqrt(3 * (1/3) / fan_in)).
        kernel = self.param(
            "kernel",
            nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform"),
            (fan_in, self.features),
        )
        bias = self.param(
            "bias",
            lambda k, s: jax.random.uniform(k, s, jnp.float32, -bound, bound),
            (self.features,),
        )
        return x @ kernel + bias


class TorchMLP(nn.Module):
    """TorchDense layers with Mish between them (none after the last unless asked)."""

    features: Sequence[int]
    activation: Callable[[jax.Array], jax.Array] = mish
    activate_final: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.features):
            x = TorchDense(size)(x)
            if i + 1 < len(self.features) or self.activate_final:
                x = self.activation(x)
        return x


def sinusoidal_embedding(t: jax.Array, dim: int) -> jax.Array:
    """(B,) timesteps -> (B, dim): [sin(t w), cos(t w)], w_k = 10000^(-k / (dim/2 - 1))."""
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(jnp.log(10000.0) / (half - 1)))
    arg = jnp.asarray(t, jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


class DiffusionNoiseNet(nn.Module):
    """epsilon(x_t, t, s): Mish MLP over [x_t, time features, s]; output has x_t's size.

    Time features: 16-d sinusoidal embedding -> 32 -> Mish -> 16 (Diffusion-QL's MLP).
    """

    hidden: Sequence[int] = (256, 256, 256)
    t_dim: int = 16

    @nn.compact
    def __call__(self, x: jax.Array, t: jax.Array, obs: jax.Array) -> jax.Array:
        temb = TorchMLP((2 * self.t_dim, self.t_dim), name="time_mlp")(
            sinusoidal_embedding(t, self.t_dim)
        )
        h = jnp.concatenate([x, temb, obs], axis=-1)
        h = TorchMLP(self.hidden, activate_final=True, name="mid")(h)
        return TorchDense(x.shape[-1], name="final")(h)


class MishCritic(nn.Module):
    """Q(s, a) -> scalar: TorchMLP with Mish (Diffusion-QL's critic)."""

    hidden: Sequence[int] = (256, 256, 256)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        return TorchMLP((*self.hidden, 1))(x)[..., 0]


class MishCriticEnsemble(nn.Module):
    """``num`` independent MishCritics evaluated together; output shape (num, ...batch)."""

    hidden: Sequence[int] = (256, 256, 256)
    num: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            MishCritic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num,
        )
        return ensemble(self.hidden, name=MISH_CRITICS)(obs, action)
