"""Compositions of JAX transformations (jit, vmap, grad, jacfwd, in either order) over the
functions whose float32 closed forms are computed in float64, with float64 off as in a user's
process (the rest of the test suite runs with it on, where float32 inputs take the same path)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import persp_jax as pj

RNG = np.random.default_rng(0)
QUADS = (np.array([[0, 0], [99, 0], [99, 79], [0, 79]], np.float32)
         + RNG.normal(0, 4, (3, 4, 2)).astype(np.float32))
TARGETS = QUADS * np.float32(1.1) + np.float32(3.0)
SRC = RNG.uniform(0, 100, (3, 12, 2)).astype(np.float32)
DST = SRC * np.float32(1.1) + np.float32(3.0) + RNG.normal(0, 0.1, SRC.shape).astype(np.float32)


def _sum(f):
    return lambda *a: jnp.sum(f(*a).astype(jnp.float32))


FUNCTIONS = {
    "square_to_quad": (pj.square_to_quad, (QUADS,)),
    "quad_to_square": (pj.quad_to_square, (QUADS,)),
    "quad_to_quad": (pj.quad_to_quad, (QUADS, TARGETS)),
    "homography_from_points": (pj.homography_from_points, (SRC, DST)),
}
COMPOSITIONS = {
    "vmap(jit)": lambda f: jax.vmap(jax.jit(f)),
    "jit(vmap)": lambda f: jax.jit(jax.vmap(f)),
    "vmap(vmap)": lambda f: jax.vmap(jax.vmap(f)),
    "vmap(jit(grad))": lambda f: jax.vmap(jax.jit(jax.grad(_sum(f)))),
    "grad(vmap(jit))": lambda f: jax.grad(_sum(jax.vmap(jax.jit(f)))),
    "jit(vmap(jacfwd))": lambda f: jax.jit(jax.vmap(jax.jacfwd(f))),
}


@pytest.fixture
def float64_off():
    with jax.enable_x64(False):
        yield


@pytest.mark.parametrize("composition", list(COMPOSITIONS))
@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_transform_compositions_with_float64_off(float64_off, name, composition):
    fn, args = FUNCTIONS[name]
    args = [jnp.asarray(a) for a in args]
    if composition == "vmap(vmap)":
        args = [a[None] for a in args]
    out = COMPOSITIONS[composition](fn)(*args)
    assert out.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(out)))
    if composition in ("vmap(jit)", "jit(vmap)", "vmap(vmap)"):
        # the batched values are the unbatched ones
        np.testing.assert_array_equal(np.asarray(out).reshape(3, 3, 3), np.asarray(fn(*args))
                                      .reshape(3, 3, 3))


@pytest.mark.parametrize("composition", ["vmap(jit)", "jit(vmap)"])
def test_ransac_batched_with_float64_off(float64_off, composition):
    keys = jax.random.split(jax.random.key(0), 3)
    fn = COMPOSITIONS[composition](lambda s, d, k: pj.ransac_homography(s, d, k).homography)
    h = fn(jnp.asarray(SRC), jnp.asarray(DST), keys)
    assert h.dtype == jnp.float32 and h.shape == (3, 3, 3)
    mapped = np.asarray(jax.vmap(pj.transform_points)(h, jnp.asarray(SRC)))
    assert np.median(np.linalg.norm(mapped - DST, axis=-1)) < 0.5
