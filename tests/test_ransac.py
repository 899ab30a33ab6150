"""ransac_homography: shapes, dtypes, known values, batching, gradients, bad input, references.

Every call uses N = 64 matches and the same options where it can, so that the module's jitted
search compiles once per dtype and transform.
"""

import cv2
import jax
import jax.extend.random
import jax.numpy as jnp
import kornia
import numpy as np
import pytest
import torch
from jax.test_util import check_grads
from jaxtyping import TypeCheckError

import persp_jax as pj
from persp_jax import ransac

N = 64
H_TRUE = np.array([[1.05, 0.08, 12.0], [-0.04, 0.97, 7.0], [2e-4, -1e-4, 1.0]])
SHAPE = (120, 160)  # (h, w) of the image whose rectangle measures the error


def _matches(seed, outliers=0.0, noise=0.0, n=N):
    rng = np.random.default_rng(seed)
    src = rng.uniform([0, 0], [SHAPE[1] - 1, SHAPE[0] - 1], (n, 2))
    dst = np.asarray(pj.transform_points(H_TRUE, src)) + rng.normal(0, noise, (n, 2))
    bad = rng.permutation(n)[: int(round(outliers * n))]
    dst[bad] = rng.uniform([0, 0], [SHAPE[1] - 1, SHAPE[0] - 1], (len(bad), 2))
    is_inlier = np.ones(n, bool)
    is_inlier[bad] = False
    return src, dst, is_inlier


def _corner_error(h):
    corners = pj.template_corners(SHAPE, jnp.float64)
    got = np.asarray(pj.transform_points(np.asarray(h, np.float64), corners))
    return np.linalg.norm(got - np.asarray(pj.transform_points(H_TRUE, corners)), axis=-1).mean()


KEY = jax.random.key(0)


# ------------------------------------------------------------------------------ shapes, dtypes


def test_shapes_and_dtypes_float64():
    src, dst, _ = _matches(0, 0.3, 0.5)
    r = pj.ransac_homography(src, dst, KEY)
    assert isinstance(r, pj.RansacResult)
    assert r.homography.shape == (3, 3) and r.homography.dtype == jnp.float64
    assert r.inliers.shape == (N,) and r.inliers.dtype == jnp.bool_
    assert r.weights.shape == (N,) and r.weights.dtype == jnp.float64
    for field in (r.num_inliers, r.num_valid, r.num_hypotheses):
        assert field.shape == () and jnp.issubdtype(field.dtype, jnp.integer)
    assert r.score.shape == () and r.success.shape == () and bool(r.success)
    assert int(r.num_valid) == N and int(r.num_inliers) == int(r.inliers.sum())
    assert 0 < float(r.score) <= N and np.all((r.weights >= 0) & (r.weights <= 1))
    assert r.corners(SHAPE).shape == (4, 2)


def test_float32_kept_and_accurate():
    src, dst, _ = _matches(1, 0.3, 0.5)
    r = pj.ransac_homography(src.astype(np.float32), dst.astype(np.float32), KEY)
    assert r.homography.dtype == jnp.float32 and r.weights.dtype == jnp.float32
    assert bool(r.success) and _corner_error(r.homography) < 0.5


def test_legacy_uint32_key_accepted():
    src, dst, _ = _matches(0, 0.3, 0.5)
    r = pj.ransac_homography(src, dst, jax.random.PRNGKey(0))
    assert bool(r.success)


# ------------------------------------------------------------------------------ known values


def test_exact_recovery_without_outliers():
    src, dst, _ = _matches(2)
    r = pj.ransac_homography(src, dst, KEY)
    assert bool(r.success) and int(r.num_inliers) == N
    np.testing.assert_allclose(np.asarray(r.homography), H_TRUE, rtol=1e-9, atol=1e-11)
    # the first batch finds an all-inlier model, and the adaptive bound stops the search there
    assert int(r.num_hypotheses) == 64


def test_recovery_with_half_outliers():
    src, dst, is_inlier = _matches(3, 0.5, 0.5)
    r = pj.ransac_homography(src, dst, KEY)
    assert bool(r.success)
    assert _corner_error(r.homography) < 0.5
    inliers = np.asarray(r.inliers)
    assert np.mean(inliers == is_inlier) > 0.95 and inliers[is_inlier].mean() > 0.95


def test_corners_are_the_mapped_rectangle():
    src, dst, _ = _matches(0, 0.3, 0.5)
    r = pj.ransac_homography(src, dst, KEY)
    np.testing.assert_allclose(
        r.corners(SHAPE), pj.transform_points(r.homography, pj.template_corners(SHAPE)))


def test_mirrored_samples_are_rejected():
    # dst is src mirrored: every sample flips orientation, so no hypothesis is scored
    src, _, _ = _matches(4)
    dst = src * np.array([-1.0, 1.0])
    r = pj.ransac_homography(src, dst, KEY)
    assert not bool(r.success) and int(r.num_hypotheses) == 4096
    assert ransac._oriented(jnp.asarray(src[:4]), jnp.asarray(src[:4] + 3.0))


def test_draws_are_the_words_of_jax_random_uniform():
    # the search's draws, computed a batch at a time, are the stream `jax.random.uniform` makes
    # (its float32 draws: 32-bit words)
    count = jnp.arange(4096, dtype=jnp.uint32)
    for key in (KEY, jax.random.PRNGKey(3)):
        np.testing.assert_array_equal(ransac._uniform(ransac._stream_key(key), count),
                                      jax.random.uniform(key, (4096,), jnp.float32))
    words = jnp.asarray(np.random.default_rng(0).integers(0, 2**32, (3, 512)), jnp.uint32)
    np.testing.assert_array_equal(
        jnp.concatenate(ransac._threefry_2x32(words[0, :2], words[1], words[2])),
        jax.extend.random.threefry_2x32(words[0, :2], jnp.concatenate([words[1], words[2]])))


def test_the_truncated_count_keeps_magsac_best_samples():
    # the batches are ranked by the cheap truncated count and only its best 8 scored by MAGSAC++:
    # MAGSAC++'s own best sample must be among them
    src, dst = (jnp.asarray(x) for x in _matches(8, 0.4, 1.0, n=300)[:2])
    rng = np.random.default_rng(8)
    valid = jnp.ones(300, bool)
    scale = 1.0 / (2.0 * 3.0**2)
    for _ in range(20):
        sample = rng.integers(0, 300, (64, 4))
        h = pj.quad_to_quad(src[sample], dst[sample])
        magsac = np.asarray(ransac._evaluate(h, src, dst, valid, scale, 3.0)[0])
        truncated = np.asarray(ransac._truncated_count(h, src, dst, valid, scale))
        magsac, truncated = (np.where(np.isfinite(x), x, -np.inf) for x in (magsac, truncated))
        assert np.argmax(magsac) in np.argsort(truncated)[-8:]


@pytest.mark.parametrize("noise", [0.5, 1.5, 2.0, 3.0])
def test_the_final_sigma_max_is_three_times_the_measured_noise(noise):
    # σ_max = max(threshold, 3σ̂), σ̂ measured on the model's inliers among uniform outliers
    src, dst, _ = _matches(9, 0.5, noise, n=2000)
    threshold = 3.0
    scale = 1.0 / (2.0 * threshold**2)
    final = ransac._final_scale(jnp.asarray(H_TRUE), jnp.asarray(src), jnp.asarray(dst),
                                jnp.ones(2000, bool), scale)
    sigma_max = (2.0 * float(final)) ** -0.5
    # the window 3.64·threshold truncates the tail of 3 px noise: σ̂ a little low there
    np.testing.assert_allclose(sigma_max, max(threshold, 3.0 * noise),
                               rtol=0.04 if noise < 3 else 0.12)
    if 3.0 * noise <= threshold:
        assert float(final) == scale
    nobody = ransac._final_scale(jnp.asarray(H_TRUE), jnp.asarray(src), jnp.asarray(dst),
                                 jnp.zeros(2000, bool), scale)
    assert float(nobody) == scale


def test_inliers_keep_their_weight_under_noise_near_the_threshold():
    # 2 px of noise at a 3 px threshold: weights with σ_max = threshold average ~0.83 over the
    # inliers (their tail is down-weighted, and the estimate loses accuracy); the final
    # iterations' σ_max of 3σ̂ gives them ~0.97
    for seed in range(3):
        src, dst, is_inlier = _matches(seed, 0.3, 2.0)
        r = pj.ransac_homography(src, dst, KEY)
        assert bool(r.success)
        assert float(np.mean(np.asarray(r.weights)[is_inlier])) > 0.9

def test_keys_of_other_generators_are_accepted():
    src, dst, _ = _matches(7, 0.3, 0.5)
    for impl in ("rbg", "unsafe_rbg"):
        r = pj.ransac_homography(src, dst, jax.random.key(0, impl=impl))
        assert bool(r.success) and _corner_error(r.homography) < 0.5


# ------------------------------------------------------------------------------ batching, jit


def _padded_batch():
    srcs, dsts, valids, counts = [], [], [], (64, 40, 25)
    for seed, count in enumerate(counts):
        s, d, _ = _matches(10 + seed, 0.3, 0.5)
        v = np.arange(N) < count
        srcs.append(np.where(v[:, None], s, 0.0))
        dsts.append(np.where(v[:, None], d, 0.0))
        valids.append(v)
    keys = jax.random.split(KEY, len(counts))
    return np.stack(srcs), np.stack(dsts), keys, np.stack(valids)


def test_vmap_over_padded_batch_equals_loop():
    srcs, dsts, keys, valids = _padded_batch()
    batched = jax.vmap(lambda s, d, k, v: pj.ransac_homography(s, d, k, valid=v))(
        srcs, dsts, keys, valids)
    for i in range(len(srcs)):
        one = pj.ransac_homography(srcs[i], dsts[i], keys[i], valid=valids[i])
        np.testing.assert_allclose(batched.homography[i], one.homography, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(batched.inliers[i], one.inliers)
        assert int(batched.num_valid[i]) == int(valids[i].sum())
        assert not np.any(np.asarray(one.inliers)[~valids[i]])
    assert np.all(batched.success)


def test_many_matches_scored_preemptively_padded_and_batched():
    # more than 256 matches: each batch's samples are first scored on a random subset
    n, counts = 600, (600, 450, 300)
    srcs, dsts, valids, truths = [], [], [], []
    for seed, count in enumerate(counts):
        s, d, is_inlier = _matches(20 + seed, 0.6, 0.5, n=n)
        v = np.arange(n) < count
        # padding far off: a probe drawn among it would score every sample 0 there
        srcs.append(np.where(v[:, None], s, 1e4))
        dsts.append(np.where(v[:, None], d, -1e4))
        valids.append(v)
        truths.append(is_inlier & v)
    keys = jax.random.split(KEY, len(counts))
    batched = jax.jit(jax.vmap(lambda s, d, k, v: pj.ransac_homography(s, d, k, valid=v)))(
        np.stack(srcs), np.stack(dsts), keys, np.stack(valids))
    for i in range(len(counts)):
        one = pj.ransac_homography(srcs[i], dsts[i], keys[i], valid=valids[i])
        assert bool(one.success) and _corner_error(one.homography) < 0.5
        inliers = np.asarray(one.inliers)
        assert not inliers[~valids[i]].any()
        assert inliers[truths[i]].mean() > 0.95 and inliers[~truths[i]].mean() < 0.05
        np.testing.assert_allclose(batched.homography[i], one.homography, rtol=1e-9, atol=1e-12)


def test_a_match_imaged_at_infinity_is_no_inlier_and_has_finite_gradient():
    # H sends the line x = 100 to infinity; the undivided image of (100, 7) is (100, 7)
    h = jnp.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-0.01, 0.0, 1.0]])
    src = jnp.array([[100.0, 7.0], [50.0, 7.0]])
    dst = jnp.array([[100.0, 7.0], [100.0, 14.0]])
    x = ransac._normalised_residuals(h, src, dst, 1.0)
    assert np.isinf(x[0]) and np.isclose(float(x[1]), 0.0)
    def score(s, d):
        return jnp.sum(ransac._magsac(ransac._normalised_residuals(h, s, d, 1.0))[1])

    g = jax.grad(score, argnums=(0, 1))(src, dst)
    assert all(np.all(np.isfinite(gi)) for gi in g)
    assert np.all(np.asarray(g[0][0]) == 0)


def test_jit_does_not_recompile_for_other_valid_counts():
    srcs, dsts, keys, valids = _padded_batch()
    traces = []

    @jax.jit
    def estimate(s, d, k, v):
        traces.append(1)
        return pj.ransac_homography(s, d, k, valid=v).homography

    for i in range(len(srcs)):
        estimate(srcs[i], dsts[i], keys[i], valids[i])
    assert len(traces) == 1


# ------------------------------------------------------------------------------ gradients


@pytest.mark.parametrize("noise", [0.5, 2.0])  # 2 px: the final iterations' σ_max widened
def test_gradient_matches_finite_differences(noise):
    src, dst, _ = _matches(5, 0.25, noise, n=N)
    probe = np.random.default_rng(0).normal(size=(3, 3))

    def f(s, d):
        return jnp.sum(pj.ransac_homography(s, d, KEY).homography * probe)

    check_grads(f, (src, dst), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)
    g = jax.grad(f, argnums=(0, 1))(src, dst)
    assert all(np.all(np.isfinite(x)) for x in g)
    assert np.any(np.asarray(g[1]) != 0)


def test_value_and_derivative_agree_with_many_matches():
    # the value is the search's model; the derivative recomputes it from the chosen sample
    src, dst, _ = _matches(6, 0.4, 0.5, n=300)
    probe = np.random.default_rng(1).normal(size=(3, 3))

    def f(d):
        return jnp.sum(pj.ransac_homography(src, d, KEY).homography * probe)

    value, tangent = jax.jvp(f, (dst,), (np.ones_like(dst),))
    np.testing.assert_allclose(value, f(dst), rtol=1e-12)
    eps = 1e-6
    finite_difference = (f(dst + eps) - f(dst - eps)) / (2 * eps)
    np.testing.assert_allclose(tangent, finite_difference, rtol=1e-5, atol=1e-7)


def test_gradient_is_finite_at_exact_matches():
    src, dst, _ = _matches(2)
    g = jax.grad(lambda d: jnp.sum(pj.ransac_homography(src, d, KEY).homography))(dst)
    assert np.all(np.isfinite(g)) and np.any(g != 0)


# ------------------------------------------------------------------------------ bad input


def _bad_cases():
    src, dst, _ = _matches(6)
    rng = np.random.default_rng(7)
    few = np.arange(N) < 3
    line = np.stack([np.linspace(0, 100, N), np.linspace(5, 50, N)], axis=-1)
    yield "fewer than 4 valid", src, dst, few
    yield "all identical", np.full((N, 2), 5.0), np.full((N, 2), 9.0), None
    yield "all NaN", np.full((N, 2), np.nan), dst, None
    yield "all outliers", src, rng.uniform(0, 160, (N, 2)), None
    yield "all collinear", line, line * 2.0 + 1.0, None


@pytest.mark.parametrize("case", list(_bad_cases()), ids=lambda c: c[0])
def test_bad_input_is_flagged_finite_with_finite_gradients(case):
    _, src, dst, valid = case

    def f(s, d):
        r = pj.ransac_homography(s, d, KEY, valid=valid)
        return jnp.sum(r.homography), r

    (value, r), grads = jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(src, dst)
    assert not bool(r.success)
    np.testing.assert_array_equal(r.homography, np.zeros((3, 3)))
    assert not np.any(r.inliers) and int(r.num_inliers) == 0
    assert np.isfinite(float(value)) and np.isfinite(float(r.score))
    assert all(np.all(np.isfinite(g)) for g in grads)


def test_some_nan_matches_are_dropped():
    src, dst, _ = _matches(8, 0.2, 0.5)
    src[[3, 9]] = np.nan
    dst[17] = np.inf

    def f(d):
        r = pj.ransac_homography(src, d, KEY)
        return jnp.sum(r.homography), r

    (_, r), g = jax.value_and_grad(f, has_aux=True)(dst)
    assert bool(r.success) and int(r.num_valid) == N - 3
    assert not np.any(np.asarray(r.inliers)[[3, 9, 17]])
    assert np.all(np.isfinite(g)) and np.all(np.asarray(g)[[3, 9, 17]] == 0)
    assert _corner_error(r.homography) < 1.0


def test_check_correspondences_covers_the_degenerate_cases():
    src, dst, _ = _matches(6)
    with pytest.raises(ValueError, match="only 3 valid"):
        pj.check_correspondences(src, dst, valid=np.arange(N) < 3)
    with pytest.raises(ValueError, match="collinear"):
        pj.check_correspondences(np.full((N, 2), 5.0), np.full((N, 2), 9.0), valid=np.ones(N, bool))
    with pytest.raises(ValueError, match="NaN"):
        pj.check_correspondences(np.where(np.arange(N)[:, None] == 2, np.nan, src), dst)
    padded = np.where(np.arange(N)[:, None] < 10, src, np.nan)
    pj.check_correspondences(padded, dst, valid=np.arange(N) < 10)  # padding ignored


@pytest.mark.parametrize(
    ("kwargs", "error", "arg", "match"),
    [
        (dict(src=np.zeros((N, 3))), ValueError, "src", "src"),
        (dict(dst=np.zeros((N - 1, 2))), ValueError, "dst", "dst"),
        (dict(src=np.zeros((2, N, 2)), dst=np.zeros((2, N, 2))), ValueError, "src", "vmap"),
        (dict(src=np.zeros((3, 2)), dst=np.zeros((3, 2))), ValueError, "src", "N ≥ 4"),
        (dict(src=np.zeros((N, 2), complex)), TypeError, "src", "src"),
        (dict(valid=np.ones(N)), TypeError, "valid", "valid"),
        (dict(valid=np.ones(N - 1, bool)), ValueError, "valid", "valid"),
        (dict(key=np.zeros(2, np.float32)), TypeError, "key", "key"),
        (dict(key=jax.random.split(KEY, 2)), ValueError, "key", "key"),
        (dict(threshold=-1.0), ValueError, "threshold", "threshold"),
        (dict(confidence=1.0), ValueError, "confidence", "confidence"),
        (dict(batch_size=0), ValueError, "batch_size", "batch_size"),
        (dict(max_hypotheses=2**28 + 1), ValueError, "max_hypotheses", "max_hypotheses"),
        # keys that are no PRNG key at all
        *[(dict(key=key), TypeError, "key", "`key` must be a JAX PRNG key")
          for key in (None, "seed", {}, object(), [[0, 1], [2]], [0, 1], np.zeros(2, np.uint64))],
        # not finite, or out of range
        *[(dict(threshold=value), ValueError, "threshold", "`threshold`")
          for value in (np.inf, -np.inf, np.nan, 0.0, 1e-200, 1e200, "3")],
        *[(dict(confidence=value), ValueError, "confidence", "`confidence`")
          for value in (np.inf, np.nan, 0.0, 1, np.float32(1.0), 1.5, None)],
        # bools are no numbers
        *[(dict(((name, True),)), ValueError, name, f"`{name}`")
          for name in ("threshold", "confidence", "max_hypotheses", "batch_size",
                       "refine_iterations", "min_inliers")],
        # integers: not floats, and in range of the int32 counters
        *[(dict(((name, value),)), ValueError, name, f"`{name}` must be an integer in [1, ")
          for name in ("max_hypotheses", "batch_size", "refine_iterations", "min_inliers")
          for value in (0, -1, 3.0, np.float64(4.0), 2**31, 10**12, 10**30)],
    ],
)
def test_bad_arguments_raise_naming_them(kwargs, error, arg, match):
    args = dict(src=np.zeros((N, 2)), dst=np.zeros((N, 2)), key=KEY) | kwargs
    # under jaxtyping's runtime checking its own TypeCheckError, naming the argument, comes first
    with pytest.raises((error, TypeCheckError)) as info:
        pj.ransac_homography(args.pop("src"), args.pop("dst"), args.pop("key"), **args)
    if isinstance(info.value, TypeCheckError):
        assert f"parameter '{arg}'" in str(info.value) or f"parameter {arg}=" in str(info.value)
    else:
        assert match in str(info.value)


def test_numpy_scalar_options_are_accepted():
    src, dst, _ = _matches(0, 0.3, 0.5)
    want = pj.ransac_homography(src, dst, KEY, confidence=float(np.float32(0.99)))
    got = pj.ransac_homography(
        src, dst, KEY, threshold=np.float32(3.0), confidence=np.float32(0.99),
        max_hypotheses=np.int64(4096), batch_size=np.int32(64), refine_iterations=np.int64(3),
        min_inliers=np.int64(8),
    )
    assert bool(got.success) and np.array_equal(got.homography, want.homography)
    r = pj.ransac_homography(src, dst, KEY, threshold=np.int64(3))
    assert bool(r.success) and np.array_equal(r.homography, pj.ransac_homography(src, dst, KEY)
                                              .homography)


def test_numpy_uint32_key_accepted():
    src, dst, _ = _matches(0, 0.3, 0.5)
    r = pj.ransac_homography(src, dst, np.asarray(jax.random.PRNGKey(0)))
    assert np.array_equal(r.homography, pj.ransac_homography(src, dst, jax.random.PRNGKey(0))
                          .homography)


# ------------------------------------------------------------------------------ references


def test_agrees_with_opencv_and_kornia_on_an_easy_case():
    src, dst, is_inlier = _matches(9, 0.2, 0.3)
    r = pj.ransac_homography(src, dst, KEY)
    h_cv, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
    torch.manual_seed(0)
    h_k, inl_k = kornia.geometry.ransac.RANSAC("homography", inl_th=3.0)(
        torch.from_numpy(src), torch.from_numpy(dst))
    corners = pj.template_corners(SHAPE, jnp.float64)
    ours = np.asarray(r.corners(SHAPE))
    for other in (h_cv, h_k.numpy()):
        theirs = np.asarray(pj.transform_points(np.asarray(other, np.float64), corners))
        assert np.abs(ours - theirs).max() < 0.5
    np.testing.assert_array_equal(np.asarray(r.inliers), mask.ravel().astype(bool))
    assert np.mean(np.asarray(r.inliers) == inl_k.numpy()) > 0.95
    assert _corner_error(r.homography) < 0.3
