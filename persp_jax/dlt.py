"""Homographies from N ≥ 4 point correspondences: the normalised, weighted DLT.

The direct linear transform (Hartley & Zisserman, §4.1 and §4.4.4). Each correspondence
`(u, v) -> (x, y)` gives two equations linear in the nine entries `h` of `H` (row-major):

    [u, v, 1, 0, 0, 0, -x u, -x v, -x] · h = 0
    [0, 0, 0, u, v, 1, -y u, -y v, -y] · h = 0

and `h` is the unit vector minimising the weighted sum of squared residuals, `hᵀ (Aᵀ W A) h`: the
eigenvector of the smallest eigenvalue of the 9×9 normal matrix. Both point sets are first
normalised (Hartley): translated to their weighted centroid and scaled isotropically so that their
weighted mean distance from it is √2. This makes the normal matrix well conditioned for pixel
coordinates and makes the fit independent of the choice of the image origin and unit. It is the
problem `kornia.geometry.homography.find_homography_dlt(..., solver="svd")` solves, with the same
normalisation; OpenCV's `findHomography(method=0)` starts from it (per-axis scaling) and then
refines the reprojection error by Levenberg–Marquardt, so its matrix differs a little on noisy data.

Why the eigenvector of `Aᵀ W A`, through `jnp.linalg.eigh`, and not the 8×8 normal equations with
`h33 = 1`: the fixed gauge solves a different least-squares problem (not invariant under
similarities of the images, biased towards small `h33`), and it breaks down where the true
`H[2, 2]` is 0. An 8×8 solve is cheaper, but `eigh` is cheaper than an SVD (kornia's path), and
its second-smallest eigenvalue is a degeneracy test at no extra cost. Its gradient is a custom
JVP that uses only the gaps between the smallest eigenvalue and the others
(`_smallest_eigenpair`): JAX's own `eigh` rule divides by every eigenvalue gap and gives NaN when
two of the *large* eigenvalues coincide, which symmetric point sets (a square mapped to a square)
do.

Scale and degeneracy follow `synthesis`: `H[2, 2] = 1` where that scale exists (largest entry 1
otherwise); degenerate inputs give the zero matrix, finite, with zero gradient. A set is
degenerate when its homography is not determined: in `src` or in `dst`, all (positively weighted)
points but at most one are collinear — which covers all collinear and fewer than four distinct
points — so no four are in general position; or the DLT system is rank-deficient; or a
coordinate or weight is NaN/Inf, a weight is negative, or all are zero. Numerically, with
`tol = max((64·eps)², 64·eps_compute)` (the square of synthesis's collinearity threshold, floored
above the rounding of float64 eigenvalues): a leave-one-out 2×2 covariance of the normalised points
with eigenvalue ratio below `tol`, or a second-smallest eigenvalue of the normal matrix below `tol`
times its largest. `homography_from_points(..., return_valid=True)` flags them under `jit`;
`check_correspondences` raises outside it, saying why.

Magnitudes: the normalisation takes its moments of the points scaled by a power of two, so that
no sum of squares overflows; float32 values and gradients stay finite for coordinates up to
~1e30 (beyond, the homography's own entries approach float32's largest value).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import ArrayLike, Bool, Float, Real

from ._checks import (
    as_points,
    broadcast_batch,
    check_bool,
    check_concrete,
    check_trailing,
    compute_dtype,
    widened_call,
)
from ._mat3 import Mat3, finish, matmul, power_of_two_unit, unstack

__all__ = ["check_correspondences", "homography_from_points"]

# The second-smallest eigenvalue of the normalised normal matrix, relative to its largest, below
# which the homography is not determined. `(64·eps)²` is the squared analogue of synthesis's
# collinearity threshold (eigenvalues are squared singular values of the weighted design matrix);
# `64·eps_compute` is above the rounding floor of the eigenvalues themselves, below which `eigh`
# cannot tell a zero eigenvalue from a small one.
_DEGENERATE_EPS_FACTOR = 64.0


def _safe_sqrt(x: Array) -> Array:
    """`sqrt(x)` for `x ≥ 0` with a finite (zero) gradient at 0: double where."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


class Similarity(NamedTuple):
    """The map `(x, y) -> scale · (x, y) + (dx, dy)`, each `(...)`."""

    scale: Array
    dx: Array
    dy: Array

    def matrix(self) -> Mat3:
        return ((self.scale, 0, self.dx), (0, self.scale, self.dy), (0, 0, 1))


def _hartley(points: Array, weights: Array, total: Array
             ) -> tuple[Array, Similarity, Similarity]:
    """Centre `points` `(..., N, 2)` on their weighted centroid and scale them to a weighted mean
    distance of √2 from it; also return the similarity `T` that does it and `T⁻¹`.

    Unlike synthesis's conditioning, this scale is smooth and carries gradient: the DLT fit of more
    than four noisy points depends on the normalisation. The moments are taken of the points
    scaled by a power of two (exact) that brings the largest coordinate to `[0.5, 1)`: a sum of
    squares of coordinates beyond ~1e19 would overflow float32 (and its gradient be NaN).
    """
    unit = power_of_two_unit(jax.lax.stop_gradient(jnp.max(jnp.abs(points), axis=(-2, -1))))
    scaled = points * unit[..., None, None]
    centre = jnp.sum(weights[..., None] * scaled, axis=-2) / total[..., None]
    centred = scaled - centre[..., None, :]
    radius = _safe_sqrt(jnp.sum(centred * centred, axis=-1))
    mean_radius = jnp.sum(weights * radius, axis=-1) / total
    # all points at one place: any scale keeps the arithmetic finite (the set is flagged)
    mean_radius = jnp.where(mean_radius > jnp.finfo(points.dtype).tiny, mean_radius, 1.0)
    root2 = math.sqrt(2.0)  # a Python float: an np.float64 would promote under vmap
    s = root2 / mean_radius
    # in the original units: the scale s·2^-e and the centre c·2^e; the inverse scale as a
    # quotient of its own (the derivative of 1/(s·2^-e) would square a tiny number)
    cx, cy = centre[..., 0], centre[..., 1]
    inverse_scale = mean_radius / (root2 * unit)
    forward = Similarity(s * unit, -s * cx, -s * cy)
    inverse = Similarity(inverse_scale, cx / unit, cy / unit)
    return centred * s[..., None, None], forward, inverse


def _normal_matrix(src: Array, dst: Array, weights: Array) -> Array:
    """`Aᵀ W A` `(..., 9, 9)` for the DLT rows above, from weighted moments of `p = (u, v, 1)`.

    With `S_c = Σ w c p pᵀ`, the matrix is `[[S_1, 0, -S_x], [0, S_1, -S_y], [-S_x, -S_y, S_r]]`
    for `c = 1, x, y, x² + y²`: four 3×3 moment sums over the N points instead of a 2N×9 design
    matrix and its product.
    """
    p = jnp.concatenate([src, jnp.ones_like(src[..., :1])], axis=-1)  # (..., N, 3)
    x, y = dst[..., 0], dst[..., 1]
    factors = jnp.stack([weights, weights * x, weights * y, weights * (x * x + y * y)], axis=-1)
    s1, sx, sy, sr = jnp.moveaxis(jnp.einsum("...nk,...ni,...nj->...kij", factors, p, p), -3, 0)
    zero = jnp.zeros_like(s1)
    blocks = [[s1, zero, -sx], [zero, s1, -sy], [-sx, -sy, sr]]
    return jnp.concatenate([jnp.concatenate(row, axis=-1) for row in blocks], axis=-2)


@jax.custom_jvp
def _smallest_eigenpair(m: Array) -> tuple[Array, Array]:
    """The unit eigenvector of the smallest eigenvalue of symmetric `m` `(..., 9, 9)`, and all
    eigenvalues in ascending order `(..., 9)`."""
    eigenvalues, eigenvectors = jnp.linalg.eigh(m)
    return eigenvectors[..., 0], eigenvalues


@_smallest_eigenpair.defjvp
def _smallest_eigenpair_jvp(primals, tangents):
    (m,), (dm,) = primals, tangents
    eigenvalues, eigenvectors = jnp.linalg.eigh(m)
    # first-order perturbation theory: dλ_k = v_kᵀ dM v_k and
    # dv_0 = Σ_{k>0} v_k (v_kᵀ dM v_0) / (λ_0 - λ_k)
    projected = jnp.einsum("...ik,...ij,...jl->...kl", eigenvectors, dm, eigenvectors)
    gap = eigenvalues[..., 1:] - eigenvalues[..., :1]
    # A zero gap (a degenerate set, flagged and zeroed by the caller) gets a zero coefficient rather
    # than an infinite one, so that the caller's zero cotangent does not become 0·inf = NaN.
    usable = gap > jnp.finfo(m.dtype).eps * jnp.abs(eigenvalues[..., -1:])
    inverse_gap = jnp.where(usable, 1.0 / jnp.where(usable, gap, 1.0), 0.0)
    coefficients = -projected[..., 1:, 0] * inverse_gap
    d_vector = jnp.einsum("...ik,...k->...i", eigenvectors[..., 1:], coefficients)
    d_eigenvalues = jnp.diagonal(projected, axis1=-2, axis2=-1)
    return (eigenvectors[..., 0], eigenvalues), (d_vector, d_eigenvalues)


def _no_four_in_general_position(points: Array, weights: Array, tolerance: float) -> Array:
    """Whether all the weighted points `(..., N, 2)` but at most one are (nearly) collinear.

    Then no four of them are in general position and no homography is determined, whatever the
    other image holds (this also covers all points collinear and fewer than four distinct ones).
    For each point k, the covariance of the others, `C_k = S0 S2 - S1 S1ᵀ` (leave-one-out weighted
    moments, times `S0²`), is tested for rank one: `det C_k ≤ tolerance · (tr C_k)²`, i.e. its
    eigenvalue ratio is below `tolerance`. Expects normalised points (centred, unit size).
    """
    w = weights
    x, y = points[..., 0], points[..., 1]
    moments = [w, w * x, w * y, w * x * x, w * x * y, w * y * y]
    s0, sx, sy, sxx, sxy, syy = (jnp.sum(m, axis=-1, keepdims=True) - m for m in moments)
    cxx, cxy, cyy = s0 * sxx - sx * sx, s0 * sxy - sx * sy, s0 * syy - sy * sy
    trace = cxx + cyy
    return jnp.any(cxx * cyy - cxy * cxy <= tolerance * trace * trace, axis=-1)


class _Diagnosis(NamedTuple):
    """Why a correspondence set has no homography (each `(...)` bool)."""

    not_finite: Array
    bad_weights: Array
    src_degenerate: Array
    dst_degenerate: Array
    undetermined: Array

    def any(self) -> Array:
        return functools.reduce(jnp.logical_or, self)


# jitted as a whole: called eagerly, op-by-op dispatch would compile each of its ~100 operations
# separately (seconds on the first call); under an outer jit this is inlined.
@functools.partial(jax.jit, static_argnames="eps")
def _fit(src: Array, dst: Array, weights: Array, eps: float) -> tuple[Array, _Diagnosis]:
    """The DLT homography `(..., 3, 3)` (zero where degenerate) and why it is degenerate."""
    finite = (jnp.all(jnp.isfinite(src), axis=(-2, -1)) & jnp.all(jnp.isfinite(dst), axis=(-2, -1))
              & jnp.all(jnp.isfinite(weights), axis=-1))
    weights_ok = jnp.all(weights >= 0, axis=-1) & (jnp.sum(weights, axis=-1) > 0)
    # Replace what cannot be computed with by harmless values, so that every intermediate stays
    # finite (and so does the gradient); the result for these sets is zeroed below.
    src = jnp.where(jnp.isfinite(src), src, 0.0)
    dst = jnp.where(jnp.isfinite(dst), dst, 0.0)
    weights = jnp.where((finite & weights_ok)[..., None], weights, 1.0)
    # only relative weights matter: scaled exactly by the power of two that brings the largest
    # to [0.5, 1), so that the moments' sums (and their derivatives) neither overflow nor
    # underflow for weights near the dtype's limits
    weights = weights * power_of_two_unit(jax.lax.stop_gradient(jnp.max(weights, axis=-1)))[
        ..., None]
    frame = normalised_frame(src, dst, weights)
    h, undetermined = _solve(frame, weights, eps)
    tolerance = _tolerance(eps, src.dtype)
    diagnosis = _Diagnosis(
        not_finite=~finite,
        bad_weights=finite & ~weights_ok,
        src_degenerate=_no_four_in_general_position(frame.src, weights, tolerance),
        dst_degenerate=_no_four_in_general_position(frame.dst, weights, tolerance),
        # exact-looking data whose homography is still not unique (a safety net for the above)
        undetermined=undetermined,
    )
    return _finished(h, frame, diagnosis.any(), eps), diagnosis


class Frame(NamedTuple):
    """A correspondence set in the DLT's normalised coordinates: `src`, `dst` `(..., N, 2)`
    (Hartley-normalised, see `_hartley`), the similarity `T_src` into them and the inverses
    `T_src⁻¹`, `T_dst⁻¹` back to pixels."""

    src: Array
    dst: Array
    src_forward: Similarity
    src_inverse: Similarity
    dst_inverse: Similarity


def normalised_frame(src: Array, dst: Array, weights: Array) -> Frame:
    """The `Frame` of `src`, `dst` `(..., N, 2)` normalised under `weights` `(..., N)` (a
    positive sum): fixed once, it serves many weighted fits of the same points
    (`fit_in_frame`)."""
    total = jnp.sum(weights, axis=-1)
    src_n, src_forward, src_inverse = _hartley(src, weights, total)
    dst_n, _, dst_inverse = _hartley(dst, weights, total)
    return Frame(src_n, dst_n, src_forward, src_inverse, dst_inverse)


def _tolerance(eps: float, dtype) -> float:
    """The degeneracy tests' threshold (see the module notes) for input epsilon `eps`, computed
    in `dtype`."""
    return max((_DEGENERATE_EPS_FACTOR * eps) ** 2,
               _DEGENERATE_EPS_FACTOR * float(jnp.finfo(dtype).eps))


def _solve(frame: Frame, weights: Array, eps: float) -> tuple[Mat3, Array]:
    """The weighted DLT solution in pixels, `T_dst⁻¹ · h · T_src` (not yet scaled), and whether
    the DLT system is numerically rank-deficient (its second-smallest eigenvalue below the
    tolerance times its largest) `(...)`."""
    vector, eigenvalues = _smallest_eigenpair(_normal_matrix(frame.src, frame.dst, weights))
    h = unstack(vector.reshape(vector.shape[:-1] + (3, 3)))
    h = matmul(frame.dst_inverse.matrix(), matmul(h, frame.src_forward.matrix()))
    tolerance = _tolerance(eps, frame.src.dtype)
    return h, eigenvalues[..., 1] <= tolerance * eigenvalues[..., -1]


def _finished(h: Mat3, frame: Frame, degenerate: Array, eps: float) -> Array:
    """`finish`: scaled to `H[2, 2] = 1` (see `finish`), zero where `degenerate`."""
    # the points' spread and centroid, from T_src⁻¹; entries beyond √max of the input's dtype
    # would overflow the eigenvector's cotangent
    inverse = frame.src_inverse
    return finish(h, degenerate, eps, (inverse.scale, inverse.dx, inverse.dy), bounded=True)


def fit_in_frame(frame: Frame, weights: Array, eps: float) -> tuple[Array, Array]:
    """`homography_from_points(src, dst, weights, return_valid=True)` for the frame's points,
    normalised by the frame's own weights rather than by `weights`: a weighted DLT that skips
    the normalisation and the leave-one-out collinearity tests (the many fits of a robust
    estimator's local optimisation, whose weights come from a model of four points in general
    position). Flags a rank-deficient system and weights that sum to zero. Computed in float64
    where the frame is float32, rounded once; `eps`: the input dtype's machine epsilon."""

    def fit(src, dst, w, *similarities):
        forward, inverse, dst_inverse = (Similarity(*similarities[i:i + 3]) for i in (0, 3, 6))
        local = Frame(src, dst, forward, inverse, dst_inverse)
        h, undetermined = _solve(local, w, eps)
        degenerate = undetermined | ~(jnp.sum(w, axis=-1) > 0)
        return _finished(h, local, degenerate, eps), ~degenerate

    return widened_call(fit, frame.src, frame.dst, weights, *frame.src_forward,
                        *frame.src_inverse, *frame.dst_inverse)


def _prepare(src, dst, weights) -> tuple[Array, Array, Array, np.dtype, float]:
    """Check shapes and dtypes; broadcast to one batch; return the arrays in the compute dtype."""
    s = as_points(src, "src")
    d = as_points(dst, "dst")
    n = s.shape[-2]
    if d.shape[-2] != n:
        raise ValueError(
            f"`src` and `dst` must have the same number of points, got {n} and {d.shape[-2]}"
        )
    if n < 4:
        raise ValueError(f"a homography needs at least 4 correspondences, got N = {n} in `src`")
    batch = broadcast_batch("src", s.shape[:-2], "dst", d.shape[:-2])
    dtypes = [s.dtype, d.dtype]
    if weights is None:
        w = None
    else:
        check_trailing(weights, "weights", (n,), f"(..., {n}) (one weight per correspondence)")
        w = jnp.asarray(weights)
        batch = broadcast_batch("src/dst", batch, "weights", w.shape[:-1])
        dtypes.append(w.dtype)
    dtype, out_dtype = compute_dtype(*dtypes)
    s = jnp.broadcast_to(s.astype(dtype), batch + (n, 2))
    d = jnp.broadcast_to(d.astype(dtype), batch + (n, 2))
    w = jnp.ones(batch + (n,), dtype) if w is None else w.astype(dtype)
    w = jnp.broadcast_to(w, batch + (n,))
    return s, d, w, out_dtype, float(jnp.finfo(dtype).eps)


def homography_from_points(
    src: Real[ArrayLike, "*#batch N 2"] | Sequence,
    dst: Real[ArrayLike, "*#batch N 2"] | Sequence,
    weights: Real[ArrayLike, "*#batch N"] | Sequence | None = None,
    *,
    return_valid: bool | np.bool_ = False,
) -> Float[Array, "*#batch 3 3"] | tuple[Float[Array, "*#batch 3 3"], Bool[Array, "*#batch"]]:
    """The least-squares homography `H` with `transform_points(H, src) ≈ dst`, from N ≥ 4
    correspondences: the normalised DLT (Hartley), weighted.

    Minimises `Σ_i w_i |r_i(h)|²` over unit `h`, where `r_i` are the two DLT (algebraic) residuals
    of correspondence `i` in Hartley-normalised coordinates (see the module notes). For exact
    correspondences in general position this is the exact homography: for N = 4 it is
    `quad_to_quad(src, dst)`. It is not robust to outliers (no RANSAC). Pure and differentiable
    w.r.t. `src`, `dst` and `weights`; `jit`, `vmap` and leading batch dims work.

    **Arguments:**
    - `src`, `dst`: shape `(..., N, 2)`, `(x, y)` points, N ≥ 4; batch dims broadcast.
    - `weights`: optional, shape `(..., N)`, non-negative: weight `w_i` multiplies correspondence
      `i`'s squared residual and its share of the normalisation, so a zero weight drops the
      point exactly and only relative weights matter. Default: all ones.
    - `return_valid`: also return the `(...)` bool flag, True where a homography was found.

    **Returns:** `H`, shape `broadcast(...) + (3, 3)`, the float dtype of the inputs
    (float16/bfloat16 computed in float32; float32 computed in float64 on CPU/GPU and rounded
    once), scaled so `H[2, 2] = 1` (largest entry 1 where `H[2, 2]` is 0). The zero matrix, with
    zero gradient, where the set is degenerate (collinear, fewer than 4 points in general position,
    NaN/Inf, negative or all-zero weights) — and the flag, if asked.
    """
    check_bool(return_valid, "return_valid")
    s, d, w, out_dtype, eps = _prepare(src, dst, weights)
    h, diagnosis = widened_call(lambda s, d, w: _fit(s, d, w, eps), s, d, w)
    h = h.astype(out_dtype)
    return (h, ~diagnosis.any()) if return_valid else h


def check_correspondences(
    src: Real[ArrayLike, "*#batch N 2"] | Sequence,
    dst: Real[ArrayLike, "*#batch N 2"] | Sequence,
    weights: Real[ArrayLike, "*#batch N"] | Sequence | None = None,
    *,
    valid: Bool[ArrayLike, "*#batch N"] | Sequence | None = None,
) -> None:
    """Raise `ValueError` naming the first degenerate correspondence set; do nothing otherwise.

    The eager counterpart of `homography_from_points(..., return_valid=True)` for notebooks and
    scripts (it reads values, so it cannot run under `jit`). Shape and dtype errors are raised as
    by `homography_from_points`. `valid`, optional `(..., N)` bool (as in `ransac_homography`),
    masks padded matches: they are ignored whatever their values, and a set with fewer than 4
    valid matches raises.
    """
    for value, name in ((src, "src"), (dst, "dst"), (weights, "weights"), (valid, "valid")):
        check_concrete(value, name, "check_correspondences",
                       "homography_from_points(..., return_valid=True)")
    if valid is not None:
        s, d = as_points(src, "src"), as_points(dst, "dst")
        n = s.shape[-2]
        if d.shape[-2] != n:
            raise ValueError(
                f"`src` and `dst` must have the same number of points, got {n} and {d.shape[-2]}"
            )
        batch = broadcast_batch("src", s.shape[:-2], "dst", d.shape[:-2])
        if weights is not None:
            w = check_trailing(weights, "weights", (n,), f"(..., {n}) (one weight per "
                               "correspondence)")
            batch = broadcast_batch("src/dst", batch, "weights", w.shape[:-1])
        v = check_trailing(valid, "valid", (n,), "(..., N) bool (one per match)", allow_bool=True)
        broadcast_batch("src/dst/weights", batch, "valid", v.shape[:-1])
        v = np.asarray(v, bool)
        count = v.sum(axis=-1)
        if (count < 4).any():
            raise ValueError(f"a correspondence set has only {int(count.min())} valid matches "
                             "(`valid`), and a homography needs at least 4")
        src = np.where(v[..., None], np.asarray(src), 0)
        dst = np.where(v[..., None], np.asarray(dst), 0)
        weights = np.where(v, 1.0 if weights is None else np.asarray(weights), 0.0)
    s, d, w, _, eps = _prepare(src, dst, weights)
    _, diagnosis = widened_call(lambda s, d, w: _fit(s, d, w, eps), s, d, w)
    diagnosis = _Diagnosis(*(np.asarray(flag) for flag in diagnosis))
    bad = np.asarray(diagnosis.any())
    if not bad.any():
        return
    index = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
    flags = _Diagnosis(*(bool(flag[index]) for flag in diagnosis))
    if flags.not_finite:
        why = "has a NaN or Inf point or weight"
    elif flags.bad_weights:
        why = "has negative weights, or all weights zero"
    elif flags.src_degenerate or flags.dst_degenerate:
        which = " and ".join(n for n, f in (("`src`", flags.src_degenerate),
                                            ("`dst`", flags.dst_degenerate)) if f)
        why = (f"has all its points but at most one (nearly) collinear in {which} (e.g. all "
               "collinear, or fewer than 4 distinct), so no four are in general position")
    else:
        why = "does not determine a unique homography (a numerically rank-deficient DLT system)"
    where = f" at batch index {index}" if index else ""
    raise ValueError(f"the correspondence set{where} {why}, so no homography exists")
