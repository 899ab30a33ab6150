"""Gaussian pyramid: OpenCV's pyrDown values and sizes, coordinate scaling, default levels, the
prefiltered levels (one 9-tap pass) against blur-then-pyramid."""

import cv2
import numpy as np
import pytest

from persp_jax.pyramid import (
    blur,
    default_levels,
    from_level,
    gaussian_pyramid,
    prefiltered_levels,
    pyr_down,
    to_level,
)


@pytest.mark.parametrize("shape", [(32, 48), (33, 47), (7, 9), (20, 30, 3)])
def test_pyr_down_matches_opencv(shape):
    rng = np.random.default_rng(0)
    image = rng.random(shape)
    ours = np.asarray(pyr_down(image))
    ref = cv2.pyrDown(image)  # BORDER_DEFAULT = REFLECT_101, size ((W+1)//2, (H+1)//2)
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, atol=1e-12)


@pytest.mark.parametrize("shape", [(40, 33), (9, 5, 3), (4, 7), (2, 6), (1, 5)])
def test_prefiltered_levels_are_the_pyramid_of_the_blurred_image(shape):
    # sides of 4 or less cannot reflect by the 9-tap kernel's 4 pixels: two passes there
    image = np.random.default_rng(1).random(shape)
    ours = prefiltered_levels(image, 3)
    ref = gaussian_pyramid(blur(image), 3)[1:]
    assert [a.shape for a in ours] == [b.shape for b in ref]
    for a, b in zip(ours, ref, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    # and the blur itself is OpenCV's GaussianBlur (5x5 binomial, BORDER_REFLECT_101)
    if min(shape[:2]) > 2:
        np.testing.assert_allclose(blur(image), cv2.GaussianBlur(image, (5, 5), 0), atol=1e-12)
    assert prefiltered_levels(image, 1) == []


def test_pyr_down_float32_keeps_dtype():
    image = np.random.default_rng(1).random((16, 16)).astype(np.float32)
    out = pyr_down(image)
    assert out.dtype == np.float32
    np.testing.assert_allclose(np.asarray(out), cv2.pyrDown(image), atol=1e-6)


def test_coordinates_scale_by_two_per_level():
    # The binomial blur keeps a linear ramp; decimation keeps the even pixels, so level-l pixel
    # (j, i) holds the ramp's value at the level-0 point from_level((j, i), l) = 2**l (j, i).
    h, w = 64, 80
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    ramp = 0.3 * xs + 0.7 * ys + 1.0
    pyramid = gaussian_pyramid(ramp, 3)
    for level, img in enumerate(pyramid):
        img = np.asarray(img)
        li, lj = np.mgrid[0:img.shape[0], 0:img.shape[1]].astype(np.float64)
        p0 = np.asarray(from_level(np.stack([lj, li], -1), level))
        expected = 0.3 * p0[..., 0] + 0.7 * p0[..., 1] + 1.0
        inner = slice(2, -2)  # the reflected border is not linear
        np.testing.assert_allclose(img[inner, inner], expected[inner, inner], atol=1e-9)
    np.testing.assert_allclose(np.asarray(to_level(from_level(p0, 2), 2)), p0)


def test_pyramid_sizes():
    sizes = [np.asarray(p).shape for p in gaussian_pyramid(np.zeros((129, 64, 2)), 4)]
    assert sizes == [(129, 64, 2), (65, 32, 2), (33, 16, 2), (17, 8, 2)]


@pytest.mark.parametrize("side, levels", [(16, 1), (31, 1), (32, 2), (63, 2), (64, 3),
                                          (128, 4), (256, 5), (512, 6)])
def test_default_levels(side, levels):
    assert default_levels(side, side) == levels
    assert default_levels(side, 4 * side) == levels  # the smaller side decides


def test_errors():
    with pytest.raises(ValueError, match="levels"):
        gaussian_pyramid(np.zeros((8, 8)), 0)
    with pytest.raises(ValueError, match="image"):
        pyr_down(np.zeros((2, 8, 8, 1)))
    with pytest.raises(ValueError, match="levels"):
        prefiltered_levels(np.zeros((8, 8)), 0)
    with pytest.raises(ValueError, match="image"):
        prefiltered_levels(np.zeros((2, 8, 8, 1)), 2)


def test_gradients_check_grads():
    from jax.test_util import check_grads

    image = np.random.default_rng(3).random((9, 11, 2))
    check_grads(pyr_down, (image,), order=2, modes=("fwd", "rev"))
    check_grads(lambda im: gaussian_pyramid(im, 2)[-1], (image,), order=1, modes=("fwd", "rev"))
    check_grads(lambda im: prefiltered_levels(im, 3)[-1], (image,), order=1,
                modes=("fwd", "rev"))
