"""The XLA:CPU fusion helpers are identities on finite values, with the derivatives of the
identity, under `jax.jit` and `jax.vmap`."""

import jax
import jax.numpy as jnp
import numpy as np

from persp_jax._xla import before_reduction, materialised

RNG = np.random.default_rng(0)
X = jnp.asarray(RNG.normal(size=(2, 5, 7)))


def test_materialised_is_the_identity():
    np.testing.assert_array_equal(jax.jit(materialised)(X[0]), X[0])
    np.testing.assert_array_equal(jax.jit(jax.vmap(materialised))(X), X)
    np.testing.assert_array_equal(jax.vmap(jax.vmap(materialised))(X[:, None]), X[:, None])
    # non-finite entries stay as they are, the first one included, and spoil nothing else
    for index in ((1, 2), (0, 0)):
        for bad in (jnp.nan, jnp.inf, -jnp.inf):
            x = X[0].at[index].set(bad)
            np.testing.assert_array_equal(jax.jit(materialised)(x), x)


def test_materialised_derivatives():
    def f(x):
        return jnp.sum(jnp.sin(materialised(x)) ** 2)

    def g(x):
        return jnp.sum(jnp.sin(x) ** 2)

    np.testing.assert_allclose(jax.grad(f)(X[0]), jax.grad(g)(X[0]), rtol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.grad(f))(X), jax.vmap(jax.grad(g))(X), rtol=1e-12)
    np.testing.assert_allclose(jax.jacfwd(jax.grad(f))(X[0]), jax.jacfwd(jax.grad(g))(X[0]),
                               rtol=1e-10, atol=1e-12)


def test_before_reduction_keeps_values():
    x = jnp.asarray([1.5, -2.0, 0.0, jnp.nan, 3e38, -jnp.inf], jnp.float32)
    out = jax.jit(before_reduction)(x)
    np.testing.assert_array_equal(out[:3], x[:3])
    assert np.isnan(out[3]) and out[4] == x[4]
    assert out[5] == -jnp.finfo(jnp.float32).max  # whose square is still inf
    assert jax.grad(lambda x: jnp.sum(before_reduction(x) ** 2))(X[0, 0])[0] == 2 * X[0, 0, 0]
