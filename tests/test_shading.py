"""The shading fit (`persp_jax._shading.shaded_template`) and `refine_corners(..., shading=...)`:
a gain and bias that vary across the template are taken into it exactly, nothing is changed
where there is no shading or the image does not match, an occluder does not tilt the fit,
degenerate inputs stay finite (values and gradients), and the refinement under shading.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

from persp_jax import rectify, refine_corners
from persp_jax._shading import shaded_template

N = 48
SHAPE = (N, N)
# the template pixels' positions, -1 to 1 across it, `(N·N, 1)` each
_ys, _xs = np.mgrid[0:N, 0:N] / (N - 1) * 2.0 - 1.0
X, Y = _xs.reshape(-1, 1), _ys.reshape(-1, 1)
ONES = jnp.ones(N * N, jnp.float32)


def texture(seed, channels=1):
    """A smooth random texture `(N·N, C)` in `[0, 1]`-ish, float32."""
    import cv2

    rng = np.random.default_rng(seed)
    planes = [cv2.GaussianBlur(rng.random((N, N)).astype(np.float32), (0, 0), 1.5)
              for _ in range(channels)]
    t = np.stack(planes, -1).reshape(-1, channels)
    return (t - t.mean(0)) / t.std(0) * 0.15 + 0.5


def correlation(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a, b = a - a.mean(0), b - b.mean(0)
    return (a * b).sum(0) / np.sqrt((a * a).sum(0) * (b * b).sum(0))


def test_an_affine_gain_and_bias_across_the_template_are_taken_in_exactly():
    t = texture(0, channels=2)
    gain = np.concatenate([1.3 + 0.25 * X - 0.15 * Y, 0.7 - 0.1 * X + 0.2 * Y], -1)
    bias = np.concatenate([0.1 + 0.05 * X + 0.02 * Y, -0.2 + 0.03 * Y + 0 * X], -1)
    warped = (gain * t + bias).astype(np.float32)
    assert np.all(correlation(t, warped) < 0.99)
    shaded = shaded_template(jnp.asarray(t), jnp.asarray(warped), ONES, ONES, SHAPE)
    # the same up to a global gain and bias: what the normalised losses absorb
    np.testing.assert_allclose(correlation(shaded, warped), 1.0, atol=1e-5)


def test_an_unshaded_image_leaves_the_template_as_it_is():
    rng = np.random.default_rng(1)
    t = texture(1)
    warped = (0.8 * t + 0.1 + rng.normal(0, 0.005, t.shape)).astype(np.float32)
    shaded = np.asarray(shaded_template(jnp.asarray(t), jnp.asarray(warped), ONES, ONES,
                                        SHAPE))
    assert np.max(np.abs(shaded - t)) < 0.02 * t.std()


@pytest.mark.parametrize("negative", [False, True])
def test_no_correction_where_the_image_does_not_match(negative):
    # a view of something else, or a negative: the fit says nothing of the shading
    t = texture(2)
    other = texture(3) if not negative else 1.0 - t
    warped = ((1.0 + 0.3 * X) * other).astype(np.float32)
    shaded = np.asarray(shaded_template(jnp.asarray(t), jnp.asarray(warped), ONES, ONES,
                                        SHAPE))
    np.testing.assert_allclose(shaded, t, atol=1e-6)


def test_an_occluder_does_not_tilt_the_fit():
    # 20 % of the template replaced by noise, the image shaded: the template's other pixels
    # get the image's shading, as without the occluder
    rng = np.random.default_rng(4)
    t = texture(4)
    warped = ((1.0 + 0.2 * X + 0.1 * Y) * t).astype(np.float32)
    occluded = t.reshape(N, N).copy()
    side = int(np.sqrt(0.2) * N)
    occluded[5:5 + side, 20:20 + side] = rng.random((side, side))
    occluded = occluded.reshape(-1, 1).astype(np.float32)
    inliers = np.ones((N, N), bool)
    inliers[5:5 + side, 20:20 + side] = False
    inliers = inliers.ravel()
    shaded = np.asarray(shaded_template(jnp.asarray(occluded), jnp.asarray(warped), ONES, ONES,
                                        SHAPE))
    assert correlation(shaded[inliers], warped[inliers])[0] > 0.999
    assert correlation(occluded[inliers], warped[inliers])[0] < 0.99


def test_weights_leave_pixels_out_of_the_fit():
    # pixels of weight 0 (masked out, or outside the image) take no part
    t = texture(5)
    warped = ((1.0 + 0.3 * X) * t).astype(np.float32)
    spoiled = warped.copy()
    spoiled[: N * N // 4] = 5.0
    mask = np.ones(N * N, np.float32)
    mask[: N * N // 4] = 0.0
    for m, v in ((mask, ONES), (ONES, mask)):
        a = shaded_template(jnp.asarray(t), jnp.asarray(spoiled), jnp.asarray(m),
                            jnp.asarray(v), SHAPE)
        b = shaded_template(jnp.asarray(t), jnp.asarray(warped), ONES, ONES, SHAPE)
        np.testing.assert_allclose(np.asarray(a)[N * N // 4:], np.asarray(b)[N * N // 4:],
                                   atol=2e-4)


@pytest.mark.parametrize("case", ["no weight", "flat template", "flat image", "huge", "tiny"])
def test_degenerate_inputs_give_finite_values_and_gradients(case):
    t = texture(6)
    warped = ((1.0 + 0.2 * X) * t).astype(np.float32)
    mask = ONES
    if case == "no weight":
        mask = jnp.zeros(N * N, jnp.float32)
    elif case == "flat template":
        t = np.full_like(t, 0.5)
    elif case == "flat image":
        warped = np.full_like(warped, 0.3)
    elif case == "huge":
        t, warped = t * 1e30, warped * 1e30
    elif case == "tiny":
        t, warped = t * 1e-20, warped * 1e-20
    t, warped = jnp.asarray(t, jnp.float32), jnp.asarray(warped, jnp.float32)
    shaded = shaded_template(t, warped, mask, ONES, SHAPE)
    assert np.isfinite(np.asarray(shaded)).all()
    if case in ("huge", "tiny"):  # a common scale changes nothing
        reference = shaded_template(t / t.max(), warped / t.max(), mask, ONES, SHAPE)
        np.testing.assert_allclose(np.asarray(shaded / t.max()), np.asarray(reference),
                                   rtol=1e-4, atol=1e-5)
    unit = 1.0 / float(jnp.max(jnp.abs(t)))  # (a constant: its own derivative would underflow)
    grads = jax.grad(lambda t, w: jnp.sum(jnp.sin(unit * shaded_template(t, w, mask, ONES,
                                                                         SHAPE))),
                     argnums=(0, 1))(t, warped)
    for g in grads:
        assert np.isfinite(np.asarray(g)).all()


def test_gradients_match_finite_differences():
    t = jnp.asarray(texture(7), jnp.float64)
    warped = jnp.asarray((1.0 + 0.2 * X - 0.1 * Y) * np.asarray(t) + 0.05 * X, jnp.float64)
    weights = jnp.asarray(np.random.default_rng(8).normal(size=t.shape))
    ones = ONES.astype(jnp.float64)

    def f(t, w):
        return jnp.sum(weights * shaded_template(t, w, ones, ones, SHAPE))

    grads = jax.grad(f, argnums=(0, 1))(t, warped)
    rng = np.random.default_rng(9)
    for k, arg in enumerate((t, warped)):
        direction = jnp.asarray(rng.normal(size=arg.shape))
        args = [t, warped]
        args[k] = arg + 1e-6 * direction
        plus = f(*args)
        args[k] = arg - 1e-6 * direction
        fd = (plus - f(*args)) / 2e-6
        assert float(jnp.sum(grads[k] * direction)) == pytest.approx(float(fd), rel=1e-5)


def test_defaults_find_a_perspective_template_under_shading():
    # a second view lit from one side (the gain rising by a quarter across the template),
    # a little noise: a robust kernel that took the shading for outliers would leave the
    # corners a fraction of a pixel off
    rng = np.random.default_rng(10)
    image = (skimage.data.astronaut().mean(-1) / 255.0).astype(np.float32)[100:400, 100:400]
    quad = (np.float32([[80, 90], [207, 85], [212, 215], [76, 210]])
            + rng.normal(0, 2.0, (4, 2)).astype(np.float32))
    template = np.asarray(rectify(image, quad, (128, 128)))
    xs = np.linspace(0.0, 1.0, image.shape[1], dtype=np.float32)[None, :]
    shaded_image = image * (0.7 + 0.6 * xs) + rng.normal(0, 0.01, image.shape).astype(np.float32)
    start = quad + rng.normal(0.0, 3.0, (4, 2)).astype(np.float32)
    with_shading = refine_corners(template, shaded_image, start)
    without = refine_corners(template, shaded_image, start, shading=False)
    error = [float(np.mean(np.linalg.norm(np.asarray(r.corners) - quad, axis=-1)))
             for r in (with_shading, without)]
    assert bool(with_shading.success)
    assert error[0] < 0.05
    assert error[0] < 0.5 * error[1]


def test_a_shading_the_coarser_levels_miss_is_fitted_again_near_the_optimum():
    # a 64-px perspective template of camera() and a view whose gain rises by a quarter across
    # it, no noise: the coarser levels' losses have no term for a shading and leave the corners
    # 0.3-0.6 px off, where the fit takes in only part of it, and the finest solve ended as far
    # off. Fitted again where a first finest solve ends, the shading is taken in
    image = (skimage.data.camera()[100:260, 150:310] / 255.0).astype(np.float32)
    square = np.float32([[48, 48], [111, 48], [111, 111], [48, 111]])
    xs = np.linspace(0.0, 1.0, image.shape[1], dtype=np.float32)[None, :]
    shaded_image = image * (0.7 + 0.6 * xs)
    for seed in (10, 11):
        rng = np.random.default_rng(seed)
        quad = square + rng.normal(0, 2.0, (4, 2)).astype(np.float32)
        template = np.asarray(rectify(image, quad, (64, 64)))
        start = quad + rng.normal(0.0, 3.0, (4, 2)).astype(np.float32)
        error = [float(np.mean(np.linalg.norm(np.asarray(r.corners) - quad, axis=-1)))
                 for r in (refine_corners(template, shaded_image, start),
                           refine_corners(template, shaded_image, start, shading=False))]
        assert error[0] < 0.15, (seed, error)
        assert error[0] < 0.3 * error[1], (seed, error)
