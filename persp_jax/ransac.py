"""Robust homography estimation from feature matches: a jittable, batched, differentiable RANSAC.

`ransac_homography(src, dst, key)` finds the homography `H` (source -> destination pixels) that
most matches agree with, ignoring the outliers that feature matchers produce, and returns it with
its inliers. It is the job of `cv2.findHomography(src, dst, cv2.USAC_MAGSAC)` and kornia's
`RANSAC`, written so that a whole batch of image pairs runs under one `jax.jit` / `jax.vmap`
(padded matches are masked by `valid`) and the final estimate is differentiable.

The elements, in order (after MAGSAC++, Barath et al., CVPR 2020, and LO-RANSAC, Chum et al. 2003):

1. **Minimal samples.** Hypotheses come in batches of `batch_size`; each draws 4 of the valid
   matches uniformly (with replacement; repeats make a degenerate sample, rejected below) and its
   homography is the closed-form 4-point synthesis `quad_to_quad` (G. A. Sitkarev, «Синтез матриц
   преобразования перспективы», Syktyvkar State University, Laboratory of Applied Mathematics and
   Programming; composed as in Heckbert 1989): no linear solve. The draws are the words of
   `key`'s counter-based Threefry-2x32 stream (those `jax.random.uniform(key, shape, float32)`
   makes), each batch computing its own: sample `k` of the search uses words `4k` to `4k + 3`.
2. **Sample rejection.** A sample is rejected when `quad_to_quad` finds it degenerate (three of
   its points collinear in either image, including repeated points: the zero matrix) or when it
   fails the *oriented constraint*: the four triangles of its points must have the same
   orientation (sign of the signed area) in both images. A plane seen from the front by both
   cameras keeps every orientation; a sample that flips one belongs to no physical homography
   (a mirror, or the line at infinity through the sample), so it is never scored.
3. **Score: MAGSAC++.** Instead of counting matches under a hard threshold, each match's
   reprojection error `r = |H·src - dst|` is scored by MAGSAC++'s loss, the loss of a residual
   marginalised over the unknown noise scale `σ ∈ (0, σ_max]`, with `σ_max = threshold` (as in the
   authors' implementation; a match has weight up to `r = 3.64 σ_max`, 3.64 being the 0.99
   quantile of the χ distribution with 4 degrees of freedom, as in MAGSAC++ and OpenCV). In
   `x = r² / (2σ_max²)`, `x_k = 3.64² / 2`, `G(x) = Γ(3/2, x)` (upper incomplete gamma):
   `loss(x) = γ(5/2, x) + x (G(x) - G(x_k))` for `x ≤ x_k`, constant beyond. The score is the
   *soft inlier count* `Σ (1 - loss(x_i) / loss(x_k))` over the valid matches: a perfect match
   counts 1, one beyond `3.64·threshold` counts 0, and between, a match counts by how plausible
   its error is under every noise level at once. No σ to tune; `threshold` is the scale.
   A match whose image lies at or near the line at infinity of a hypothesis counts 0.
   *Preemptive scoring* (after Nistér, ICCV 2003): a batch's samples are first ranked by MSAC's
   truncated quadratic at the same bound, `Σ max(0, 1 - x / x_k)` (a few operations a match,
   where MAGSAC++'s loss takes an `erfc` and an `exp`), and only the best 8 of each batch are
   scored by MAGSAC++. With more than 256 matches the ranking reads only 128 valid matches drawn
   at random once per call: a sample near the truth stands out on 128 matches as clearly as on
   all, and the ranking costs a fraction.
4. **Local optimisation: σ-consensus++.** Iteratively re-weighted least squares: weighted DLTs
   (`homography_from_points`' fit), each weighted by MAGSAC++'s weights `w(x) ∝ G(x) - G(x_k)`
   (1 at `r = 0`, 0 from `r = 3.64·threshold` on) under the previous estimate; a DLT that
   degenerates (a rank-deficient system) keeps the previous estimate. Every DLT of a call works
   in one Hartley normalisation, that of all the valid matches, computed once: the weights come
   from a model of four points in general position, and the normalisation only conditions the
   system, so each fit is the normal matrix, its smallest eigenvector and the change back to
   pixels (a third of the XLA kernels of a fit from scratch). The best hypothesis of a batch,
   when it beats every sample scored before it (as in LO-RANSAC), gets one iteration, and the
   result is scored like the samples and replaces the best model so far when its score is
   higher; the model chosen at the end gets the other `refine_iterations - 1`. One iteration
   ranks the candidates, and a search that finds a new best in most of its batches (a vmapped
   batch of pairs does the work of every branch at every step) pays for one DLT a batch rather
   than `refine_iterations`.
   *The noise scale of the final iterations.* MAGSAC++'s weights fall as a residual nears
   `3.64·σ_max`: with `σ_max = threshold` they under-weight the inliers' own tail where the noise
   is large for the threshold (2 px of noise at 3 px), and the estimate loses accuracy. The
   iterations after the search's first use `σ_max = max(threshold, 3 σ̂)`, `σ̂` the inliers' noise
   per coordinate estimated from the chosen model: the median residual of the valid matches
   within its bound `3.64·threshold`, over the median `√(2 ln 2)` of the residual of 2-D Gaussian
   noise of unit scale. Where the noise is at most a third of the threshold (the threshold rule of
   thumb), nothing changes.
5. **Stopping rule.** After each batch the adaptive RANSAC bound is updated from the best model's
   inlier ratio `ε` (matches with `r < threshold` over valid matches): the search stops once
   `log(1 - confidence) / log(1 - ε⁴)` hypotheses have been drawn, or at `max_hypotheses`
   (a multiple of `batch_size`). It is a `lax.while_loop` over batches, so a vmapped batch of
   pairs runs until its slowest pair stops, each pair keeping the result it had when it stopped.
6. **The final estimate** is the local optimisation of the best sample (all `refine_iterations`),
   a differentiable function of the matches: the choice of the sample is piecewise constant, and
   everything after it (`quad_to_quad` of its four matches, then the σ-consensus++ iterations) is
   smooth but for the weights' kink at `r = 3.64·σ_max`. Its value is the search's, continued;
   its derivative (a custom JVP) is that of recomputing it from the sample, through the soft
   weights of the weighted DLTs (`σ̂` held constant, as the sample is), and finite. A call that
   takes no derivative does not recompute.

Bad input never raises inside `jit`: NaN/Inf matches are treated as invalid (dropped, with zero
gradient); fewer than 4 valid matches, all samples degenerate (identical or collinear matches),
or no model with `min_inliers` inliers (e.g. all outliers) give `success=False` with the zero
matrix and no inliers. `check_correspondences(src, dst, valid=valid)` raises readable errors for
the degenerate cases eagerly. Shapes, dtypes and options are checked at trace time.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import SupportsIndex

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import Array
from jaxtyping import ArrayLike, Bool, Float, Int, Real, Shaped

from ._checks import (
    _describe,
    as_array,
    as_points,
    check_int,
    check_real,
    check_trailing,
    compute_dtype,
)
from ._xla import before_reduction
from .dlt import Frame, fit_in_frame, normalised_frame
from .synthesis import quad_to_quad, transform_points
from .warp import template_corners

__all__ = ["RansacResult", "ransac_homography"]

# √(χ²₄ quantile at 0.99): the residual at which MAGSAC++ gives a match zero weight, in σ_max;
# σ_max is `threshold` itself (threshold / 3.64 gave larger errors at 1 px noise).
_SIGMA_QUANTILE = 3.64
_X_K = _SIGMA_QUANTILE**2 / 2
_SIGMA_MAX_PER_THRESHOLD = 1.0
# The final iterations' σ_max is at least this many times the inliers' estimated noise scale σ̂
# per coordinate (`_final_scale`), which is the median residual over this ratio (the median of the
# residual of 2-D Gaussian noise of unit scale, a Rayleigh variable).
_SIGMA_MAX_PER_NOISE = 3.0
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))
# ... read off the counts of the matches below this many residuals (`_final_scale`)
_MEDIAN_GRID = 48
# Preemptive scoring: each batch's samples are first ranked by the truncated count, on this many
# matches drawn at random (once per call) where there are more than twice as many, and only the
# best `_PREEMPTIVE_KEEP` of them are scored by MAGSAC++ on all the matches.
_PREEMPTIVE_MATCHES = 128
_PREEMPTIVE_KEEP = 8
# σ-consensus++ iterations given to a candidate during the search, which ranks the candidates and
# sets the stopping rule's inlier ratio; the chosen one gets the rest of `refine_iterations`
# after it.
_SEARCH_ITERATIONS = 1
# The most hypotheses a search may draw: their 4 words each, and the probe's after them, stay
# below 2³² (the draws' uint32 counters), and the count in int32.
_MOST_HYPOTHESES = 2**28
# The largest `refine_iterations` and `min_inliers`: the loop counter and the inlier count are
# int32.
_MOST_INT32 = 2**31 - 1
# The range of `threshold`, in pixels: MAGSAC++'s scale `1 / (2 threshold²)` stays a normal,
# finite float32 (and its Python square neither overflows nor underflows).
_THRESHOLD_RANGE = (1e-16, 1e16)


class RansacResult(eqx.Module):
    """What `ransac_homography` returns (a pytree: `jax.vmap` gives every field a batch axis).

    - `homography`: `(3, 3)`, source -> destination pixels, `H[2, 2] = 1`; the zero matrix when
      `success` is False.
    - `inliers`: `(N,)` bool, valid matches with reprojection error `|H·src - dst| < threshold`
      (all False when `success` is False).
    - `num_inliers`: int, their number.
    - `score`: the MAGSAC++ soft inlier count of `homography` (between 0 and `num_valid`).
    - `weights`: `(N,)`, the MAGSAC++ weights (in [0, 1]) of the final weighted DLT.
    - `num_valid`: int, the valid, finite matches the search used.
    - `num_hypotheses`: int, minimal samples drawn before the stopping rule fired.
    - `success`: a non-degenerate, finite model with at least `min_inliers` inliers was found.

    `corners(template_shape)` maps the corners of an `(h, w)` image (`template_corners`) through
    `homography`: the start for
    `refine_corners(template, image, result.corners(template.shape[:2]))`.
    """

    homography: Float[Array, "*batch 3 3"]
    inliers: Bool[Array, "*batch N"]
    num_inliers: Int[Array, "*batch"]
    score: Float[Array, "*batch"]
    weights: Float[Array, "*batch N"]
    num_valid: Int[Array, "*batch"]
    num_hypotheses: Int[Array, "*batch"]
    success: Bool[Array, "*batch"]

    def corners(self, template_shape: tuple[int, int]) -> Float[Array, "*batch 4 2"]:
        """`transform_points(homography, template_corners(template_shape))`: `(..., 4, 2)`."""
        dtype = self.homography.dtype
        return transform_points(self.homography, template_corners(template_shape, dtype))


def _safe_sqrt(x: Array) -> Array:
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)  # double where


@jax.custom_jvp
def _gamma_terms(x: Array) -> tuple[Array, Array]:
    """`G(x) = Γ(3/2, x) = √x e^-x + (√π/2) erfc(√x)` and `x^(3/2) e^-x`, for `x ≥ 0`.

    The custom JVP uses the closed-form derivatives, finite at `x = 0` where `√x`'s is not (an
    exact match, e.g. a sample's own points, has `x = 0`)."""
    root = _safe_sqrt(x)
    decay = jnp.exp(-x)
    return root * decay + (math.sqrt(math.pi) / 2) * jax.lax.erfc(root), x * root * decay


@_gamma_terms.defjvp
def _gamma_terms_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    root = _safe_sqrt(x)
    decay = jnp.exp(-x)
    return _gamma_terms(x), (-root * decay * dx, (1.5 - x) * root * decay * dx)


_G_K = math.sqrt(_X_K) * math.exp(-_X_K) + math.sqrt(math.pi) / 2 * math.erfc(math.sqrt(_X_K))
_GAMMA_5_2 = 3 * math.sqrt(math.pi) / 4
_LOSS_K = _GAMMA_5_2 - 1.5 * _G_K - _X_K**1.5 * math.exp(-_X_K)  # loss(x_k) = γ(5/2, x_k)
_WEIGHT_0 = math.sqrt(math.pi) / 2 - _G_K  # G(0) - G(x_k)


def _magsac(x: Array) -> tuple[Array, Array]:
    """MAGSAC++'s weight `w ∈ [0, 1]` and score contribution `1 - loss/loss(x_k) ∈ [0, 1]` of
    matches with normalised squared residuals `x = r² / (2σ_max²)`."""
    x = jnp.minimum(x, _X_K)  # beyond the bound: zero weight, zero score, zero gradient
    g, power = _gamma_terms(x)
    lower = _GAMMA_5_2 - 1.5 * g - power  # γ(5/2, x)
    loss = lower + x * (g - _G_K)
    # clipped: `G(x_k)` rounds differently in the constant and in the array's dtype
    return jnp.maximum(g - _G_K, 0.0) / _WEIGHT_0, jnp.maximum(1.0 - loss / _LOSS_K, 0.0)


def _normalised_residuals(h: Array, src: Array, dst: Array, scale: float | Array) -> Array:
    """`|H·src - dst|² / (2σ_max²)`, `(..., N)`, for homographies `(..., 3, 3)` and matches
    `(N, 2)`; `inf` for a match whose image is at or near the line at infinity.

    One matrix product `H·[src; 1]` over the matches laid out `(2, N)`: for a batch of
    homographies XLA:CPU runs this several times faster than `transform_points`' per-coordinate
    form.
    """
    q = jnp.einsum("...ij,jn->...in", h[..., :, :2], src.T) + h[..., :, 2:]  # (..., 3, N)
    u, v, w = q[..., 0, :], q[..., 1, :], q[..., 2, :]
    # |1/w| and |(u, v)/w| below max^(1/4): the residual and its derivatives stay finite
    # (also False for NaN)
    big = float(jnp.finfo(q.dtype).max) ** 0.25
    imaged = jnp.abs(w) * big > jnp.maximum(jnp.abs(u) + jnp.abs(v), 1.0)
    reciprocal = 1.0 / jnp.where(imaged, w, 1.0)  # double where: no inf in the gradient
    du, dv = u * reciprocal - dst[:, 0], v * reciprocal - dst[:, 1]
    return jnp.where(imaged, (du * du + dv * dv) * scale, jnp.inf)


# Threefry-2x32's rotations, alternating every 4 rounds (Salmon et al., SC 2011)
_THREEFRY_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry_2x32(key: Array, x0: Array, x1: Array) -> tuple[Array, Array]:
    """Threefry-2x32 with 20 rounds of the counters `x0`, `x1` (uint32, one shape) under the key
    `key` `(2,)` uint32: bit for bit `jax.extend.random.threefry_2x32`.

    Written out because XLA:CPU lowers JAX's own as a rolled loop of five steps (for compile
    time), about 80 small kernels a call; unrolled, it is one fused elementwise loop, and the
    search draws a batch of samples with it at every step."""
    ks = (key[0], key[1], key[0] ^ key[1] ^ jnp.uint32(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _THREEFRY_ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = ((x1 << jnp.uint32(r)) | (x1 >> jnp.uint32(32 - r))) ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
    return x0, x1


def _stream_key(key: Array) -> Array:
    """The Threefry key `(2,)` uint32 of the search's draws: `key`'s own data for a Threefry key
    (JAX's default), else two words drawn from `key`."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return data if data.shape == (2,) else jax.random.bits(key, (2,), jnp.uint32)


def _uniform(key: Array, count: Array) -> Array:
    """Uniform float32 in [0, 1), one for each uint32 counter in `count`: word `count` of the
    counter-based Threefry stream of `key`, as `jax.random.uniform` (with JAX's default
    `jax_threefry_partitionable`) makes its word `count`: the same bits, so the draws equal
    `jax.random.uniform(key, (n,), jnp.float32)[count]`, each one computed where it is needed."""
    b0, b1 = _threefry_2x32(key, jnp.zeros_like(count), count)
    mantissa = (b0 ^ b1) >> jnp.uint32(9) | jnp.uint32(0x3F800000)  # [1, 2) in float32's bits
    return jax.lax.bitcast_convert_type(mantissa, jnp.float32) - 1.0


def _oriented(s: Array, d: Array) -> Array:
    """Whether the four triangles of 4-point samples `(..., 4, 2)` have the same (strict)
    orientation in `s` and `d`."""

    def areas(p):
        q = jnp.roll(p, -1, axis=-2) - p  # p[k+1] - p[k]
        r = jnp.roll(p, -2, axis=-2) - p  # p[k+2] - p[k]
        return q[..., 0] * r[..., 1] - q[..., 1] * r[..., 0]  # triangles (k, k+1, k+2)

    return jnp.all(areas(s) * areas(d) > 0, axis=-1)


def _frame(src: Array, dst: Array, valid: Array) -> Frame:
    """The weighted DLTs' normalised coordinates, those of all the valid matches (`valid` a
    NaN-free mask with at least one True, or the fits are flagged degenerate)."""
    return normalised_frame(src, dst, jnp.where(valid, 1.0, 0.0).astype(src.dtype))


def _refine(h: Array, src: Array, dst: Array, valid: Array, scale: float | Array,
            iterations: int, frame: Frame):
    """σ-consensus++: `iterations` MAGSAC++-weighted DLTs from `h` (`scale = 1 / (2σ_max²)`),
    each in the matches' `frame` (`_frame`); returns the estimate and the weights of the last
    DLT."""
    eps = float(jnp.finfo(src.dtype).eps)

    def step(_, carry):
        h, _ = carry
        w = jnp.where(valid, _magsac(_normalised_residuals(h, src, dst, scale))[0], 0.0)
        new, ok = fit_in_frame(frame, w, eps)
        return jnp.where(ok, new, h), w  # a degenerate fit keeps the previous estimate

    return jax.lax.fori_loop(0, iterations, step, (h, jnp.zeros_like(valid, h.dtype)))


def _final_scale(h: Array, src: Array, dst: Array, valid: Array, scale: float) -> Array:
    """`1 / (2σ_max²)` for the final σ-consensus++ iterations from the chosen model `h`:
    `σ_max = max(threshold, 3σ̂)` (`scale` is the threshold's), `σ̂` the median residual of the
    valid matches within MAGSAC++'s bound over `√(2 ln 2)`; `scale` where no match is within it.

    The median is read off the matches' counts below a grid of residuals (linear between grid
    points) that starts where `σ_max` starts to grow: XLA:CPU's sort of a thousand residuals cost
    more than the rest of the search."""
    x = _normalised_residuals(h, src, dst, scale)
    inside = valid & (x < _X_K)
    half = jnp.sum(inside, dtype=jnp.int32).astype(x.dtype) / 2
    # residuals in units of σ_max, from σ̂ = σ_max / 3 to the bound (which every match inside
    # is below)
    grid = jnp.linspace(_RAYLEIGH_MEDIAN / _SIGMA_MAX_PER_NOISE, _SIGMA_QUANTILE, _MEDIAN_GRID,
                        dtype=x.dtype)
    below = jnp.sum(inside[:, None] & (x[:, None] < grid**2 / 2), axis=0).astype(x.dtype)
    above = jnp.sum(below < half)  # the first grid point with at least half the matches below
    previous = jnp.maximum(above - 1, 0)
    fraction = (half - below[previous]) / jnp.maximum(below[above] - below[previous], 1.0)
    median = grid[0] + (previous + jnp.clip(fraction, 0.0, 1.0)) * (grid[1] - grid[0])
    # σ_max grows by 3σ̂ / σ_max = 3·median / √(2 ln 2) where the median is past the grid's start
    growth = jnp.where((above > 0) & (half > 0),
                       (_SIGMA_MAX_PER_NOISE * median / _RAYLEIGH_MEDIAN) ** 2, 1.0)
    return scale / growth


def _truncated_count(h: Array, src: Array, dst: Array, valid: Array, scale: float) -> Array:
    """MSAC's soft inlier count `Σ max(0, 1 - x / x_k)` of homographies `(..., 3, 3)`: the
    truncated quadratic at MAGSAC++'s bound, a few operations a match where MAGSAC++'s score
    takes an `erfc` and an `exp`; it ranks a batch's samples as MAGSAC++'s does, near enough to
    choose which of them MAGSAC++ scores."""
    x = _normalised_residuals(h, src, dst, scale)
    return jnp.sum(jnp.where(valid, jnp.maximum(1.0 - x / _X_K, 0.0), 0.0), axis=-1)


def _evaluate(h: Array, src: Array, dst: Array, valid: Array, scale: float, threshold: float):
    """Score, inlier mask and inlier count of homographies `(..., 3, 3)`."""
    x = _normalised_residuals(h, src, dst, scale)
    # before_reduction: the score's elementwise work stays one loop (see `_xla`)
    score = jnp.sum(before_reduction(jnp.where(valid, _magsac(x)[1], 0.0)), axis=-1)
    inliers = valid & (x < threshold**2 * scale)
    return score, inliers, jnp.sum(inliers, axis=-1, dtype=jnp.int32)


@functools.partial(jax.custom_jvp, nondiff_argnums=(7, 8))
def _model_of_sample(h, weights, sample, src, dst, valid, final_scale, scale, iterations):
    """`(h, weights)`, the search's σ-consensus++ result for `sample`, passed through: its value.

    Its derivative is that of recomputing it — `_refine(quad_to_quad(src[sample], dst[sample]),
    ...)` for `iterations[0]` iterations at `scale`, then `iterations[1]` at `final_scale` (a
    constant) — w.r.t. `src` and `dst`: the estimate is a smooth function of the matches once the
    sample is chosen. Only a derivative pays for the recomputation; a plain call does not.
    """
    return h, weights


@_model_of_sample.defjvp
def _model_of_sample_jvp(scale, iterations, primals, tangents):
    h, weights, sample, src, dst, valid, final_scale = primals
    d_src, d_dst = tangents[3], tangents[4]
    first, rest = iterations

    def model(s, d):
        frame = _frame(s, d, valid)
        fit = _refine(quad_to_quad(s[sample], d[sample]), s, d, valid, scale, first, frame)
        return _refine(fit[0], s, d, valid, final_scale, rest, frame) if rest else fit

    return (h, weights), jax.jvp(model, (src, dst), (d_src, d_dst))[1]


@functools.partial(
    jax.jit,
    static_argnames=("threshold", "confidence", "max_hypotheses", "batch_size",
                     "refine_iterations", "min_inliers"),
)
def _ransac(src, dst, key, valid, *, threshold, confidence, max_hypotheses, batch_size,
            refine_iterations, min_inliers) -> RansacResult:
    scale = 1.0 / (2.0 * (threshold * _SIGMA_MAX_PER_THRESHOLD) ** 2)
    valid = valid & jnp.all(jnp.isfinite(src), axis=-1) & jnp.all(jnp.isfinite(dst), axis=-1)
    # double where: invalid matches (NaN included) never reach the arithmetic or the gradient
    src = jnp.where(valid[:, None], src, 0.0)
    dst = jnp.where(valid[:, None], dst, 0.0)
    num_valid = jnp.sum(valid).astype(jnp.int32)
    # the valid matches' indices first (the rest 0, never drawn): each scattered to its rank
    # among them, cheaper than a sort
    n = valid.shape[0]
    rank = jnp.where(valid, jnp.cumsum(valid, dtype=jnp.int32) - 1, n)
    order = jnp.zeros(n, jnp.int32).at[rank].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    # the search chooses a sample; it carries no gradient (only the final estimate does)
    s_search, d_search = jax.lax.stop_gradient(src), jax.lax.stop_gradient(dst)
    log_failure = math.log1p(-confidence)

    search_iterations = min(_SEARCH_ITERATIONS, refine_iterations)
    frame = _frame(s_search, d_search, valid)

    def local_optimisation(h):
        h_lo, w_lo = _refine(h, s_search, d_search, valid, scale, search_iterations, frame)
        score, _, count = _evaluate(h_lo, s_search, d_search, valid, scale, threshold)
        return h_lo, w_lo, score, count

    def no_optimisation(h):
        return h, jnp.zeros_like(src[:, 0]), jnp.asarray(-jnp.inf, src.dtype), jnp.int32(0)

    stream = _stream_key(key)

    def draw(first, shape):  # uniformly among the valid matches: words `first`, `first + 1`, ...
        count = jnp.asarray(first, jnp.uint32) + jnp.arange(math.prod(shape), dtype=jnp.uint32)
        u = _uniform(stream, count.reshape(shape)).astype(src.dtype)
        return order[jnp.minimum((u * num_valid).astype(jnp.int32),
                                 jnp.maximum(num_valid - 1, 0))]

    def scores(h, usable):
        return jnp.where(usable, _evaluate(h, s_search, d_search, valid, scale, threshold)[0],
                         -jnp.inf)

    if src.shape[0] > 2 * _PREEMPTIVE_MATCHES:
        # words of their own: the samples use the first 4·max_hypotheses
        probe = draw(4 * max_hypotheses, (_PREEMPTIVE_MATCHES,))
        s_probe, d_probe, valid_probe = s_search[probe], d_search[probe], valid[probe]
    else:
        s_probe, d_probe, valid_probe = s_search, d_search, valid
    keep = min(_PREEMPTIVE_KEEP, batch_size)

    def body(state):
        drawn, needed, best_score, best_sample, best_raw, best_h, best_weights = state
        sample = draw(4 * drawn, (batch_size, 4))
        s4, d4 = s_search[sample], d_search[sample]
        h = quad_to_quad(s4, d4)
        usable = _oriented(s4, d4) & jnp.any(h != 0, axis=(-2, -1))
        probed = _truncated_count(h, s_probe, d_probe, valid_probe, scale)
        kept = jax.lax.top_k(jnp.where(usable, probed, -jnp.inf), keep)[1]
        sample, h = sample[kept], h[kept]
        score = scores(h, usable[kept])
        b = jnp.argmax(score)
        # LO-RANSAC: optimise only a sample that beats the best sample so far
        new_raw = score[b] > best_raw
        h_lo, w_lo, lo_score, lo_count = jax.lax.cond(
            new_raw, local_optimisation, no_optimisation, h[b])
        better = new_raw & (lo_score > best_score)
        best_score = jnp.where(better, lo_score, best_score)
        best_sample = jnp.where(better, sample[b], best_sample)
        best_h = jnp.where(better, h_lo, best_h)
        best_weights = jnp.where(better, w_lo, best_weights)
        # the adaptive bound from the best model's inlier ratio ε: log(1-conf) / log(1-ε⁴)
        ratio = lo_count / jnp.maximum(num_valid, 1)
        p = jnp.clip(ratio.astype(src.dtype) ** 4, jnp.finfo(src.dtype).tiny, 1.0 - 1e-7)
        bound = jnp.ceil(log_failure / jnp.log1p(-p))
        needed = jnp.where(better, jnp.minimum(bound, max_hypotheses).astype(jnp.int32), needed)
        best_raw = jnp.maximum(best_raw, score[b])
        return (drawn + batch_size, needed, best_score, best_sample, best_raw, best_h,
                best_weights)

    def cond(state):
        drawn, needed = state[0], state[1]
        return (num_valid >= 4) & (drawn < needed)

    init = (jnp.int32(0), jnp.int32(max_hypotheses), jnp.asarray(-jnp.inf, src.dtype),
            jnp.zeros(4, jnp.int32), jnp.asarray(-jnp.inf, src.dtype),
            jnp.zeros((3, 3), src.dtype), jnp.zeros_like(src[:, 0]))
    drawn, _, best_score, best_sample, _, best_h, best_weights = jax.lax.while_loop(
        cond, body, init)
    found = best_score > -jnp.inf

    # the chosen model's local optimisation goes on to `refine_iterations` (the search ranked
    # the candidates after the first), at a σ_max no smaller than 3 times its inliers' noise
    rest = refine_iterations - search_iterations
    final_scale = jnp.asarray(scale, src.dtype)  # unused without iterations after the search's
    if rest:
        final_scale = _final_scale(best_h, s_search, d_search, valid, scale)
        best_h, best_weights = _refine(best_h, s_search, d_search, valid, final_scale, rest,
                                       frame)
    # the final, differentiable estimate: the search's model of the chosen sample, whose
    # derivative is that of the same σ-consensus++ recomputed from the sample
    h, weights = _model_of_sample(best_h, best_weights, best_sample, src, dst, valid,
                                  final_scale, scale, (search_iterations, rest))
    score, inliers, count = _evaluate(h, src, dst, valid, scale, threshold)
    success = (found & (count >= min_inliers) & jnp.all(jnp.isfinite(h))
               & jnp.any(h != 0))
    return RansacResult(
        homography=jnp.where(success, h, 0.0),
        inliers=inliers & success,
        num_inliers=jnp.where(success, count, 0).astype(jnp.int32),
        score=jnp.where(found, score, 0.0),
        weights=jnp.where(success, weights, 0.0),
        num_valid=num_valid,
        num_hypotheses=drawn,
        success=success,
    )


_KEY_EXPECTED = "a JAX PRNG key (`jax.random.key(seed)` or `jax.random.PRNGKey(seed)`)"


def _check_key(key) -> Array:
    if isinstance(key, jax.Array):
        k = key
    else:
        try:  # refuses None, strings, dicts, objects and ragged sequences
            k = as_array(key, "key")
        except TypeError:
            raise TypeError(f"`key` must be {_KEY_EXPECTED}, got {_describe(key)}") from None
    if jnp.issubdtype(k.dtype, jax.dtypes.prng_key):
        if k.shape != ():
            raise ValueError(f"`key` must be a single PRNG key (shape ()), got shape {k.shape}")
        return k
    if k.dtype != jnp.uint32 or k.shape != (2,):
        raise TypeError(f"`key` must be {_KEY_EXPECTED}, got dtype {k.dtype} and shape {k.shape}")
    return jnp.asarray(k)


def _check_count(value, name: str, most: int) -> int:
    """`value` as a Python int in `[1, most]` (not a bool), or a `ValueError` naming `name`."""
    try:
        count = check_int(value, name, 1)
    except ValueError:
        count = None
    if count is None or count > most:
        raise ValueError(f"`{name}` must be an integer in [1, {most}], got {_describe(value)}")
    return count


def ransac_homography(
    src: Float[ArrayLike, "N 2"] | Sequence,
    dst: Float[ArrayLike, "N 2"] | Sequence,
    key: Shaped[ArrayLike, "*k"] | Sequence,
    *,
    valid: Bool[ArrayLike, " N"] | Sequence | None = None,
    threshold: float | Real[ArrayLike, ""] = 3.0,
    confidence: float | Real[ArrayLike, ""] = 0.999,
    max_hypotheses: SupportsIndex = 4096,
    batch_size: SupportsIndex = 64,
    refine_iterations: SupportsIndex = 3,
    min_inliers: SupportsIndex = 8,
) -> RansacResult:
    """The homography that most matches `src[i] -> dst[i]` agree with, robust to outliers.

    MAGSAC++-scored RANSAC over closed-form 4-point hypotheses, with oriented-constraint sample
    rejection, preemptive scoring of many matches, σ-consensus++ local optimisation by weighted
    DLT and the adaptive stopping rule (the module notes give every element). One pair of
    images; `jax.vmap` over `(src, dst, key, valid)` for batches, with pairs of different match
    counts padded to one `N` and masked by `valid`, so one compiled program serves them all.
    The final estimate is differentiable w.r.t. `src` and `dst` (the choice of the minimal
    sample is piecewise constant; the weighted DLTs after it are smooth), with finite
    gradients, zero at invalid matches.

    To refine photometrically: `refine_corners(template, image, result.corners(template.shape[:2]))`
    with `src` in template pixels and `dst` in image pixels (`result.corners(shape)` is
    `transform_points(result.homography, template_corners(shape))`).

    **Arguments:**
    - `src`, `dst`: `(N, 2)` matched `(x, y)` points in pixels (source image, destination image),
      N ≥ 4 (pad smaller sets and mask them). float32 is kept, float64 is used where given.
    - `key`: a JAX PRNG key; the result is a deterministic function of it.
    - `valid`: optional `(N,)` bool, False for padding; NaN/Inf matches count as invalid too.
    - `threshold`: reprojection error in pixels (in `dst`) below which a match is an inlier
      (`inliers`, `num_inliers`, the stopping rule), and MAGSAC++'s `σ_max` (weights and score
      reach 0 at `3.64·threshold`), from 1e-16 to 1e16. The default is OpenCV's. The final
      σ-consensus++ iterations widen `σ_max` to 3 times the inliers' measured noise where that
      is larger (noise above a third of the threshold), so that the inliers' own tail keeps its
      weight.
    - `confidence`: the probability, for the stopping rule, of having drawn an all-inlier sample.
    - `max_hypotheses`: the most minimal samples drawn (rounded up to a multiple of `batch_size`;
      at most 2²⁸).
    - `batch_size`: samples drawn and scored at once (one loop step).
    - `refine_iterations`: weighted DLTs in the final estimate's σ-consensus++ (the search gives
      each candidate the first; the chosen one gets the rest).
    - `min_inliers`: the fewest inliers for `success` (default 8, twice the minimal sample, so that
      a model supported only by its own sample and chance matches is not a success).

    **Returns:** a `RansacResult`. `success=False` (zero homography, no inliers) when there are
    fewer than 4 valid matches, every sample is degenerate or mirrored, or the best model has
    fewer than `min_inliers` inliers; never an exception inside `jit`.
    """
    s, d = as_points(src, "src"), as_points(dst, "dst")
    if s.ndim != 2 or d.ndim != 2:
        raise ValueError(
            f"`src` and `dst` must have shape (N, 2) (use jax.vmap for batches), got shapes "
            f"{s.shape} and {d.shape}"
        )
    n = s.shape[0]
    if d.shape[0] != n:
        raise ValueError(f"`src` and `dst` must have the same N, got {n} and {d.shape[0]}")
    if n < 4:
        raise ValueError(f"`src` needs N ≥ 4 matches (pad and mask with `valid`), got N = {n}")
    if valid is None:
        v = jnp.ones(n, bool)
    else:
        check_trailing(valid, "valid", (n,), f"({n},) (one flag per match)", allow_bool=True)
        v = jnp.asarray(valid)
        if v.ndim != 1 or v.dtype != jnp.bool_:
            raise (TypeError if v.dtype != jnp.bool_ else ValueError)(
                f"`valid` must be a bool array of shape ({n},), got {v.dtype} of shape {v.shape}"
            )
    k = _check_key(key)
    threshold = check_real(threshold, "threshold", low=_THRESHOLD_RANGE[0],
                           high=_THRESHOLD_RANGE[1])
    try:
        number = check_real(confidence, "confidence", low=0, high=1, low_open=True)
    except ValueError:
        number = None
    if number is None or number == 1:
        raise ValueError(f"`confidence` must be a finite real number in (0, 1), got "
                         f"{_describe(confidence)}")
    confidence = number
    max_hypotheses = _check_count(max_hypotheses, "max_hypotheses", _MOST_HYPOTHESES)
    batch_size = _check_count(batch_size, "batch_size", _MOST_HYPOTHESES)
    refine_iterations = _check_count(refine_iterations, "refine_iterations", _MOST_INT32)
    min_inliers = _check_count(min_inliers, "min_inliers", _MOST_INT32)
    steps = -(-max_hypotheses // batch_size)
    if steps * batch_size > _MOST_HYPOTHESES:
        raise ValueError(f"`max_hypotheses` (rounded up to a multiple of `batch_size`) must be at "
                         f"most {_MOST_HYPOTHESES}, got {steps * batch_size}")
    dtype, out_dtype = compute_dtype(s.dtype, d.dtype)
    result = _ransac(
        s.astype(dtype), d.astype(dtype), k, v, threshold=threshold, confidence=confidence,
        max_hypotheses=steps * batch_size, batch_size=batch_size,
        refine_iterations=refine_iterations, min_inliers=min_inliers,
    )
    if out_dtype != dtype:
        result = eqx.tree_at(lambda r: (r.homography, r.score, r.weights), result,
                             (result.homography.astype(out_dtype), result.score.astype(out_dtype),
                              result.weights.astype(out_dtype)))
    return result
