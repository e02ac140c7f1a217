"""Network initialisation: orthogonal values as Flax gives them, no LAPACK deadlock under vmap."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mcep.nets import default_init

SHAPES = [(17, 256), (256, 256), (256, 6)]


def test_default_init_is_flax_orthogonal_bitwise_batched_or_not():
    ours, flax_init = default_init(2.0**0.5), nn.initializers.orthogonal(2.0**0.5)
    keys = jax.random.split(jax.random.PRNGKey(7), 6).reshape(2, 3, 2)
    for shape in SHAPES:
        expected = np.stack(
            [np.stack([np.asarray(flax_init(k, shape)) for k in row]) for row in keys]
        )
        nested = jax.jit(jax.vmap(jax.vmap(lambda k, s=shape: ours(k, s))))(keys)
        np.testing.assert_array_equal(np.asarray(nested), expected)
        np.testing.assert_array_equal(np.asarray(ours(keys[1, 2], shape)), expected[1, 2])
        # and it is orthogonal with gain sqrt(2): the smaller side has orthonormal vectors * gain
        q = expected[0, 0].astype(np.float64)
        gram = q.T @ q if shape[0] >= shape[1] else q @ q.T
        np.testing.assert_allclose(gram, 2.0 * np.eye(min(shape)), atol=1e-5)


# Several independent vmapped initialisations in one program: with Flax's own orthogonal
# initializer each is one batched QR, and jaxlib 0.10.2 deadlocks XLA's CPU thread pool on it
# (with INIT = Flax's initializer this script hung on the 2-core machine, checked by hand: in
# its first call, so ten calls are plenty).
HANG_SCRIPT = textwrap.dedent(
    """
    import jax
    from mcep.nets import CriticEnsemble, default_init
    INIT = default_init()

    def many(key):
        keys = jax.random.split(key, 24).reshape(6, 4, 2)
        out = [jax.vmap(lambda k: INIT(k, (256, 256)))(ks) for ks in keys]
        net = CriticEnsemble(num=2)
        obs, act = jax.numpy.zeros((1, 17)), jax.numpy.zeros((1, 6))
        out.append(jax.vmap(lambda k: net.init(k, obs, act))(keys[0]))
        return out

    f = jax.jit(many)
    for i in range(10):
        jax.block_until_ready(f(jax.random.PRNGKey(i)))
    print("done")
    """
)


def test_vmapped_initialisations_do_not_hang_xla_cpu():
    done = subprocess.run(
        [sys.executable, "-c", HANG_SCRIPT], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "done"


def test_default_init_under_flax_vmap_gives_distinct_members():
    net = nn.vmap(
        nn.Dense,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=None,
        axis_size=3,
    )(4, kernel_init=default_init())
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 5)))["params"]
    kernels = np.asarray(params["kernel"])
    assert kernels.shape == (3, 5, 4)
    assert not np.allclose(kernels[0], kernels[1]) and not np.allclose(kernels[1], kernels[2])


def test_tanh_gaussian_std_heads_against_hand_computation():
    """The clipped log-std head and Acme's softplus head, from the same parameters: the same
    mean; log sigma = clip(x, -20, 2) or log(softplus(x) + min_std), x the head's output."""
    from helpers import mlp_forward

    from mcep.nets import TanhGaussianActor

    obs = np.random.default_rng(0).standard_normal((5, 3)).astype(np.float32) * 30.0
    clipped = TanhGaussianActor(2, (4,))
    params = clipped.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    p = jax.tree.map(np.asarray, params["params"])
    h = np.maximum(mlp_forward(p["MLP_0"], obs), 0.0)
    mean = h @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"]
    raw = h @ p["Dense_1"]["kernel"] + p["Dense_1"]["bias"]
    assert raw.max() > 2.0 or raw.min() < -20.0 or np.ptp(raw) > 1.0  # the inputs reach the heads

    m1, ls1 = clipped.apply(params, obs)
    m2, ls2 = TanhGaussianActor(2, (4,), min_std=1e-3).apply(params, obs)
    np.testing.assert_allclose(m1, mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_allclose(ls1, np.clip(raw, -20.0, 2.0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ls2, np.log(np.logaddexp(0.0, raw) + 1e-3), rtol=1e-5, atol=1e-5)

    # Far below (head output -30 everywhere): the clip sits at -20 with no gradient to leave
    # it; the softplus head sits at its floor log(1e-3) and its gradient still points up.
    def far_below(bias):
        head = {"kernel": jnp.zeros((4, 2)), "bias": bias}
        return {"params": {**params["params"], "Dense_1": head}}

    b = jnp.full(2, -30.0)
    softplus = TanhGaussianActor(2, (4,), min_std=1e-3)
    np.testing.assert_allclose(softplus.apply(far_below(b), obs)[1], np.log(1e-3), rtol=1e-6)
    for model, moves in ((clipped, False), (softplus, True)):
        grad = jax.grad(lambda x, m=model: m.apply(far_below(x), obs)[1].sum())(b)
        assert (np.asarray(grad) > 0).all() if moves else (np.asarray(grad) == 0).all()
