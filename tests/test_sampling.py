"""Tests of `persp_jax.sampling.sample`: known values, references, gradients, dtypes, errors."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import example, given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from persp_jax.sampling import MODES, PADDINGS, sample_with_gradient
from persp_jax.sampling import sample as _sample

# jitted once per (mode, padding): eager dispatch of the many small ops would dominate the runtime
sample = jax.jit(_sample, static_argnames=("mode", "padding"))

RNG = np.random.default_rng(0)
IMAGE = RNG.random((7, 9, 3))  # float64
# points inside, on the border, outside by less than a pixel, and far outside
X = np.concatenate([RNG.uniform(-2.5, 10.5, 60), [0.0, 8.0, 3.0, -0.5, 8.5, -40.0, 1e7]])
Y = np.concatenate([RNG.uniform(-2.5, 8.5, 60), [0.0, 6.0, 6.0, 2.0, -0.25, 3.0, 2.0]])


def _torch_grid_sample(image, x, y, mode, padding, fill=None):
    """Reference: torch's grid_sample, align_corners=True, on an (H, W, C) float64 image."""
    h, w, _ = image.shape
    img = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None]
    gx = 2 * x / (w - 1) - 1
    gy = 2 * y / (h - 1) - 1
    grid = torch.from_numpy(np.stack([gx, gy], -1))[None, None]
    torch_padding = "zeros" if padding == "fill" else padding
    out = F.grid_sample(img, grid, mode=mode, padding_mode=torch_padding, align_corners=True)
    out = out[0, :, 0].numpy().T
    if padding == "fill":
        ones = F.grid_sample(torch.ones_like(img), grid, mode=mode, padding_mode="zeros",
                             align_corners=True)[0, :, 0].numpy().T
        out = out + (1 - ones) * fill
    return out


def _exact_bilinear(image, x, y, padding, fill=0.0):
    """Independent float64 bilinear reference, tap by tap."""
    h, w, c = image.shape
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    out = np.zeros(x.shape + (c,))
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            iy, ix = y0 + dy, x0 + dx
            inside = (iy >= 0) & (iy < h) & (ix >= 0) & (ix < w)
            if padding == "border":
                iy, ix = np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)
                tap = image[iy, ix]
            elif padding == "reflection":
                def reflect(i, n):
                    m = np.mod(i, 2 * (n - 1))
                    return np.where(m >= n, 2 * (n - 1) - m, m)
                tap = image[reflect(iy, h), reflect(ix, w)]
            else:
                tap = image[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)]
                outside = fill if padding == "fill" else 0.0
                tap = np.where(inside[:, None], tap, outside)
            out += (wy * wx)[:, None] * tap
    return out


# ---------------------------------------------------------------------------------------------
# Known values and references
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode,padding", list(itertools.product(MODES, PADDINGS)))
def test_integer_centres_are_pixels(mode, padding):
    i, j = np.meshgrid(np.arange(7), np.arange(9), indexing="ij")
    values, valid = sample(IMAGE, j.astype(float), i.astype(float), mode=mode, padding=padding)
    np.testing.assert_allclose(values, IMAGE, rtol=0, atol=1e-14)
    assert bool(valid.all())


@pytest.mark.parametrize("padding", PADDINGS)
def test_bilinear_matches_exact_reference(padding):
    fill = np.array([0.25, -1.0, 2.0])
    values, _ = sample(IMAGE, X, Y, padding=padding, fill_value=fill)
    np.testing.assert_allclose(values, _exact_bilinear(IMAGE, X, Y, padding, fill), atol=1e-12)


@pytest.mark.parametrize("mode,padding", list(itertools.product(MODES, PADDINGS)))
def test_matches_torch_grid_sample(mode, padding):
    # torch's grid_sample works in normalised coordinates: keep the far-away points moderate
    x, y = X[:-1], Y[:-1]
    if mode == "nearest":  # keep away from exact .5 ties, where rounding of the normalised
        x, y = x + 1e-3, y + 1e-3  # coordinate in torch decides
    fill = np.array([0.5, 0.0, -0.5])
    values, _ = sample(IMAGE, x, y, mode=mode, padding=padding, fill_value=fill)
    expected = _torch_grid_sample(IMAGE, x, y, mode, padding, fill)
    np.testing.assert_allclose(values, expected, atol=1e-10)


def test_valid_mask_is_rectangle_of_centres():
    _, valid = sample(IMAGE, X, Y)
    expected = (X >= 0) & (X <= 8) & (Y >= 0) & (Y <= 6)
    np.testing.assert_array_equal(valid, expected)


def test_grayscale_and_scalar_shapes():
    gray = IMAGE[..., 0]
    values, valid = sample(gray, X.reshape(1, -1, 1), Y.reshape(1, -1, 1))
    assert values.shape == (1, X.size, 1) and valid.shape == (1, X.size, 1)
    colour, _ = sample(IMAGE, X.reshape(1, -1, 1), Y.reshape(1, -1, 1))
    np.testing.assert_allclose(values, colour[..., 0])
    v, m = sample(IMAGE, 2.0, 3.0)
    assert v.shape == (3,) and m.shape == ()


def test_one_pixel_wide_image():
    column = IMAGE[:, :1]
    for padding in PADDINGS:
        values, _ = sample(column, np.zeros(5), np.arange(5.0), padding=padding)
        np.testing.assert_allclose(values, column[:5, 0], atol=1e-14)


@pytest.mark.parametrize("mode,padding", list(itertools.product(MODES, PADDINGS)))
@pytest.mark.parametrize("axis", [0, 1])
def test_an_axis_of_one_pixel_leaves_the_other_axis_as_it_is(mode, padding, axis):
    """An image one pixel tall (wide) samples along its row (column) as the same row stacked
    twice does at the first row: each axis pads and reflects on its own."""
    line = IMAGE[:1] if axis == 0 else IMAGE[:, :1]
    twice = np.concatenate([line, line], axis=axis)
    along = RNG.uniform(-1.5, line.shape[1 - axis] + 0.5, 40)
    across = np.zeros_like(along)
    x, y = (along, across) if axis == 0 else (across, along)
    np.testing.assert_allclose(sample(line, x, y, mode=mode, padding=padding)[0],
                               sample(twice, x, y, mode=mode, padding=padding)[0], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Edge behaviour: non-finite and huge coordinates
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("fill", [1e12, -3e30, np.inf, np.nan])
def test_any_fill_value_reaches_only_the_values_with_taps_outside(mode, fill):
    """A huge or non-finite fill: every value whose taps are all inside is the zeros sample's,
    exactly, in float32 too; the others are the fill's share (the fill itself where it is not
    finite); and a loss that masks non-finite values has a finite gradient."""
    image = IMAGE.astype(np.float32)
    x, y = X.astype(np.float32), Y.astype(np.float32)
    values, _ = sample(image, x, y, mode=mode, padding="fill", fill_value=fill)
    zeros, _ = sample(image, x, y, mode=mode, padding="zeros")
    # the weight of the taps outside, in float64 at the same points: 0 exactly where every tap
    # is inside (in float32, one minus the sum of all the weights would round away from 0)
    ones, _ = sample(np.ones(IMAGE.shape[:2]), x.astype(np.float64), y.astype(np.float64),
                     mode=mode, padding="zeros")
    outside = np.asarray(1.0 - ones)
    inside = np.abs(outside) < 1e-12
    np.testing.assert_array_equal(values[inside], zeros[inside])
    partly = ~inside
    if np.isfinite(fill):  # float32 weights: good to a few 1e-7 of the fill
        np.testing.assert_allclose(values[partly], zeros[partly] + fill * outside[partly, None],
                                   rtol=1e-5, atol=4e-7 * abs(fill))
    else:
        np.testing.assert_array_equal(values[partly], fill)

    def loss(x, y):
        v = sample(image, x, y, mode=mode, padding="fill", fill_value=fill)[0]
        return jnp.sum(jnp.where(jnp.isfinite(v), v, 0.0))

    for g in jax.grad(loss, argnums=(0, 1))(x, y):
        assert np.all(np.isfinite(g))


def test_non_finite_coordinates_are_invalid_and_nan_free():
    x = jnp.array([jnp.nan, jnp.inf, -jnp.inf, 2.0, 1e30])
    y = jnp.array([1.0, 1.0, 1.0, jnp.nan, -1e30])
    for padding in PADDINGS:
        values, valid = sample(IMAGE, x, y, padding=padding, fill_value=0.5)
        assert np.isfinite(values).all()
        np.testing.assert_array_equal(valid, False)
        nothing = 0.5 if padding == "fill" else 0.0
        np.testing.assert_allclose(values[:4], nothing)

    @jax.jit
    def loss(image, x, y):
        return sum(_sample(image, x, y, padding=padding, mode=mode)[0].sum()
                   for padding, mode in (("zeros", "bicubic"), ("border", "bilinear"),
                                         ("reflection", "bilinear"), ("fill", "bilinear")))

    grads = jax.grad(loss, argnums=(0, 1, 2))(IMAGE, x, y)
    for g in grads:
        assert np.isfinite(g).all()
    np.testing.assert_allclose(grads[1][:4], 0.0)


# ---------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Non-finite pixels reach only the values that weigh them
# ---------------------------------------------------------------------------------------------

# a grid of points over the image and a band around it, at integer and fractional positions
GRID_Y, GRID_X = (a.ravel() for a in np.mgrid[-2.5:8.75:0.25, -2.5:10.75:0.25])


@jax.jit
def _values_and_gradients(image):
    """For every (mode, padding): the values at the grid, and the derivatives w.r.t. the points
    (from `sample_with_gradient` where it applies, else a per-point `jax.vjp`)."""
    out = {}
    for mode, padding in itertools.product(MODES, PADDINGS):
        fn = functools.partial(_sample, mode=mode, padding=padding, fill_value=0.5)
        values, vjp = jax.vjp(lambda x, y, fn=fn: fn(image, x, y)[0], GRID_X, GRID_Y)
        finite = jnp.isfinite(values)
        # a loss that masks the non-finite values out: its gradient must be finite
        grad = vjp(jnp.where(finite, 1.0, 0.0))
        out[mode, padding] = values, grad
    for mode, padding in itertools.product(MODES, PADDINGS[:3]):
        out[mode, padding, "with_gradient"] = sample_with_gradient(image, GRID_X, GRID_Y,
                                                                   mode=mode, padding=padding)
    return out


CLEAN = _values_and_gradients(IMAGE)


@settings(max_examples=12, deadline=None, derandomize=True)
@given(row=st.integers(0, 6), col=st.integers(0, 8), channel=st.integers(0, 2),
       bad=st.sampled_from([np.nan, np.inf, -np.inf]))
@example(row=0, col=0, channel=0, bad=np.nan)
@example(row=5, col=4, channel=1, bad=np.nan)  # the second-to-last row
@example(row=6, col=8, channel=2, bad=np.inf)
def test_a_non_finite_pixel_reaches_only_the_values_that_weigh_it(row, col, channel, bad):
    """With one pixel NaN or ±Inf: exactly the values whose interpolation weight on it is
    non-zero (those that change when the pixel changes) are non-finite, in its channel only;
    every other value is unchanged, in every mode and padding; derivatives are never NaN, and
    unchanged away from the pixel; the gradient of a loss that masks the non-finite values is
    finite."""
    image = IMAGE.copy()
    image[row, col, channel] = bad
    bumped = IMAGE.copy()
    bumped[row, col, channel] += 1.0
    got, moved = _values_and_gradients(image), _values_and_gradients(bumped)
    for key, (values, grad) in ((k, v) for k, v in got.items() if len(k) == 2):
        clean = CLEAN[key][0]
        weighs = np.asarray(moved[key][0] != clean)  # non-zero weight on the pixel
        assert weighs[:, channel].any() or key[1] == "zeros", key
        np.testing.assert_array_equal(~np.isfinite(values), weighs, err_msg=str(key))
        # the guarded path may round differently (another fusion): to an ulp or two
        np.testing.assert_allclose(np.asarray(values)[~weighs], np.asarray(clean)[~weighs],
                                   rtol=0, atol=1e-14, err_msg=str(key))
        assert all(np.isfinite(g).all() for g in grad), key
    # derivatives: never NaN; unchanged at points inside the image whose taps are all at least
    # 3 px from the pixel (nearer, a derivative that would read it is 0)
    far = (np.abs(GRID_X - col) >= 3) | (np.abs(GRID_Y - row) >= 3)
    far &= (GRID_X >= 0) & (GRID_X <= 8) & (GRID_Y >= 0) & (GRID_Y <= 6)
    for key in (k for k in got if len(k) == 3):
        for d, d_clean in zip(got[key], CLEAN[key], strict=True):
            assert np.isfinite(np.asarray(d)[far]).all(), key
            np.testing.assert_allclose(np.asarray(d)[far], np.asarray(d_clean)[far], rtol=0,
                                       atol=1e-13, err_msg=str(key))
        assert all(np.isfinite(d).all() for d in got[key][1:]), key


def test_image_finite_true_and_false_agree_on_finite_images():
    ours = _sample(IMAGE, X, Y, mode="bicubic", image_finite=False)[0]
    np.testing.assert_allclose(ours, _sample(IMAGE, X, Y, mode="bicubic")[0], atol=1e-15)


@pytest.mark.parametrize("mode", ["bilinear", "bicubic"])
def test_check_grads_image_and_coordinates(mode):
    # away from integer coordinates, where the interpolant is smooth; all paddings in one function
    # so that each derivative is compiled once
    x, y = X[:30] + 0.013, Y[:30] + 0.021

    # bicubic: the padding code is shared with bilinear, two paddings keep its compile short
    paddings = PADDINGS if mode == "bilinear" else ("zeros", "reflection")

    def f(image, x, y):
        return jnp.stack([
            _sample(image, x, y, mode=mode, padding=padding, fill_value=0.3)[0]
            for padding in paddings
        ])

    check_grads(jax.jit(f), (IMAGE, x, y), order=1, modes=["fwd", "rev"], eps=1e-6)


@pytest.mark.parametrize("mode", ["bilinear", "bicubic"])
def test_gradient_at_integer_positions_is_right_derivative(mode):
    x = jnp.arange(1.0, 7.0)
    y = jnp.full(6, 3.0)
    grad = jax.vmap(jax.grad(lambda x, y: sample(IMAGE, x, y, mode=mode)[0][0]))(x, y)
    h = 1e-7
    right = (sample(IMAGE, x + h, y, mode=mode)[0][:, 0] - sample(IMAGE, x, y, mode=mode)[0][:, 0])
    np.testing.assert_allclose(grad, right / h, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(grad) > 0)


@pytest.mark.parametrize("padding", ["zeros", "border", "fill"])
def test_gradient_at_the_edges_is_right_derivative(padding):
    # the edge centres, the ends of the band where the value reaches the padding, and beyond
    x = jnp.array([-3.0, -1.5, -1.0, -0.5, 0.0, 8.0, 8.5, 9.0, 12.0])
    y = jnp.full(x.shape, 3.0)

    def value(x, y):
        return sample(IMAGE, x, y, padding=padding, fill_value=0.5)[0][..., 0]

    grad = jax.vmap(jax.grad(value))(x, y)
    h = 1e-7
    np.testing.assert_allclose(grad, (value(x + h, y) - value(x, y)) / h, rtol=1e-5, atol=1e-6)


def test_forward_mode_matches_reverse_mode():
    x, y = jnp.asarray(X[:10] + 0.1), jnp.asarray(Y[:10] + 0.2)

    def f(x):
        return sample(IMAGE, x, y, mode="bicubic")[0].sum(-1)

    np.testing.assert_allclose(jax.jacfwd(f)(x), jax.jacrev(f)(x), atol=1e-12)


def test_coordinate_gradient_needs_no_scatter():
    x, y = jnp.asarray(X), jnp.asarray(Y)

    def hlo(argnums):
        fn = jax.grad(lambda im, x, y: _sample(im, x, y)[0].sum(), argnums=argnums)
        return jax.jit(fn).lower(IMAGE, x, y).compile().as_text()

    assert " scatter(" not in hlo((1, 2))
    assert " scatter(" in hlo((0,))


def test_vmap_over_images_and_points():
    images = np.stack([IMAGE, 2 * IMAGE])
    xs, ys = np.stack([X, X + 0.5]), np.stack([Y, Y])
    values, valid = jax.vmap(lambda im, x, y: sample(im, x, y, mode="bicubic"))(images, xs, ys)
    for k in range(2):
        np.testing.assert_allclose(values[k], sample(images[k], xs[k], ys[k], mode="bicubic")[0])


# ---------------------------------------------------------------------------------------------
# Dtypes
# ---------------------------------------------------------------------------------------------


def test_dtypes():
    img32 = IMAGE.astype(np.float32)
    x32, y32 = X.astype(np.float32), Y.astype(np.float32)
    v32, _ = sample(img32, x32, y32)
    assert v32.dtype == jnp.float32
    np.testing.assert_allclose(v32, _exact_bilinear(IMAGE, X, Y, "zeros"), atol=2e-5)

    bf16 = jnp.asarray(IMAGE, jnp.bfloat16)
    vb, _ = sample(bf16, x32, y32)
    assert vb.dtype == jnp.bfloat16
    expected = sample(np.asarray(bf16.astype(jnp.float32)), x32, y32)[0]
    np.testing.assert_allclose(vb.astype(np.float32), expected, rtol=1e-2, atol=1e-2)

    u8 = (IMAGE * 255).astype(np.uint8)
    vu, _ = sample(u8, x32, y32)
    assert vu.dtype == jnp.float32
    np.testing.assert_allclose(vu, sample(u8.astype(np.float32), x32, y32)[0])


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


def test_bad_arguments():
    sample = _sample
    with pytest.raises(ValueError, match="mode"):
        sample(IMAGE, X, Y, mode="cubic")
    with pytest.raises(ValueError, match="padding"):
        sample(IMAGE, X, Y, padding="wrap")
    with pytest.raises(ValueError, match="image"):
        sample(IMAGE[0, 0], X, Y)
    with pytest.raises(ValueError, match="image"):
        sample(IMAGE[None], X, Y)
    with pytest.raises(ValueError, match="same shape"):
        sample(IMAGE, X, Y[:-1])
    for padding in PADDINGS:  # checked whatever the padding
        with pytest.raises(ValueError, match="fill_value"):
            sample(IMAGE, X, Y, padding=padding, fill_value=np.zeros(2))
        with pytest.raises(TypeError, match="fill_value"):
            sample(IMAGE, X, Y, padding=padding, fill_value="white")
    with pytest.raises(TypeError, match="image"):
        sample(IMAGE.astype(complex), X, Y)


@pytest.mark.parametrize("mode,padding", list(itertools.product(MODES, PADDINGS[:3])))
def test_sample_with_gradient_matches_the_jvp(mode, padding):
    # the refinement's Jacobian reads the derivatives from `sample_with_gradient`: they must be
    # the ones `sample`'s own JVP gives, value included
    x, y = jnp.asarray(X), jnp.asarray(Y)

    def along(tx, ty):
        return jax.jvp(lambda x, y: _sample(IMAGE, x, y, mode=mode, padding=padding)[0], (x, y),
                       (tx, ty))

    ones, zeros = jnp.ones_like(x), jnp.zeros_like(x)
    (value, d_x), (_, d_y) = along(ones, zeros), along(zeros, ones)
    ours = jax.jit(sample_with_gradient, static_argnames=("mode", "padding"))(
        jnp.asarray(IMAGE), x, y, mode=mode, padding=padding)
    for got, expected in zip(ours, (value, d_x, d_y), strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)


def test_sample_with_gradient_bad_arguments():
    image, x = jnp.asarray(IMAGE), jnp.asarray(X)
    with pytest.raises(ValueError, match="padding"):
        sample_with_gradient(image, x, x, padding="fill")  # composed by `sample`, not a tap rule
    with pytest.raises(ValueError, match="mode"):
        sample_with_gradient(image, x, x, mode="cubic")


def test_check_grads_sample_with_gradient():
    # differentiable itself (the implicit adjoint differentiates the Jacobian built from it),
    # away from integer coordinates where the pieces join
    x, y = X[:30] + 0.013, Y[:30] + 0.021

    def f(image, x, y):
        return jnp.stack(sample_with_gradient(image, x, y, padding="border"))

    check_grads(jax.jit(f), (IMAGE, x, y), order=1, modes=["fwd", "rev"], eps=1e-6)
