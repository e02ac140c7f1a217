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
