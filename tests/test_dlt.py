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
from persp_jax import dlt

H_TRUE = np.array([[1.1, 0.12, 5.0], [0.04, 0.92, -3.0], [8e-4, -1.2e-3, 1.0]])


def _noisy(rng, n=12, sigma=0.5, batch=()):
    src = rng.uniform(0, 200, batch + (n, 2))
    dst = np.asarray(pj.transform_points(H_TRUE, src)) + rng.normal(0, sigma, batch + (n, 2))
    return src, dst


def _rms(h, src, dst):
    err = np.asarray(pj.transform_points(np.asarray(h, np.float64), src)) - dst
    return np.sqrt(np.mean(np.sum(err**2, axis=-1)))


@pytest.fixture(scope="module")
def noisy():
    return _noisy(np.random.default_rng(0))


# Jitted once and reused: every new shape costs a compilation of the fit (about a second).
fit = jax.jit(pj.homography_from_points, static_argnames="return_valid")


@jax.jit
def grad_fit(src, dst, weights, cotangent):
    """Gradients of `<H, cotangent>` w.r.t. src, dst and weights."""
    return jax.grad(lambda *a: jnp.sum(pj.homography_from_points(*a) * cotangent),
                    argnums=(0, 1, 2))(src, dst, weights)


# ---------------------------------------------------------------------------------------------
# shapes, batching, jit, vmap
# ---------------------------------------------------------------------------------------------


def test_shapes_batching_vmap_jit():
    src, dst = _noisy(np.random.default_rng(1), batch=(2, 3))
    weights = np.random.default_rng(2).uniform(0.5, 2.0, (3, 12))  # broadcasts over the 2
    h = pj.homography_from_points(src, dst, weights)  # eager
    assert h.shape == (2, 3, 3, 3)
    for i, j in ((0, 0), (1, 2)):  # `fit` is jitted
        np.testing.assert_allclose(h[i, j], fit(src[i, j], dst[i, j], weights[j]),
                                   rtol=1e-10, atol=1e-12)
    vmapped = jax.vmap(jax.vmap(pj.homography_from_points, (0, 0, 0)), (0, 0, None))(
        src, dst, weights)
    np.testing.assert_allclose(vmapped, h, rtol=1e-10, atol=1e-12)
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
    g32 = grad_fit(src, dst, np.ones(12, np.float32), np.ones((3, 3)))
    assert all(g.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(g))) for g in g32)


# ---------------------------------------------------------------------------------------------
# known values
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_four_points_equal_quad_to_quad(seed):
    rng = np.random.default_rng(10 + seed)
    src = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]]) * rng.uniform(50, 500) + rng.uniform(
        -100, 100, (4, 2))
    dst = src + rng.normal(0, 20, (4, 2)) + rng.uniform(-300, 300, 2)
    np.testing.assert_allclose(fit(src, dst, np.ones(4)), pj.quad_to_quad(src, dst), rtol=0,
                               atol=1e-8)


def test_exact_points_recover_homography():
    src = np.random.default_rng(3).uniform(-50, 400, (12, 2))  # the shape of `noisy`
    dst = np.asarray(pj.transform_points(H_TRUE, src))
    np.testing.assert_allclose(fit(src, dst, np.ones(12)), H_TRUE, rtol=1e-10, atol=1e-12)


def test_zero_h22_stays_finite_and_maps_points():
    # H[2, 2] = 0: the origin of src maps to infinity
    h_true = np.array([[1.0, 0.2, 3.0], [0.1, 1.0, 2.0], [0.01, 0.02, 0.0]])
    src = np.array([[10, 20], [60, 15], [70, 80], [15, 70], [40, 40], [30, 55.0]])
    dst = np.asarray(pj.transform_points(h_true, src))
    h, valid = pj.homography_from_points(src, dst, return_valid=True)
    # the eigenvector leaves H[2, 2] at rounding level, not exactly 0: the scale is then large
    assert bool(valid) and np.all(np.isfinite(h))
    np.testing.assert_allclose(pj.transform_points(h, src), dst, rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# references: OpenCV and kornia
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def noisy_batch():
    """Four noisy sets of 12 correspondences, noise sigma 0.3, 0.3, 2 and 2 px."""
    rng = np.random.default_rng(4)
    src, dst = _noisy(rng, sigma=0.0, batch=(4,))
    dst = dst + rng.normal(size=dst.shape) * np.array([0.3, 0.3, 2.0, 2.0])[:, None, None]
    return src, dst, rng.uniform(0.1, 2.0, (4, 12))


def test_reprojection_residual_matches_opencv(noisy_batch):
    # OpenCV refines the DLT by Levenberg-Marquardt on the reprojection error, so it is the lower
    # bound; the normalised DLT must come within 1 % of it.
    src, dst, _ = noisy_batch
    h = fit(src, dst, np.ones((4, 12)))
    for k in range(4):
        h_cv, _ = cv2.findHomography(src[k], dst[k], method=0)
        ours, theirs = _rms(h[k], src[k], dst[k]), _rms(h_cv, src[k], dst[k])
        assert ours <= 1.01 * theirs, (k, ours, theirs)
        assert ours >= 0.999 * theirs  # and it is not better than the optimum: a sanity check


def _kornia(src, dst, weights=None):
    return kornia.geometry.homography.find_homography_dlt(
        src, dst, weights=weights, solver="svd")


def test_values_match_kornia(noisy_batch):
    src, dst, weights = noisy_batch
    for w in (np.ones((4, 12)), weights):
        theirs = _kornia(torch.from_numpy(src), torch.from_numpy(dst), torch.from_numpy(w))
        np.testing.assert_allclose(fit(src, dst, w), theirs.numpy(), rtol=1e-6, atol=1e-9)
    unweighted = _kornia(torch.from_numpy(src), torch.from_numpy(dst)).numpy()
    np.testing.assert_allclose(fit(src, dst, np.ones((4, 12))), unweighted, rtol=1e-6, atol=1e-9)


def test_gradients_match_kornia(noisy_batch):
    src, dst, weights = noisy_batch
    cotangent = np.random.default_rng(5).normal(size=(4, 3, 3))
    s, d = torch.tensor(src, requires_grad=True), torch.tensor(dst, requires_grad=True)
    w = torch.tensor(weights, requires_grad=True)
    (_kornia(s, d, w) * torch.from_numpy(cotangent)).sum().backward()
    g_src, g_dst, g_w = grad_fit(src, dst, weights, cotangent)
    np.testing.assert_allclose(g_src, s.grad.numpy(), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(g_dst, d.grad.numpy(), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(g_w, w.grad.numpy(), rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------------------------------------
# weights and gradients
# ---------------------------------------------------------------------------------------------


def test_weights(noisy):
    src, dst = noisy
    n = src.shape[0]
    unweighted = fit(src, dst, np.ones(n))
    np.testing.assert_allclose(fit(src, dst, np.full(n, 3.7)), unweighted, rtol=1e-10)
    weights = np.ones(n)
    weights[[2, 5, 11]] = 0.0  # dropped: 9 points left
    keep = weights > 0
    np.testing.assert_allclose(fit(src, dst, weights), fit(src[keep], dst[keep], weights[keep]),
                               rtol=1e-10, atol=1e-13)
    relative = np.random.default_rng(6).uniform(0.1, 1.0, n)
    np.testing.assert_allclose(fit(src, dst, relative), fit(src, dst, 5 * relative), rtol=1e-10)


def _fit_in_frame(src, dst, frame_weights, weights):
    src, dst, frame_weights, weights = map(jnp.asarray, (src, dst, frame_weights, weights))
    frame = dlt.normalised_frame(src, dst, frame_weights)
    return dlt.fit_in_frame(frame, weights, float(jnp.finfo(src.dtype).eps))


def test_fit_in_a_fixed_frame():
    """The robust estimator's weighted DLTs: the points normalised once (`normalised_frame`),
    fitted under other weights (`fit_in_frame`)."""
    rng = np.random.default_rng(9)
    src, dst = _noisy(rng, n=40, sigma=1.0)
    weights = rng.uniform(0.0, 1.0, 40)
    same, ok = _fit_in_frame(src, dst, weights, weights)
    assert bool(ok)
    np.testing.assert_allclose(same, fit(src, dst, weights), rtol=1e-10, atol=1e-13)
    # normalised under other weights: another algebraic weighting, as good a fit
    other, ok = _fit_in_frame(src, dst, np.ones(40), weights)
    assert bool(ok)
    assert _rms(other, src, dst) < 1.02 * _rms(fit(src, dst, weights), src, dst)
    exact = np.asarray(pj.transform_points(H_TRUE, src))
    np.testing.assert_allclose(_fit_in_frame(src, exact, np.ones(40), weights)[0], H_TRUE,
                               rtol=1e-9, atol=1e-12)
    # float32 in, float32 out, the float64 answer rounded
    h32, ok = _fit_in_frame(src.astype(np.float32), dst.astype(np.float32),
                            np.ones(40, np.float32), weights.astype(np.float32))
    assert h32.dtype == jnp.float32 and bool(ok)
    np.testing.assert_allclose(h32, other, rtol=2e-5, atol=1e-6)
    # flagged: no weight, or fewer than four weighted points
    for bad in (np.zeros(40), np.where(np.arange(40) < 3, 1.0, 0.0)):
        h, ok = _fit_in_frame(src, dst, np.ones(40), bad)
        assert not bool(ok)
        np.testing.assert_array_equal(h, 0.0)
    check_grads(lambda s, d, w: _fit_in_frame(s, d, np.ones(40), w)[0], (src, dst, weights),
                order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


def _symmetric_set():
    """Three concentric squares (12 points) mapped to themselves scaled: 4-fold symmetry gives
    repeated large eigenvalues of the normal matrix, where JAX's own `eigh` gradient is NaN."""
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1.0]])
    src = np.concatenate([square, 2 * square, 3.5 * square[:, ::-1] * [1, -1]])
    return src, 3 * src + 1


@pytest.mark.parametrize("case", ["noisy", "symmetric"])
def test_check_grads_float64(case):
    if case == "noisy":
        src, dst = _noisy(np.random.default_rng(7), sigma=2.0)
    else:
        src, dst = _symmetric_set()
    weights = np.random.default_rng(8).uniform(0.5, 1.5, 12) if case == "noisy" else np.ones(12)
    check_grads(fit, (src, dst, weights), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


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
    h, valid = pj.homography_from_points(src, dst, weights, return_valid=True)
    flags = dict(zip(names + ["good"], valid.tolist(), strict=True))
    assert flags == dict.fromkeys(names, False) | {"good": True}
    np.testing.assert_array_equal(h[:-1], 0.0)
    grads = grad_fit(src, dst, weights, np.ones((3, 3)))
    for g in grads:
        assert np.all(np.isfinite(g))
        np.testing.assert_array_equal(g[:-1], 0.0)


def test_float32_gradients_at_large_coordinates_are_finite():
    # sets whose spread, offset and destination scale are each 1e-3 to 1e30 (the normalisation's
    # sums of squares would overflow float32 beyond ~1e19); many are degenerate in float32 (a
    # spread far below the offset): flagged, with zero gradients
    rng = np.random.default_rng(12)
    n_sets = 256
    spread, offset, scale = (10.0 ** rng.uniform(-3, 30, (3, n_sets, 1, 1)))
    src = rng.normal(size=(n_sets, 8, 2)) * spread + rng.normal(size=(n_sets, 1, 2)) * offset
    dst = rng.normal(size=(n_sets, 8, 2)) * scale
    src, dst = src.astype(np.float32), dst.astype(np.float32)
    h, valid = fit(src, dst, return_valid=True)
    assert np.all(np.isfinite(np.asarray(h)))
    assert 0 < int(np.sum(valid)) < n_sets
    grads = grad_fit(src, dst, np.ones((n_sets, 8), np.float32), np.ones((3, 3), np.float32))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_array_equal(np.asarray(g)[~np.asarray(valid)], 0.0)


@pytest.mark.parametrize("name", list(_DEGENERATE))
def test_check_correspondences_raises(name):
    src, dst, weights = _DEGENERATE[name]
    with pytest.raises(ValueError, match="correspondence set"):
        pj.check_correspondences(src, dst, weights)


def test_check_correspondences_names_batch_index():
    src = np.stack([_GOOD, _GOOD, _GOOD * 2, _LINE, _GOOD, _GOOD, _GOOD, _GOOD, _GOOD])
    with pytest.raises(ValueError, match=r"batch index \(3,\).*collinear in `src`"):
        pj.check_correspondences(src, _GOOD, np.ones((9, 6)))  # the shape tested above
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


_P = np.random.default_rng(0).uniform(0, 100, (5, 2))


@pytest.mark.parametrize(
    "src, dst, weights, valid, error, match",
    [
        (None, _P, None, [True] * 5, TypeError, "`src` must be"),
        (np.ones(3), _P, None, [True] * 5, ValueError, "`src` must have shape"),
        ([[0, 1], [2]], _P, None, [True] * 5, TypeError, "`src` must be"),
        (_P, None, None, [True] * 5, TypeError, "`dst` must be"),
        (_P, np.ones(5), None, [True] * 5, ValueError, "`dst` must have shape"),
        (_P, _P[:4], None, [True] * 4, ValueError, "same number of points"),
        (_P, _P, "abcde", [True] * 5, TypeError, "`weights` must be"),
        (_P, _P, np.ones(4), [True] * 5, ValueError, "`weights` must have shape"),
        (_P, _P, None, [True] * 4, ValueError, "`valid` must have shape"),
        (_P, _P, None, "yes", TypeError, "`valid` must be"),
        (np.stack([_P] * 2), _P, None, np.ones((3, 5), bool), ValueError, "do not broadcast"),
        (np.stack([_P] * 2), np.stack([_P] * 3), None, [True] * 5, ValueError, "do not broadcast"),
    ],
)
def test_check_correspondences_with_valid_checks_its_arguments(src, dst, weights, valid, error,
                                                                 match):
    with pytest.raises(error, match=match):
        pj.check_correspondences(src, dst, weights, valid=valid)


def test_weights_near_the_dtype_limits():
    # only relative weights matter: uniform weights of 1e37 (or 3e38) give the unit weights'
    # homography, and a finite gradient
    src, dst = _noisy(np.random.default_rng(11), n=10)
    src, dst = src.astype(np.float32), dst.astype(np.float32)
    unit = pj.homography_from_points(src, dst, np.ones(10, np.float32))
    for scale in (1e37, 3e38, 1e-35):
        weights = jnp.full(10, scale, jnp.float32)
        np.testing.assert_allclose(pj.homography_from_points(src, dst, weights), unit, rtol=1e-5,
                                   atol=1e-7)
        gradient = jax.grad(lambda w: jnp.sum(pj.homography_from_points(src, dst, w)))(weights)
        assert np.all(np.isfinite(np.asarray(gradient)))


def test_check_correspondences_under_jit_is_a_type_error():
    with pytest.raises(TypeError, match="`src` is traced"):
        jax.jit(lambda s: pj.check_correspondences(s, s))(jnp.zeros((5, 2)))
