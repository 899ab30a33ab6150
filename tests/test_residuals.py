"""The level residual's custom JVP (a dense Jacobian formed once) agrees with JAX's own
differentiation of the same residual: w.r.t. the corners (both losses, a robust kernel, a start
partly outside the image) and w.r.t. the data (the implicit adjoint's tangents); a built-in loss
forced through the generic (forward-mode) path agrees with its closed form; a loss of one's own
is differentiated right; the sampler's settings serve the plain and the Jacobian paths.

Kept fast: a 16-px template on a 40-px image, float64.
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from persp_jax._residuals import LevelResidual, level_data
from persp_jax.losses import SSD, ZNCC, AbstractLoss, Charbonnier, QuadraticZNCC, as_loss
from persp_jax.pyramid import blur
from persp_jax.refine import _level_grid
from persp_jax.sampling import sample
from persp_jax.synthesis import transform_points

RNG = np.random.default_rng(0)
IMAGE = jnp.asarray(RNG.random((40, 40, 2)))
S = 16
DATA = level_data(
    template=jnp.asarray(RNG.random((S * S, 2))),
    mask=jnp.asarray(RNG.random(S * S)),
    grid=_level_grid(S, S, 0, jnp.float64),
    image=IMAGE,
)
INSIDE = jnp.asarray([[10.3, 9.8], [26.1, 10.4], [25.7, 27.2], [9.6, 26.5]])
PARTLY_OUTSIDE = INSIDE + jnp.asarray([20.0, 3.0])


@pytest.mark.parametrize("blur_grid", [None, (S, S)], ids=["unblurred", "blurred"])
@pytest.mark.parametrize("loss, robust", [("ssd", None), ("ssd", "huber"), ("zncc", None),
                                          ("zncc", "charbonnier"), ("quadratic_zncc", None),
                                          ("quadratic_zncc", "huber")])
def test_jacobian_matches_autodiff(loss, robust, blur_grid):
    residual = LevelResidual(0, S, S, as_loss(loss, robust), blur_grid)
    ours = jax.jit(residual.value_and_jacobian)
    plain = jax.jit(lambda y: (residual.plain(y, DATA), jax.jacfwd(residual.plain)(y, DATA)))
    # the custom JVP answers corner tangents from that matrix, whatever the loss: one loss
    # checks it (each check compiles one more program)
    jvp = jax.jit(lambda y, t: jax.jvp(lambda y: residual(y, DATA), (y,), (t,))[1])
    t = jnp.asarray(RNG.normal(size=(4, 2)))
    for corners in (INSIDE, PARTLY_OUTSIDE):
        r, jac_t = ours(corners, DATA)
        r_plain, jac = plain(corners)
        expected = jac.reshape(r.size, 8).T
        np.testing.assert_allclose(r, r_plain, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jac_t, expected, rtol=1e-9, atol=1e-12)
        if (loss, robust) == ("zncc", "charbonnier"):
            np.testing.assert_allclose(jvp(corners, t), t.reshape(-1) @ expected, rtol=1e-9,
                                       atol=1e-12)


@pytest.mark.parametrize("loss", ["ssd", "zncc", "quadratic_zncc"])
def test_normal_equations_are_the_jacobians_and_only_formed_where_needed(loss):
    residual = LevelResidual(0, S, S, as_loss(loss))
    for corners in (INSIDE, PARTLY_OUTSIDE):
        r, jac = jax.jit(residual.value_and_jacobian)(corners, DATA)
        # `needed` as the solver's: a traced verdict on the residuals
        for needed in (None, lambda r: jnp.sum(r) == jnp.sum(r)):
            r_ne, jtj, jtr = residual.normal_equations(corners, DATA, needed)
            np.testing.assert_allclose(r_ne, r, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(jtj, jac @ jac.T, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(jtr, jac @ r, rtol=1e-10, atol=1e-12)
        r_ne, jtj, jtr = residual.normal_equations(corners, DATA,
                                                   lambda r: jnp.sum(r) != jnp.sum(r))
        np.testing.assert_allclose(r_ne, r, rtol=1e-12, atol=1e-12)
        assert not np.any(jtj) and not np.any(jtr)


def test_inside_ramp_tells_which_jacobian_is_formed():
    # INSIDE skips the validity's derivatives, PARTLY_OUTSIDE needs them (both are checked
    # against autodiff above)
    residual = LevelResidual(0, S, S, SSD())
    inside = jax.jit(lambda c: residual.inside_ramp(residual.homography(c), DATA))
    assert bool(inside(INSIDE)) and not bool(inside(PARTLY_OUTSIDE))
    # a corner within the ramp (1 px) plus its rounding margin of the border, or beyond it
    for corner, expected in [((1.02, 9.8), True), ((1.005, 9.8), False), ((0.5, 9.8), False),
                             ((10.3, 38.5), False), ((10.3, 37.98), True)]:
        corners = INSIDE.at[0].set(jnp.asarray(corner)) if corner[1] < 20 else (
            INSIDE.at[3].set(jnp.asarray(corner)))
        assert bool(inside(corners)) is expected, corner
    # the line at infinity through the template: its image is not the corners' quad
    bowtie = INSIDE[jnp.asarray([0, 2, 1, 3])]
    assert not bool(inside(bowtie))
    # a coarser level's pixels: the same corners, halved
    coarse = LevelResidual(1, S, S, SSD())
    coarse_image = dataclasses.replace(DATA, image=IMAGE[::2, ::2])
    assert bool(coarse.inside_ramp(coarse.homography(INSIDE / 2), coarse_image))


@pytest.mark.parametrize("blur_grid", [None, (S, S)], ids=["unblurred", "blurred"])
def test_data_tangents_match_autodiff(blur_grid):
    residual = LevelResidual(0, S, S, ZNCC(), blur_grid)
    t_image = jnp.asarray(RNG.normal(size=IMAGE.shape))
    t_data = dataclasses.replace(jax.tree.map(jnp.zeros_like, DATA), image=t_image)
    t_y = jnp.asarray(RNG.normal(size=(4, 2)))
    _, ours = jax.jit(lambda *a: jax.jvp(residual, a[:2], a[2:]))(INSIDE, DATA, t_y, t_data)
    _, plain = jax.jit(lambda *a: jax.jvp(residual.plain, a[:2], a[2:]))(INSIDE, DATA, t_y,
                                                                          t_data)
    np.testing.assert_allclose(ours, plain, rtol=1e-9, atol=1e-12)

    # reverse mode w.r.t. the image (transposing the data JVP)
    def gradient(fn):
        return jax.jit(jax.grad(lambda img: jnp.sum(fn(INSIDE, level_data(
            DATA.template, DATA.mask, DATA.grid, img)) ** 2)))(IMAGE)

    grad, expected = gradient(residual), gradient(residual.plain)
    np.testing.assert_allclose(grad, expected, rtol=1e-9, atol=1e-12)


def test_blurred_values_are_the_warped_image_blurred_on_the_template_grid():
    unblurred = LevelResidual(0, S, S, SSD())
    blurred = LevelResidual(0, S, S, SSD(), (S, S))
    values, valid = unblurred.warped(INSIDE, DATA)
    values_blurred, valid_blurred = blurred.warped(INSIDE, DATA)
    # a normalised convolution with the template's weights: blur(w·v) / blur(w)
    w = DATA.mask.reshape(S, S, 1)
    expected = (blur(values.reshape(S, S, -1) * w) / blur(w)).reshape(values.shape)
    np.testing.assert_allclose(values_blurred, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(valid_blurred, valid)
    # ... which, with equal weights, is the blur itself
    equal = dataclasses.replace(DATA, mask=jnp.ones_like(DATA.mask))
    np.testing.assert_allclose(blurred.warped(INSIDE, equal)[0],
                               blur(values.reshape(S, S, -1)).reshape(values.shape),
                               rtol=1e-12, atol=1e-12)


class Delegating(AbstractLoss):
    """A built-in loss behind the interface of a loss of one's own: the generic Jacobian."""

    inner: AbstractLoss

    def residuals(self, template, warped, mask, valid):
        return self.inner.residuals(template, warped, mask, valid)


class Census(AbstractLoss):
    """A soft census loss: the signs of each pixel's differences to its right and lower
    neighbours, smoothed by `tanh`; a loss that compares neighbouring pixels."""

    scale: jax.Array  # traced

    def residuals(self, template, warped, mask, valid):
        def signs(img):
            return jnp.stack([jnp.tanh((img[:-1, 1:] - img[:-1, :-1]) / self.scale),
                              jnp.tanh((img[1:, :-1] - img[:-1, :-1]) / self.scale)], -1)

        weight = (mask * valid)[:-1, :-1, None, None]
        inside = jnp.maximum(jnp.sum(weight ** 2), 1.0)
        return (weight * (signs(warped) - signs(template)) / jnp.sqrt(inside)).reshape(-1)


@pytest.mark.parametrize("blur_grid", [None, (S, S)], ids=["unblurred", "blurred"])
@pytest.mark.parametrize("loss", [SSD(), ZNCC(robust=Charbonnier(0.5)), QuadraticZNCC()],
                         ids=["ssd", "zncc", "quadratic_zncc"])
def test_builtin_fast_path_matches_the_generic_path(loss, blur_grid):
    fast = LevelResidual(0, S, S, loss, blur_grid)
    generic = LevelResidual(0, S, S, Delegating(loss), blur_grid)
    for corners in (INSIDE, PARTLY_OUTSIDE):
        r_fast, jac_fast = jax.jit(fast.value_and_jacobian)(corners, DATA)
        r_generic, jac_generic = jax.jit(generic.value_and_jacobian)(corners, DATA)
        np.testing.assert_allclose(r_fast, r_generic, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(jac_fast, jac_generic, rtol=1e-9, atol=1e-12)
        r_ne, jtj, jtr = generic.normal_equations(corners, DATA)
        np.testing.assert_allclose(jtj, jac_fast @ jac_fast.T, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(jtr, jac_fast @ r_fast, rtol=1e-9, atol=1e-12)


def test_custom_loss_jacobian_matches_reverse_mode_and_finite_differences():
    residual = LevelResidual(1, 2 * S, 2 * S, Census(jnp.asarray(0.2)))
    data = dataclasses.replace(DATA, grid=2.0 * DATA.grid)  # a level-1 grid of a 32-px template
    assert residual.grid_shape == (S, S)
    corners = INSIDE / 2
    # filter_jit: the residual holds a JAX array (the loss's scale)
    r, jac = eqx.filter_jit(residual.value_and_jacobian)(corners, data)
    assert r.shape == ((S - 1) ** 2 * 2 * 2,) and jac.shape == (8, r.size)
    reverse = eqx.filter_jit(lambda res, y, d: jax.jacrev(res)(y, d))(residual, corners, data)
    reverse = reverse.reshape(r.size, 8).T
    np.testing.assert_allclose(jac, reverse, rtol=1e-9, atol=1e-12)
    step = 1e-6
    for k in (0, 5):
        t = jnp.zeros(8).at[k].set(step).reshape(4, 2)
        difference = (residual(corners + t, data) - residual(corners - t, data)) / (2 * step)
        np.testing.assert_allclose(jac[k], difference, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("mode, padding", [("bicubic", "reflection"), ("bilinear", "zeros")])
def test_sampler_settings_serve_both_paths(mode, padding):
    residual = LevelResidual(0, S, S, ZNCC(), mode=mode, padding=padding)
    values, _ = residual.warped(PARTLY_OUTSIDE, DATA)
    points = transform_points(residual.homography(PARTLY_OUTSIDE), DATA.grid)
    expected, _ = sample(IMAGE, points[:, 0], points[:, 1], mode=mode, padding=padding)
    np.testing.assert_allclose(values, expected, rtol=1e-12, atol=1e-12)
    _, jac = jax.jit(residual.value_and_jacobian)(PARTLY_OUTSIDE, DATA)
    expected = jax.jacfwd(residual.plain)(PARTLY_OUTSIDE, DATA).reshape(-1, 8).T
    np.testing.assert_allclose(jac, expected, rtol=1e-9, atol=1e-12)


def test_bad_options():
    # (under runtime type checking, the annotation's TypeError, naming the field too)
    with pytest.raises(TypeError, match="loss"):
        LevelResidual(0, S, S, "ssd")
    with pytest.raises(ValueError, match="`mode` must be one of"):
        LevelResidual(0, S, S, SSD(), mode="lanczos")
    with pytest.raises(ValueError, match="`padding` must be one of"):
        LevelResidual(0, S, S, SSD(), padding="fill")
    with pytest.raises(ValueError, match="template pixels"):
        LevelResidual(1, S, S, Census(jnp.asarray(0.2))).plain(INSIDE, DATA)
