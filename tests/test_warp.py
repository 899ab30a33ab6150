"""Tests of `warp_perspective` and `rectify`: shapes, known cases, validity, gradients, dtypes,
memory, errors. Comparisons with kornia, OpenCV and an exact reference: test_warp_reference.py."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import persp_jax as pj

RNG = np.random.default_rng(1)
IMAGE = RNG.random((12, 14, 2))  # float64, textured
TEMPLATE = pj.template_corners((12, 14))
CORNERS = np.asarray(TEMPLATE) + RNG.normal(0, 1.0, (4, 2))
H_PERSP = np.asarray(pj.quad_to_quad(TEMPLATE, CORNERS))


@functools.partial(jax.jit, static_argnames=("out_shape", "mode", "padding", "behind_camera",
                                             "return_mask"))
def warp(image, h, out_shape, mode="bilinear", padding="zeros", fill_value=0.0,
         behind_camera="mask", return_mask=False):
    return pj.warp_perspective(image, h, out_shape, mode=mode, padding=padding,
                               fill_value=fill_value, behind_camera=behind_camera,
                               return_mask=return_mask)


def _translation(tx, ty):
    return np.array([[1.0, 0, tx], [0, 1, ty], [0, 0, 1]])


# ---------------------------------------------------------------------------------------------
# Shapes and batching
# ---------------------------------------------------------------------------------------------


def test_shapes_gray_colour_and_batches():
    assert warp(IMAGE[..., 0], H_PERSP, (5, 7)).shape == (5, 7)
    assert warp(IMAGE, H_PERSP, (5, 7)).shape == (5, 7, 2)
    hs = np.stack([H_PERSP, _translation(1, 2), np.eye(3)])
    out, mask = warp(IMAGE, hs, (5, 7), return_mask=True)
    assert out.shape == (3, 5, 7, 2) and mask.shape == (3, 5, 7)
    for k in range(3):
        np.testing.assert_allclose(out[k], warp(IMAGE, hs[k], (5, 7)), atol=1e-14)
    images = np.stack([IMAGE, 2 * IMAGE])[:, None]  # (2, 1, H, W, C) against (3, 3, 3)
    out = warp(images, hs, (5, 7))
    assert out.shape == (2, 3, 5, 7, 2)
    np.testing.assert_allclose(out[1, 2], 2 * warp(IMAGE, hs[2], (5, 7)), atol=1e-14)


def test_vmap_matches_batch():
    hs = np.stack([H_PERSP, _translation(0.5, -1)])
    images = np.stack([IMAGE, IMAGE[::-1]])
    batched = warp(images, hs, (6, 6), mode="bicubic")
    mapped = jax.vmap(lambda im, h: pj.warp_perspective(im, h, (6, 6), mode="bicubic"))(images, hs)
    np.testing.assert_allclose(batched, mapped, atol=1e-14)


# ---------------------------------------------------------------------------------------------
# Known cases
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["bilinear", "nearest", "bicubic"])
def test_identity(mode):
    out, mask = warp(IMAGE, np.eye(3), (12, 14), mode=mode, return_mask=True)
    np.testing.assert_allclose(out, IMAGE, atol=1e-13)
    assert bool(mask.all())


def test_one_pixel_translation():
    out, mask = warp(IMAGE, _translation(1, 0), (12, 14), return_mask=True)
    np.testing.assert_allclose(out[:, 1:], IMAGE[:, :-1], atol=1e-13)
    np.testing.assert_allclose(out[:, 0], 0.0)
    assert not mask[:, 0].any() and mask[:, 1:].all()
    out = warp(IMAGE, _translation(0, -1), (12, 14), padding="border")
    np.testing.assert_allclose(out[:-1], IMAGE[1:], atol=1e-13)
    np.testing.assert_allclose(out[-1], IMAGE[-1], atol=1e-13)


def test_rotation_by_90_degrees_and_back():
    h, w = IMAGE.shape[:2]
    # (x, y) -> (h - 1 - y, x): a quarter turn clockwise onto a (w, h) output
    rot = np.array([[0.0, -1, h - 1], [1, 0, 0], [0, 0, 1]])
    turned = warp(IMAGE, rot, (w, h))
    np.testing.assert_allclose(turned, np.rot90(IMAGE, k=-1), atol=1e-13)
    back = warp(turned, np.linalg.inv(rot), (h, w), mode="bicubic")
    np.testing.assert_allclose(back, IMAGE, atol=1e-12)


def test_rectify_crop_of_axis_aligned_quad():
    quad = np.array([[3.0, 2], [9, 2], [9, 7], [3, 7]])
    out, mask = pj.rectify(IMAGE, quad, (6, 7), return_mask=True)
    np.testing.assert_allclose(out, IMAGE[2:8, 3:10], atol=1e-12)
    assert bool(mask.all())


def test_rectify_maps_quad_corners_to_template_corners():
    quad = np.array([[2.3, 1.7], [11.2, 2.9], [10.1, 10.4], [1.6, 9.2]])
    out = pj.rectify(IMAGE, quad, (5, 6), mode="nearest", padding="border")
    for (x, y), (u, v) in zip(np.asarray(pj.template_corners((5, 6))), quad, strict=True):
        np.testing.assert_allclose(out[int(y), int(x)], IMAGE[int(round(v)), int(round(u))])
    # and it is warp_perspective with the quad_to_quad matrix
    h = pj.quad_to_quad(quad, pj.template_corners((5, 6)))
    np.testing.assert_allclose(pj.rectify(IMAGE, quad, (5, 6)), warp(IMAGE, h, (5, 6)), atol=1e-14)


def test_fill_padding_scalar_and_per_channel():
    out = warp(IMAGE, _translation(3, 0), (12, 14), padding="fill", fill_value=np.array([0.5, -2]))
    np.testing.assert_allclose(out[:, :3], np.broadcast_to([0.5, -2], (12, 3, 2)))
    out = warp(IMAGE, _translation(-0.5, 0), (12, 14), padding="fill", fill_value=4.0)
    np.testing.assert_allclose(out[:, -1], 0.5 * IMAGE[:, -1] + 0.5 * 4.0, atol=1e-13)


# ---------------------------------------------------------------------------------------------
# Validity: the side of the horizon in front, degenerate matrices, sign of H
# ---------------------------------------------------------------------------------------------

# w' = (H p)_3 = 1 - 0.1 u: the source column u = 10 (inside the 14-px-wide image) goes to
# infinity. Source points with u < 10 are on one side of the horizon, those with u > 10 on the
# other, seen mirrored (beyond the output's horizon x = shift - 10). A plain divide samples both.
def _horizon_case(shift_x, shift_y, out_shape=(24, 100)):
    h = _translation(shift_x, shift_y) @ np.array([[1.0, 0, 0], [0, 1, 0], [-0.1, 0, 1]])
    ys, xs = np.mgrid[: out_shape[0], : out_shape[1]].astype(np.float64)
    p = np.einsum("ij,jhw->ihw", np.linalg.inv(h), np.stack([xs, ys, np.ones_like(xs)]))
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = p[0] / p[2], p[1] / p[2]  # the pre-image of each output pixel, on either side
    seen = (u >= 0) & (u <= 13) & (v >= 0) & (v <= 11)
    return h, seen & (u < 10), seen & (u > 10)


@pytest.mark.parametrize("shift,front_side", [((60.25, 6.25), "near"), ((90.25, 12.25), "far")])
@pytest.mark.parametrize("padding", ["zeros", "border", "reflection", "fill"])
def test_the_side_more_pixels_see_is_sampled_the_other_masked(shift, front_side, padding):
    """Both sides of the horizon are in view: the side from which more output pixels see the
    image is in front (near the origin for shift (60.25, 6.25): 648 pixels against 119; the far,
    mirrored side for (90.25, 12.25): 611 against 99; the same for -H). The other side is masked,
    with the padding's "nothing" value; `behind_camera="sample"` samples both, as OpenCV does."""
    h, near, far = _horizon_case(*shift)
    front, behind = (near, far) if front_side == "near" else (far, near)
    assert front.sum() > behind.sum() > 90
    both, mask_both = warp(IMAGE, h, (24, 100), padding=padding, fill_value=7.0,
                           behind_camera="sample", return_mask=True)
    np.testing.assert_array_equal(mask_both, near | far)
    for sign in (1, -1):
        out, mask = warp(IMAGE, sign * h, (24, 100), padding=padding, fill_value=7.0,
                         return_mask=True)
        np.testing.assert_array_equal(mask, front)
        assert np.isfinite(out).all()
        np.testing.assert_allclose(out[behind], 7.0 if padding == "fill" else 0.0)
        np.testing.assert_allclose(out[front], both[front], atol=1e-14)


def test_horizon_through_the_image_centre_blanks_nothing():
    """The image centre is beyond the horizon, yet every output pixel sees a source point inside
    the image, in front: all of them are sampled (as OpenCV and kornia do)."""
    img = RNG.random((64, 128))
    h = np.array([[1.0, 0, 0], [0, 1, 0], [-0.05, 0, 1]])
    out, mask = warp(img, h, (64, 128), return_mask=True)
    assert mask.all()
    ys, xs = np.mgrid[:64, :128].astype(np.float64)
    w = 1 + 0.05 * xs  # H⁻¹ = [[1, 0, 0], [0, 1, 0], [0.05, 0, 1]]
    u, v = xs / w, ys / w
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    pad = np.pad(img, ((0, 1), (0, 1)))
    expected = ((1 - fv) * ((1 - fu) * pad[v0, u0] + fu * pad[v0, u0 + 1])
                + fv * ((1 - fu) * pad[v0 + 1, u0] + fu * pad[v0 + 1, u0 + 1]))
    np.testing.assert_allclose(out, expected, atol=1e-12)
    np.testing.assert_allclose(warp(img, -h, (64, 128)), out)


def test_front_side_counts_match_a_pixel_by_pixel_count():
    """The closed-form row-by-row count that picks the side in front agrees with counting every
    output pixel, over random strong perspectives (the horizon across the image or not)."""
    from persp_jax.warp import _front_is_positive

    rng = np.random.default_rng(5)
    source, out_shape = (20, 30), (25, 35)
    ys, xs = np.mgrid[: out_shape[0], : out_shape[1]].astype(np.float64)
    decided = jax.jit(lambda m: _front_is_positive(m, source, out_shape))
    checked = 0
    for _ in range(200):
        m = rng.normal(size=(3, 3))
        m[2] *= rng.choice([0.01, 0.1, 1.0])
        m[:2, 2] *= 20
        q = np.stack([xs, ys, np.ones_like(xs)])
        p = np.einsum("ij,jhw->ihw", m, q)
        u, v = p[0] / p[2], p[1] / p[2]
        inside = (u >= 0) & (u <= source[1] - 1) & (v >= 0) & (v <= source[0] - 1)
        counts = [(inside & (p[2] > 0)).sum(), (inside & (p[2] < 0)).sum()]
        totals = [(p[2] > 0).sum(), (p[2] < 0).sum()]
        if abs(counts[0] - counts[1]) <= 2 and counts[0] + counts[1] > 0:
            continue  # a near-tie: a pixel on an interval's end may count on either side
        checked += counts[0] + counts[1] > 0
        expected = counts[0] > counts[1] or (counts[0] == counts[1] and totals[0] >= totals[1])
        assert bool(decided(m)) == expected, (m, counts, totals)
    assert checked > 60


def test_sign_of_h_does_not_matter():
    np.testing.assert_allclose(warp(IMAGE, -H_PERSP, (12, 14)), warp(IMAGE, H_PERSP, (12, 14)))
    np.testing.assert_allclose(warp(IMAGE, 3e-4 * H_PERSP, (12, 14)),
                               warp(IMAGE, H_PERSP, (12, 14)), atol=1e-13)


def test_degenerate_homography_is_all_invalid_and_finite():
    bad_quad = np.array([[0.0, 0], [5, 0], [10, 0], [3, 4]])  # three collinear corners
    h = pj.quad_to_quad(TEMPLATE, bad_quad)
    np.testing.assert_array_equal(h, 0.0)
    out, mask = warp(IMAGE, h, (6, 6), padding="border", return_mask=True)
    assert not mask.any()
    np.testing.assert_array_equal(out, 0.0)
    grad = jax.jit(jax.grad(lambda c: warp(IMAGE, pj.quad_to_quad(TEMPLATE, c), (6, 6)).sum()))(
        bad_quad)
    np.testing.assert_array_equal(grad, 0.0)


@pytest.mark.parametrize("case", ["nan", "inf", "1e25", "1e-25"])
def test_gradient_wrt_h_is_finite_for_non_finite_or_extreme_h(case):
    """NaN/Inf entries: all-invalid output, zero gradient. A finite H scaled by 1e±25 (in float32
    its adjugate would overflow): the warp and gradient of H itself, scaled back."""
    h = H_PERSP.astype(np.float32)
    if case in ("nan", "inf"):
        h = h.copy()
        h[0, 1] = np.nan if case == "nan" else np.inf
    scale = {"1e25": 1e25, "1e-25": 1e-25}.get(case, 1.0)
    image = IMAGE.astype(np.float32)

    def loss(h):
        return jnp.sum(pj.warp_perspective(image, h, (12, 14)) ** 2)

    value, grad = jax.jit(jax.value_and_grad(loss))(h * np.float32(scale))
    assert np.isfinite(grad).all()
    if case in ("nan", "inf"):
        assert float(value) == 0.0 and not np.asarray(grad).any()
    else:
        ref_value, ref_grad = jax.jit(jax.value_and_grad(loss))(h)
        np.testing.assert_allclose(value, ref_value, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(grad) * scale, ref_grad, rtol=1e-3,
                                   atol=1e-4 * np.abs(ref_grad).max())


def test_nan_pixel_at_the_edge_stays_where_it_is_and_rectify_gradient_is_finite():
    """A NaN in the last column and one in the second-to-last row: only the output pixels that
    weigh them are NaN (the rest equal the warp of the clean image); a rectified loss that
    masks non-finite values has a finite gradient w.r.t. the quad."""
    image = IMAGE.copy()
    image[3, -1, 0] = np.nan
    image[-2, 5, 1] = np.nan
    bumped = IMAGE.copy()
    bumped[3, -1, 0] += 1
    bumped[-2, 5, 1] += 1
    for padding in ("zeros", "border"):
        out = np.asarray(warp(image, H_PERSP, (12, 14), padding=padding))
        clean = np.asarray(warp(IMAGE, H_PERSP, (12, 14), padding=padding))
        weighs = np.asarray(warp(bumped, H_PERSP, (12, 14), padding=padding)) != clean
        assert 0 < weighs.sum() < 20
        np.testing.assert_array_equal(~np.isfinite(out), weighs)
        np.testing.assert_allclose(out[~weighs], clean[~weighs], atol=1e-14)

    def loss(quad):
        out = pj.rectify(image, quad, (8, 8))
        return jnp.sum(jnp.where(jnp.isfinite(out), out, 0.0) ** 2)

    grad = jax.jit(jax.grad(loss))(CORNERS)
    assert np.isfinite(grad).all() and np.abs(grad).max() > 0


def test_gradient_finite_where_w_reaches_zero():
    # w = 1 - 0.2 x in the output frame (adj(H) row 3): exactly 0 at the output pixel x = 5
    h = np.linalg.inv(np.array([[1.0, 0, 0], [0, 1, 0], [-0.2, 0, 1]]))

    @jax.jit
    def loss(h):
        return sum((pj.warp_perspective(IMAGE, h, (12, 20), mode=m, padding=p) ** 2).sum()
                   for m, p in (("bilinear", "zeros"), ("bilinear", "border"),
                                ("bilinear", "reflection"), ("bicubic", "zeros")))

    value, grad = jax.value_and_grad(loss)(h)
    assert np.isfinite(value) and np.isfinite(grad).all()


# ---------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["bilinear", "bicubic"])
def test_check_grads_image_and_corners(mode):
    def f(image, corners):
        return pj.warp_perspective(image, pj.quad_to_quad(TEMPLATE, corners), (9, 10), mode=mode)

    # reverse mode only: forward mode is checked against reverse mode in test_sampling.py
    check_grads(jax.jit(f), (IMAGE, CORNERS), order=1, modes=["rev"], eps=1e-6)


def test_check_grads_h_with_padding():
    def f(h):
        return jnp.stack([pj.warp_perspective(IMAGE, h, (9, 10), padding=p, fill_value=0.5)
                          for p in ("border", "reflection", "fill")])

    check_grads(jax.jit(f), (H_PERSP,), order=1, modes=["rev"], eps=1e-6)


def test_identity_warp_has_nonzero_corner_gradient():
    image = jnp.asarray(IMAGE, jnp.float32)
    target = jnp.roll(image, 1, axis=1)

    @jax.jit
    def grad(corners):
        def loss(corners):
            h = pj.quad_to_quad(TEMPLATE, corners)
            return jnp.sum((pj.warp_perspective(image, h, (12, 14)) - target) ** 2)
        return jax.grad(loss)(corners)

    g = grad(jnp.asarray(TEMPLATE, jnp.float32))
    assert np.isfinite(g).all() and np.abs(g).min() > 1e-3


def test_grad_wrt_h_needs_no_scatter():
    def hlo(argnums):
        fn = jax.grad(lambda im, h: pj.warp_perspective(im, h, (8, 8)).sum(), argnums=argnums)
        return jax.jit(fn).lower(IMAGE, H_PERSP).compile().as_text()

    assert " scatter(" not in hlo(1)
    assert " scatter(" in hlo(0)


# ---------------------------------------------------------------------------------------------
# Dtypes
# ---------------------------------------------------------------------------------------------


def test_dtypes():
    h32 = H_PERSP.astype(np.float32)
    ref = warp(IMAGE, H_PERSP, (12, 14))
    out32 = warp(IMAGE.astype(np.float32), h32, (12, 14))
    assert out32.dtype == jnp.float32
    np.testing.assert_allclose(out32, ref, atol=1e-5)
    out16 = warp(jnp.asarray(IMAGE, jnp.bfloat16), h32, (12, 14))
    assert out16.dtype == jnp.bfloat16
    np.testing.assert_allclose(out16.astype(np.float32), ref, atol=2e-2)
    u8 = (IMAGE * 255).astype(np.uint8)
    out8 = warp(u8, h32, (12, 14))
    assert out8.dtype == jnp.float32
    # the two compile to different fusions (an integer image skips the non-finite-pixel cond),
    # whose float32 source coordinates may differ by an ulp or two (~1e-6 px) where the image
    # changes by up to 255 per px
    np.testing.assert_allclose(out8, warp(u8.astype(np.float32), h32, (12, 14)), atol=1e-3)


# ---------------------------------------------------------------------------------------------
# Memory: a 4096 × 4096 × 3 float32 warp, forward and backward
# ---------------------------------------------------------------------------------------------


def test_large_warp_forward_and_backward():
    size = 4096
    image = jax.random.uniform(jax.random.key(0), (size, size, 3), jnp.float32)
    template = pj.template_corners((size, size), jnp.float32)
    corners = template + jnp.array([[3.0, -2], [1, 4], [-2, 1], [2, 2]], jnp.float32)

    @jax.jit
    def loss_and_grad(corners):
        def loss(corners):
            out = pj.warp_perspective(image, pj.quad_to_quad(template, corners), (size, size))
            return jnp.mean(out)
        return jax.value_and_grad(loss)(corners)

    loss, grad = loss_and_grad(corners)
    assert np.isfinite(float(loss)) and np.isfinite(grad).all() and np.abs(grad).max() > 0


# ---------------------------------------------------------------------------------------------
# Errors
# ---------------------------------------------------------------------------------------------


def test_bad_arguments():
    with pytest.raises(ValueError, match="image"):
        pj.warp_perspective(np.zeros(5), H_PERSP, (4, 4))
    with pytest.raises(ValueError, match="H"):
        pj.warp_perspective(IMAGE, np.eye(2), (4, 4))
    with pytest.raises(ValueError, match="broadcast"):
        pj.warp_perspective(np.zeros((2, 5, 5, 1)), np.zeros((3, 3, 3)), (4, 4))
    for shape in [(4,), (4, 0), (4.0, 4), (-1, 3), "ab", 4, (True, 3)]:
        with pytest.raises(ValueError, match="out_shape"):
            pj.warp_perspective(IMAGE, H_PERSP, shape)
    with pytest.raises(ValueError, match="mode"):
        pj.warp_perspective(IMAGE, H_PERSP, (4, 4), mode="lanczos")
    with pytest.raises(ValueError, match="padding"):
        pj.warp_perspective(IMAGE, H_PERSP, (4, 4), padding="wrap")
    with pytest.raises(TypeError, match="image"):
        pj.warp_perspective(IMAGE.astype(complex), H_PERSP, (4, 4))
    with pytest.raises(ValueError, match="quad"):
        pj.rectify(IMAGE, np.zeros((3, 2)), (4, 4))
    with pytest.raises(TypeError, match="unexpected"):
        pj.rectify(IMAGE, CORNERS, (4, 4), interpolation="bilinear")
