"""Photometric residuals: known values, invariances, robustness, weights, finiteness."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from persp_jax.losses import Charbonnier, Huber, photometric_residuals

rng = np.random.default_rng(0)
T = jnp.asarray(rng.random((200, 2)))
V = jnp.asarray(rng.random((200, 2)))
ONES = jnp.ones(200)


def loss(t, v, mask=ONES, valid=ONES, **kw):
    return float(jnp.sum(jnp.square(photometric_residuals(t, v, mask, valid, **kw))) /
                 jnp.sum(jnp.square(mask)))


def test_ssd_known_value():
    # loss = mean over pixels and channels of ((v - t) / std_t)²
    expected = np.mean(((np.asarray(V) - np.asarray(T)) / np.asarray(T).std(0)) ** 2)
    assert loss(T, V) == pytest.approx(expected, rel=1e-9)
    assert loss(T, T) == 0.0


def test_ssd_is_scale_free():
    assert loss(255 * T, 255 * V) == pytest.approx(loss(T, V), rel=1e-9)


def test_zncc_ignores_gain_and_bias():
    assert loss(T, 1.3 * T + 0.1, loss="zncc") == pytest.approx(0.0, abs=1e-12)
    assert loss(T, 1.3 * V + 0.1, loss="zncc") == pytest.approx(loss(T, V, loss="zncc"),
                                                               rel=1e-9)
    # 2 (1 - ZNCC), per channel
    t, v = np.asarray(T), np.asarray(V)
    zncc = np.mean([np.corrcoef(t[:, c], v[:, c])[0, 1] for c in range(2)])
    assert loss(T, V, loss="zncc") == pytest.approx(2 * (1 - zncc), rel=1e-9)


@pytest.mark.parametrize("kind", [Charbonnier, Huber])
def test_robust_residual(kind):
    e = jnp.array([-50.0, -1.0, -1e-3, 0.0, 1e-3, 1.0, 50.0])
    psi = kind(0.1)(e)
    np.testing.assert_allclose(psi[2:5], e[2:5], rtol=1e-4)  # quadratic near 0
    assert np.all(np.sign(psi) == np.sign(e))
    # far out the penalty psi² = 2ρ grows linearly: psi ≈ sqrt(2 ε |e|)
    np.testing.assert_allclose(np.abs(np.asarray(psi)[[0, 6]]), np.sqrt(2 * 0.1 * 50), rtol=1e-2)
    grad = jax.vmap(jax.grad(kind(0.1)))(e)
    assert np.all(np.isfinite(grad))


def test_robust_loss_discounts_outliers():
    v = T.at[:40].set(10.0)  # 20 % wild pixels
    assert loss(T, v, robust="charbonnier") < 0.05 * loss(T, v)


def test_weights_exclude_pixels_and_normalise():
    valid = ONES.at[:100].set(0.0)
    v = V.at[:100].set(1e6)  # garbage where invalid
    # only the valid half counts, as a mean over it (not a sum that shrinks when pixels leave)
    assert loss(T, v, valid=valid) == pytest.approx(
        np.mean(((np.asarray(V)[100:] - np.asarray(T)[100:]) / np.asarray(T).std(0)) ** 2))


@pytest.mark.parametrize("kind", ["ssd", "zncc"])
def test_nothing_inside_is_finite(kind):
    zero = jnp.zeros(200)

    def f(v, valid):
        return jnp.sum(jnp.square(photometric_residuals(T, v, ONES, valid, loss=kind)))

    assert float(f(V, zero)) == 0.0
    for g in jax.grad(f, argnums=(0, 1))(V, zero):
        assert np.all(np.isfinite(np.asarray(g)))
    flat = jnp.full((200, 2), 0.5)
    assert np.all(np.isfinite(np.asarray(photometric_residuals(flat, flat, ONES, ONES,
                                                               loss=kind))))


def test_bad_choice():
    with pytest.raises(ValueError, match="loss"):
        photometric_residuals(T, V, ONES, ONES, loss="l1")
    with pytest.raises(ValueError, match="robust"):
        photometric_residuals(T, V, ONES, ONES, robust="tukey")


@pytest.mark.parametrize("kind,robust", [("ssd", None), ("zncc", None), ("ssd", "charbonnier"),
                                         ("ssd", "huber")])
def test_gradients_check_grads(kind, robust):
    from jax.test_util import check_grads

    n = 40
    t, v = np.asarray(T[:n], np.float64), np.asarray(V[:n], np.float64)
    valid = np.linspace(0.2, 1.0, n)

    def f(v, valid):
        return photometric_residuals(t, v, jnp.ones(n), valid, loss=kind, robust=robust,
                                     robust_scale=0.5)

    # a small step: the robust kernels bend sharply at the scale, which a 1e-4 step straddles
    check_grads(f, (v, valid), order=1, modes=("fwd", "rev"), eps=1e-6)


@pytest.mark.parametrize("kind", ["ssd", "zncc"])
def test_gradients_wrt_template_and_mask(kind):
    # through `template_statistics` (the SSD's unit, the template's own weight) as well
    from jax.test_util import check_grads

    n = 40
    t, v = np.asarray(T[:n], np.float64), np.asarray(V[:n], np.float64)
    mask = np.linspace(0.3, 1.0, n)

    def f(t, mask):
        return photometric_residuals(t, v, mask, jnp.ones(n), loss=kind)

    check_grads(f, (t, mask), order=1, modes=("fwd", "rev"), eps=1e-6)
