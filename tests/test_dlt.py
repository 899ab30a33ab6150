"""homography_from_points: the normalised, weighted DLT for N >= 4 correspondences."""

import cv2
import jax
import jax.numpy as jnp
import kornia
import numpy as np
import pytest
import torch
from jax.test_util import check_grads

import persp_jax as pj

H_TRUE = np.array([[1.1, 0.12, 5.0], [0.04, 0.92, -3.0], [8e-4, -1.2e-3, 1.0]])


def _noisy(rng, n=20, sigma=0.5, batch=()):
    src = rng.uniform(0, 200, batch + (n, 2))
    dst = np.asarray(pj.transform_points(H_TRUE, src)) + rng.normal(0, sigma, batch + (n, 2))
    return src, dst


def _rms(h, src, dst):
    err = np.asarray(pj.transform_points(np.asarray(h, np.float64), src)) - dst
    return np.sqrt(np.mean(np.sum(err**2, axis=-1)))


@pytest.fixture(scope="module")
def noisy():
    return _noisy(np.random.default_rng(0))


fit = jax.jit(pj.homography_from_points, static_argnames="return_valid")


# ---------------------------------------------------------------------------------------------
# shapes, batching, jit, vmap
# ---------------------------------------------------------------------------------------------


def test_shapes_batching_vmap_jit():
    src, dst = _noisy(np.random.default_rng(1), n=7, batch=(2, 3))
    weights = np.random.default_rng(2).uniform(0.5, 2.0, (3, 7))  # broadcasts over the 2
    h = pj.homography_from_points(src, dst, weights)
    assert h.shape == (2, 3, 3, 3)
    one = pj.homography_from_points(src[1, 2], dst[1, 2], weights[2])
    np.testing.assert_allclose(h[1, 2], one, rtol=1e-10, atol=1e-12)
    vmapped = jax.vmap(jax.vmap(pj.homography_from_points, (0, 0, 0)), (0, 0, None))(
        src, dst, weights)
    np.testing.assert_allclose(vmapped, h, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(jax.jit(pj.homography_from_points)(src, dst, weights), h,
                               rtol=1e-10, atol=1e-12)
    h2, valid = pj.homography_from_points(src, dst[0], return_valid=True)  # dst broadcast
    assert h2.shape == (2, 3, 3, 3) and valid.shape == (2, 3) and bool(valid.all())


def test_dtypes(noisy):
    src, dst = (a.astype(np.float32) for a in noisy)
    h64 = pj.homography_from_points(src.astype(np.float64), dst.astype(np.float64))
    h32 = pj.homography_from_points(src, dst)
    assert h64.dtype == jnp.float64 and h32.dtype == jnp.float32
    # float32 is computed in float64 and rounded once
    np.testing.assert_allclose(h32, h64.astype(np.float32), rtol=0, atol=0)
    h16 = pj.homography_from_points(jnp.asarray(src, jnp.float16), jnp.asarray(dst, jnp.float16))
    assert h16.dtype == jnp.float16
    hint = pj.homography_from_points(np.round(src).astype(np.int32), np.round(dst).astype(np.int32))
    assert jnp.issubdtype(hint.dtype, jnp.floating)
    g32 = jax.grad(lambda s: pj.homography_from_points(s, dst.astype(np.float32))[0, 2])(
        src.astype(np.float32))
    assert g32.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(g32)))


# ---------------------------------------------------------------------------------------------
# known values
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_four_points_equal_quad_to_quad(seed):
    rng = np.random.default_rng(10 + seed)
    src = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]) * rng.uniform(50, 500) + rng.uniform(
        -100, 100, (4, 2))
    dst = src + rng.normal(0, 20, (4, 2)) + rng.uniform(-300, 300, 2)
    np.testing.assert_allclose(fit(src, dst), pj.quad_to_quad(src, dst), rtol=0, atol=1e-8)


def test_exact_points_recover_homography():
    src = np.random.default_rng(3).uniform(-50, 400, (12, 2))
    dst = np.asarray(pj.transform_points(H_TRUE, src))
    np.testing.assert_allclose(fit(src, dst), H_TRUE, rtol=1e-10, atol=1e-12)


def test_zero_h22_stays_finite_and_maps_points():
    # H[2, 2] = 0: the origin of src maps to infinity
    h_true = np.array([[1.0, 0.2, 3.0], [0.1, 1.0, 2.0], [0.01, 0.02, 0.0]])
    src = np.array([[10, 20], [60, 15], [70, 80], [15, 70], [40, 40.0]])
    dst = np.asarray(pj.transform_points(h_true, src))
    h, valid = fit(src, dst, return_valid=True)
    # the eigenvector leaves H[2, 2] at rounding level, not exactly 0: the scale is then large
    assert bool(valid) and np.all(np.isfinite(h))
    np.testing.assert_allclose(pj.transform_points(h, src), dst, rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# references: OpenCV and kornia
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.3, 2.0])
def test_reprojection_residual_matches_opencv(sigma):
    # OpenCV refines the DLT by Levenberg-Marquardt on the reprojection error, so it is the lower
    # bound; the normalised DLT must come within 1 % of it.
    for seed in range(4):
        src, dst = _noisy(np.random.default_rng(20 + seed), n=25, sigma=sigma)
        h_cv, _ = cv2.findHomography(src, dst, method=0)
        ours, theirs = _rms(fit(src, dst), src, dst), _rms(h_cv, src, dst)
        assert ours <= 1.01 * theirs, (seed, ours, theirs)


def _kornia(src, dst, weights=None):
    return kornia.geometry.homography.find_homography_dlt(
        src, dst, weights=weights, solver="svd")


def test_values_match_kornia():
    rng = np.random.default_rng(4)
    src, dst = _noisy(rng, n=15, sigma=1.0, batch=(3,))
    weights = rng.uniform(0.1, 2.0, (3, 15))
    for w in (None, weights):
        theirs = _kornia(torch.from_numpy(src), torch.from_numpy(dst),
                         None if w is None else torch.from_numpy(w)).numpy()
        np.testing.assert_allclose(pj.homography_from_points(src, dst, w), theirs,
                                   rtol=1e-6, atol=1e-9)


def test_gradients_match_kornia():
    rng = np.random.default_rng(5)
    src, dst = _noisy(rng, n=10, sigma=1.0, batch=(2,))
    cotangent = rng.normal(size=(2, 3, 3))
    s, d = torch.tensor(src, requires_grad=True), torch.tensor(dst, requires_grad=True)
    (_kornia(s, d) * torch.from_numpy(cotangent)).sum().backward()

    def loss(src, dst):
        return jnp.sum(pj.homography_from_points(src, dst) * cotangent)

    g_src, g_dst = jax.grad(loss, argnums=(0, 1))(src, dst)
    np.testing.assert_allclose(g_src, s.grad.numpy(), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(g_dst, d.grad.numpy(), rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# weights and gradients
# ---------------------------------------------------------------------------------------------


def test_weights(noisy):
    src, dst = noisy
    n = src.shape[0]
    unweighted = fit(src, dst)
    np.testing.assert_allclose(fit(src, dst, np.full(n, 3.7)), unweighted, rtol=1e-10)
    weights = np.ones(n)
    weights[[2, 5, 11]] = 0.0
    keep = weights > 0
    np.testing.assert_allclose(fit(src, dst, weights), fit(src[keep], dst[keep]),
                               rtol=1e-10, atol=1e-13)
    relative = np.random.default_rng(6).uniform(0.1, 1.0, n)
    np.testing.assert_allclose(fit(src, dst, relative), fit(src, dst, 5 * relative), rtol=1e-10)


def test_check_grads_float64():
    src, dst = _noisy(np.random.default_rng(7), n=6, sigma=2.0)
    weights = np.random.default_rng(8).uniform(0.5, 1.5, 6)
    check_grads(lambda s, d, w: pj.homography_from_points(s, d, w), (src, dst, weights),
                order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


def test_gradient_of_symmetric_set_is_finite():
    # a square to a square: repeated large eigenvalues of the normal matrix (JAX's eigh rule -> NaN)
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]])
    g = jax.grad(lambda s: jnp.sum(pj.homography_from_points(s, 3 * square)))(square)
    assert np.all(np.isfinite(g))
    g4 = jax.grad(lambda s: jnp.sum(pj.homography_from_points(s, 3 * square[:4])))(square[:4])
    np.testing.assert_allclose(g4, jax.grad(lambda s: jnp.sum(pj.quad_to_quad(s, 3 * square[:4])))(
        square[:4]), atol=1e-8)


# ---------------------------------------------------------------------------------------------
# degenerate sets
# ---------------------------------------------------------------------------------------------

_GOOD = np.array([[0, 0], [10, 1], [11, 9], [1, 12], [5, 6], [8, 3.0]])
_LINE = np.stack([np.linspace(0, 10, 6), 2 * np.linspace(0, 10, 6) + 1], axis=-1)
_DEGENERATE = {
    "collinear src": (_LINE, _GOOD, None),
    "collinear dst": (_GOOD, _LINE, None),
    "three distinct points": (_GOOD[[0, 1, 2, 0, 1, 2]], _GOOD[[3, 4, 5, 3, 4, 5]], None),
    "all but one collinear": (np.concatenate([_LINE[:5], [[3.0, -4.0]]]), _GOOD, None),
    "nan point": (np.where(np.arange(12).reshape(6, 2) == 3, np.nan, _GOOD), _GOOD * 2, None),
    "negative weight": (_GOOD, _GOOD * 2, np.array([1, 1, -1, 1, 1, 1.0])),
    "zero weights": (_GOOD, _GOOD * 2, np.zeros(6)),
    "three weighted points": (_GOOD, _GOOD * 2, np.array([1, 1, 1, 0, 0, 0.0])),
}


def test_degenerate_sets_are_flagged_zero_and_have_finite_gradients():
    names = list(_DEGENERATE)
    src = np.stack([_DEGENERATE[k][0] for k in names] + [_GOOD])
    dst = np.stack([_DEGENERATE[k][1] for k in names] + [_GOOD * 2 + 1])
    weights = np.stack([np.ones(6) if _DEGENERATE[k][2] is None else _DEGENERATE[k][2]
                        for k in names] + [np.ones(6)])
    h, valid = fit(src, dst, weights, return_valid=True)
    flags = dict(zip(names + ["good"], valid.tolist(), strict=True))
    assert flags == dict.fromkeys(names, False) | {"good": True}
    np.testing.assert_array_equal(h[:-1], 0.0)
    grads = jax.jit(jax.grad(lambda s, d, w: jnp.sum(pj.homography_from_points(s, d, w) ** 2),
                             argnums=(0, 1, 2)))(src, dst, weights)
    for g in grads:
        assert np.all(np.isfinite(g))
        np.testing.assert_array_equal(g[:-1], 0.0)


@pytest.mark.parametrize("name", list(_DEGENERATE))
def test_check_correspondences_raises(name):
    src, dst, weights = _DEGENERATE[name]
    with pytest.raises(ValueError, match="correspondence set"):
        pj.check_correspondences(src, dst, weights)


def test_check_correspondences_names_batch_index():
    src = np.stack([_GOOD, _LINE])
    with pytest.raises(ValueError, match=r"batch index \(1,\).*collinear"):
        pj.check_correspondences(src, _GOOD)
    pj.check_correspondences(_GOOD, _GOOD * 2 + 1)  # no error


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "src, dst, weights, match",
    [
        (np.zeros((3, 2)), np.zeros((3, 2)), None, "at least 4"),
        (np.zeros((5, 2)), np.zeros((6, 2)), None, "same number of points"),
        (np.zeros((5, 3)), np.zeros((5, 2)), None, "`src` must have shape"),
        (np.zeros((5, 2)), np.zeros(5), None, "`dst` must have shape"),
        (np.zeros((5, 2)), np.zeros((5, 2)), np.ones(4), "`weights` must have shape"),
        (np.zeros((2, 5, 2)), np.zeros((3, 5, 2)), None, "do not broadcast"),
        (np.zeros((2, 5, 2)), np.zeros((2, 5, 2)), np.ones((3, 5)), "do not broadcast"),
    ],
)
def test_bad_shapes(src, dst, weights, match):
    with pytest.raises(ValueError, match=match):
        pj.homography_from_points(src, dst, weights)


def test_bad_dtype():
    with pytest.raises(TypeError, match="`src`"):
        pj.homography_from_points(np.zeros((5, 2), np.complex64), np.zeros((5, 2)))
    with pytest.raises(TypeError, match="`weights`"):
        pj.homography_from_points(np.zeros((5, 2)), np.zeros((5, 2)), np.array(["a"] * 5))
