"""Closed-form synthesis of perspective transforms from four corner points.

This is the method of G. A. Sitkarev, «Синтез матриц преобразования перспективы» (Synthesis of
perspective transformation matrices), Syktyvkar State University, Laboratory of Applied
Mathematics and Programming, with its misprints corrected, in the column-vector convention of
OpenCV and kornia: `[x', y', w']ᵀ = H [u, v, 1]ᵀ`, `x = x'/w'`, `y = y'/w'`. The paper's row-vector
matrix is `T = Hᵀ`, so its coefficient `a_ij` is `H[j-1, i-1]` (see `paper_matrix`).

Corners are ordered as the images of the unit square `(0,0), (1,0), (1,1), (0,1)`: top-left,
top-right, bottom-right, bottom-left.

Numerics. Every quad is taken relative to its first corner, where the closed forms need only
corner differences and triangle areas (about a hundred multiply-adds for `quad_to_quad`). float32
input is computed in float64 (on backends that have it) and rounded once, so the float32 matrix is
the float32 rounding of the exact one even for small quads far from the origin; the extra width
costs almost nothing in this memory-bound computation. Returned matrices are scaled so that
`H[2, 2] = 1`; where the exact `H[2, 2]` is zero (within the rounding error it can carry: the
homogeneous weight of the source's origin), they are scaled so that their largest entry is 1
instead, and stay finite. Derivatives of quotients are formed from the quotient, never from the
divisor's square, so gradients stay finite for any coordinate scale the values allow.

Degenerate quads (three corners collinear within `64·eps` of the quad's squared size, repeated
corners, NaN or Inf, or a size beyond 1e±30 px) have no homography: for them every function here
returns the zero matrix, which is finite, cannot be mistaken for a transform, and has zero
gradient. `is_degenerate` tells
which inputs those are (and gives the exact criterion); `check_quad` raises a readable error for
them outside `jit`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal, SupportsIndex, get_args

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import ArrayLike, Bool, Float, Real

from ._checks import (
    as_matrix3,
    as_points,
    broadcast_batch,
    check_bool,
    check_choice,
    check_concrete,
    check_dtype,
    check_out_shape,
    compute_dtype,
    widened_call,
)
from ._mat3 import (
    ZERO_EPS_FACTOR,
    Entry,
    Mat3,
    add_all,
    adj,
    divide,
    finish,
    matmul,
    mul,
    power_of_two_unit,
    stack,
    unstack,
)

__all__ = [
    "adjugate",
    "check_quad",
    "get_perspective_transform",
    "is_convex",
    "is_degenerate",
    "paper_coefficients",
    "paper_matrix",
    "quad_to_quad",
    "quad_to_square",
    "square_to_quad",
    "template_corners",
    "transform_points",
]

# quad_to_quad's `method`
Method = Literal["closed_form", "linear_solve"]
METHODS: tuple[str, ...] = get_args(Method)

# Corners 1, 2, 3 of the unit square, relative to corner 0: they stand in for a degenerate quad, so
# that the arithmetic downstream (and its gradient) stays finite.
_SAFE_POINTS = ((1.0, 0.0), (1.0, 1.0), (0.0, 1.0))

# Quads whose size (largest corner difference) is outside [2^-100, 2^100] px, about 1e±30, are
# degenerate: beyond it the closed form's degree-10 products leave float64's range unscaled.
_SIZE_EXPONENT = 100


def adjugate(matrix: Real[ArrayLike, "*batch 3 3"] | Sequence) -> Float[Array, "*batch 3 3"]:
    """The adjugate (transposed cofactor matrix) of 3×3 matrices.

    `adj(M) @ M = det(M) · I`, so for a homography `adj(H)` is its inverse up to scale (paper eq.
    (2)) and exists even when `det(H) = 0`. Explicit cofactors: much faster than a batched
    `jnp.linalg.inv`, and smooth everywhere.

    **Arguments:** `matrix`, shape `(..., 3, 3)`, any float dtype (float16/bfloat16 are computed in
    float32; integers are promoted).

    **Returns:** shape `(..., 3, 3)`, the input's float dtype.
    """
    m = as_matrix3(matrix, "matrix")
    dtype, out_dtype = compute_dtype(m.dtype)
    return stack(adj(unstack(m.astype(dtype)))).astype(out_dtype)


# ---------------------------------------------------------------------------------------------
# Conditioning and degeneracy
# ---------------------------------------------------------------------------------------------


Quad = tuple[tuple[Entry, Entry], ...]  # four corners, each (x, y) of shape (...)


def _cross(p, q) -> Array:
    return p[0] * q[1] - p[1] * q[0]


def _doubled_areas(p1, p2, p3) -> tuple[Array, Array, Array, Array]:
    """Signed doubled areas `A_ijk = (p_j - p_i) × (p_k - p_i)` of the triangles (0,1,2), (2,3,0),
    (3,0,1) and (1,2,3) of a quad whose corner 0 is the origin: three cross products give all
    four."""
    a012, a230, a301 = _cross(p1, p2), _cross(p2, p3), _cross(p1, p3)
    return a012, a230, a301, a012 + a230 - a301


class _Conditioned:
    """A quad moved so that corner 0 is the origin (and in float32 scaled by a power of two to
    about unit size), plus whether it is degenerate.

    `points = (quad - centre) / scale`, corner by corner, with `centre` = corner 0: corner 0 then
    becomes the structural zero `(0, 0)`, which drops a quarter of the closed form's arithmetic.
    The differences are exact in the float64 that float32 input is computed in, and scaling by a
    power of two is exact, so the conditioning itself loses nothing. The scale keeps the
    degeneracy test's squares and the degree-10 products of `quad_to_quad` in range: in float32
    compute (backends without float64, and the float32 derivative pass of float32 input) it comes
    from the largest coordinate difference, before any square is formed; float64 holds the
    products unscaled for sizes of `2^±100` (1e±30) px, so there the scale is the static 1 (two
    fewer passes over the batch on the CPU). Quads beyond that window of sizes are degenerate in
    both, so that the two agree. Degenerate quads are replaced by the unit square (`centre` 0) so
    that the arithmetic downstream, and its gradient, stays finite (the caller zeroes their
    result).
    """

    def __init__(self, quad: Array, eps: float):
        x0, y0 = quad[..., 0, 0], quad[..., 0, 1]
        # one (..., 3, 2) subtraction rather than six: XLA materialises it once instead of
        # making a separate pass over the batch for every coordinate
        relative = quad[..., 1:, :] - quad[..., :1, :]
        corners = [(relative[..., k, 0], relative[..., k, 1]) for k in range(3)]
        if quad.dtype == jnp.float64:
            scale = inv_scale = 1.0
            size2 = add_all(x * x + y * y for x, y in corners)
            in_window = (size2 >= 2.0 ** (-2 * _SIZE_EXPONENT)) & (
                size2 <= 2.0 ** (2 * _SIZE_EXPONENT))
        else:
            # elementwise maxima, not a reduction: XLA fuses them with the rest
            size = functools.reduce(jnp.maximum, [jnp.abs(c) for xy in corners for c in xy])
            # The homography does not depend on the conditioning, so it carries no gradient; a
            # size outside the window (or non-finite) takes the scale 1 and is degenerate.
            in_window = (size >= 2.0 ** -_SIZE_EXPONENT) & (size <= 2.0 ** _SIZE_EXPONENT)
            scale = _power_of_two_below(jax.lax.stop_gradient(jnp.where(in_window, size, 1.0)))
            inv_scale = 1.0 / scale  # exact: scaling by a power of two and back loses nothing
            corners = [(x * inv_scale, y * inv_scale) for x, y in corners]
            size2 = add_all(x * x + y * y for x, y in corners)
        # NaN and Inf make every comparison False, so `ok` needs no separate isfinite pass.
        threshold = ZERO_EPS_FACTOR * eps * size2
        self.areas = _doubled_areas(*corners)
        ok = functools.reduce(jnp.logical_and,
                              [jnp.abs(a) > threshold for a in self.areas] + [in_window])
        # double where: the arithmetic downstream only ever sees a valid quad
        self.points: Quad = ((0, 0),) + tuple(
            (jnp.where(ok, x, sx), jnp.where(ok, y, sy))
            for (x, y), (sx, sy) in zip(corners, _SAFE_POINTS, strict=True)
        )
        self.centre = (jnp.where(ok, x0, 0.0), jnp.where(ok, y0, 0.0))
        self.size = jax.lax.stop_gradient(jnp.where(ok, jnp.sqrt(size2) * scale, 1.0))
        self.scale = scale
        self.inv_scale = inv_scale
        self.degenerate = ~ok

    def source(self) -> tuple[Array, Array, Array]:
        """The quad as `finish` takes it: `(size, x0, y0)`, its size (the root of the corner
        differences' squared lengths) and corner 0, in pixels."""
        return self.size, self.centre[0], self.centre[1]


def _power_of_two_below(x: Array) -> Array:
    """The largest power of two `<= x`, for positive normal `x`: the exponent bits of `x` alone."""
    bits = {jnp.dtype(jnp.float32): jnp.uint32, jnp.dtype(jnp.float64): jnp.uint64}[x.dtype]
    exponent_mask = {jnp.uint32: 0x7F800000, jnp.uint64: 0x7FF0000000000000}[bits]
    as_int = jax.lax.bitcast_convert_type(x, bits)
    return jax.lax.bitcast_convert_type(as_int & bits(exponent_mask), x.dtype)


def _prepare_quad(quad: ArrayLike | Sequence, name: str) -> tuple[Array, np.dtype]:
    q = as_points(quad, name, 4)
    dtype, out_dtype = compute_dtype(q.dtype)
    return q.astype(dtype), out_dtype


def is_degenerate(quad: Real[ArrayLike, "*batch 4 2"] | Sequence) -> Bool[Array, "*batch"]:
    """Whether a quad has no homography: three corners (numerically) collinear, or NaN/Inf.

    With `p_k` the corners relative to corner 0, a quad is degenerate when one of the four
    triangles formed by three of its corners has doubled area at most
    `64·eps·(|p_1|² + |p_2|² + |p_3|²)`, `eps` the machine epsilon of the input's float dtype
    (float32: 64·eps ≈ 7.6e-6), or any coordinate is NaN or Inf. Repeated corners are a special
    case of collinear ones. Quads of a size (largest coordinate difference between corner 0 and
    another) outside about `2^±100` px (1e±30) are degenerate too: the closed form's products
    leave the floating-point range there. Works under `jit` and `vmap`.

    **Arguments:** `quad`, shape `(..., 4, 2)`.

    **Returns:** a bool array of shape `(...)`.
    """
    q, _ = _prepare_quad(quad, "quad")
    eps = float(jnp.finfo(q.dtype).eps)
    return widened_call(lambda q: _Conditioned(q, eps).degenerate, q)


def is_convex(quad: Real[ArrayLike, "*batch 4 2"] | Sequence) -> Bool[Array, "*batch"]:
    """Whether a non-degenerate quad is convex (all four corner turns have the same sign).

    Non-convex and self-intersecting ("bow-tie") quads still define a homography, and every
    function here returns it, as OpenCV and kornia do; but the map sends part of the unit square
    through the line at infinity, which is rarely what a user meant.

    **Arguments:** `quad`, shape `(..., 4, 2)`. **Returns:** bool, shape `(...)`; False for
    degenerate quads.
    """
    q, _ = _prepare_quad(quad, "quad")
    eps = float(jnp.finfo(q.dtype).eps)

    def convex(q):
        cond = _Conditioned(q, eps)
        positive = functools.reduce(jnp.logical_and, [a > 0 for a in cond.areas])
        negative = functools.reduce(jnp.logical_and, [a < 0 for a in cond.areas])
        return (positive | negative) & ~cond.degenerate

    return widened_call(convex, q)


def check_quad(quad: Real[ArrayLike, "*batch 4 2"] | Sequence, name: str = "quad") -> None:
    """Raise `ValueError` naming the first degenerate quad in `quad`; do nothing otherwise.

    An eager helper for notebooks and scripts (it reads values, so it cannot run under `jit`; use
    `is_degenerate` there).
    """
    check_concrete(quad, name, "check_quad", "is_degenerate")
    q = np.asarray(as_points(quad, name, 4))
    bad = np.asarray(is_degenerate(q))
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
        corners = q[index] if index else q
        why = ("has a NaN or Inf corner" if not np.all(np.isfinite(corners))
               else "has three (nearly) collinear or repeated corners")
        where = f" at batch index {index}" if index else ""
        raise ValueError(
            f"`{name}`{where} {why}, so no homography exists: {np.round(corners, 4).tolist()}"
        )


# ---------------------------------------------------------------------------------------------
# The closed form (paper §4.1)
# ---------------------------------------------------------------------------------------------


def _unit_square_to_quad(q: Quad) -> Mat3:
    """Paper §4.1 for a non-degenerate quad, multiplied through by the denominator `den`.

    The paper's `a_ij` are these entries divided by `den = b4 c5 - b5 c4`; a homography does not
    change when scaled, and leaving the division to the one normalisation at the very end keeps
    the whole synthesis division-free. With a conditioned quad, corner 0 is the structural zero
    and the third column is `(0, 0, den)`.
    """
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = q
    b1, b2, b3, b4, b5 = x1 - x0, x2 - x0, x3 - x0, x1 - x2, x3 - x2
    c1, c2, c3, c4, c5 = y1 - y0, y2 - y0, y3 - y0, y1 - y2, y3 - y2
    d1 = b2 - b1 - b3
    d2 = c2 - c1 - c3
    den = b4 * c5 - b5 * c4  # non-zero: corners 1, 2, 3 are not collinear in a conditioned quad
    a13 = c5 * d1 - b5 * d2
    a23 = b4 * d2 - c4 * d1
    a11 = b1 * den + a13 * x1
    a12 = c1 * den + a13 * y1
    a21 = b3 * den + a23 * x3
    a22 = c3 * den + a23 * y3
    return (a11, a21, mul(x0, den)), (a12, a22, mul(y0, den)), (a13, a23, den)


def _denormalise(m: Mat3, src, dst) -> Mat3:
    """`N_dst⁻¹ · m · N_src` for the conditioning maps `N(p) = (p - centre) / scale`.

    `src` and `dst` are anything with `centre`, `scale` and `inv_scale` (a `_Conditioned`), or
    None for the identity.
    """
    if dst is not None:
        s, (cx, cy) = dst.scale, dst.centre
        m = (
            tuple(add_all((mul(s, a), mul(cx, w))) for a, w in zip(m[0], m[2], strict=True)),
            tuple(add_all((mul(s, a), mul(cy, w))) for a, w in zip(m[1], m[2], strict=True)),
            m[2],
        )
    if src is not None:
        inv, (cx, cy) = src.inv_scale, src.centre
        m = tuple(
            (mul(r0, inv), mul(r1, inv), add_all((r2, -mul(mul(r0, inv), cx),
                                                    -mul(mul(r1, inv), cy))))
            for r0, r1, r2 in m
        )
    return m  # type: ignore[return-value]


def square_to_quad(quad: Real[ArrayLike, "*batch 4 2"] | Sequence) -> Float[Array, "*batch 3 3"]:
    """The homography taking the unit square `(0,0),(1,0),(1,1),(0,1)` to `quad` (paper §4.1).

    Closed form, no linear solve. A parallelogram gives `H[2, 0] = H[2, 1] = 0` (an affine map)
    through the same formula.

    **Arguments:** `quad`, shape `(..., 4, 2)`: the images of the square's corners, as `(x, y)`.
    float32/float64 are kept; float16/bfloat16 are computed in float32 and returned as given;
    integers are promoted to the default float dtype.

    **Returns:** `H`, shape `(..., 3, 3)`, with `H[2, 2] = 1`. The zero matrix where `quad` is
    degenerate (`is_degenerate`).
    """
    q, out_dtype = _prepare_quad(quad, "quad")
    eps = float(jnp.finfo(q.dtype).eps)

    def synthesise(q):
        cond = _Conditioned(q, eps)
        h = _denormalise(_unit_square_to_quad(cond.points), None, cond)
        return finish(h, cond.degenerate, eps)

    return widened_call(synthesise, q).astype(out_dtype)


def quad_to_square(quad: Real[ArrayLike, "*batch 4 2"] | Sequence) -> Float[Array, "*batch 3 3"]:
    """The homography taking `quad` to the unit square (paper §4.2): the adjugate of
    `square_to_quad(quad)`.

    **Arguments:** `quad`, shape `(..., 4, 2)`, as in `square_to_quad`.

    **Returns:** `H`, shape `(..., 3, 3)`, scaled so `H[2, 2] = 1` (largest entry 1 where that entry
    is zero). The zero matrix where `quad` is degenerate.
    """
    q, out_dtype = _prepare_quad(quad, "quad")
    eps = float(jnp.finfo(q.dtype).eps)

    def synthesise(q):
        cond = _Conditioned(q, eps)
        m = adj(_unit_square_to_quad(cond.points))
        return finish(_denormalise(m, cond, None), cond.degenerate, eps, cond.source())

    return widened_call(synthesise, q).astype(out_dtype)


def _linear_solve_normalised(src: Quad, dst: Quad) -> Mat3:
    """Paper §3, system (13): the 8×8 solve for `a = [a11, a21, a31, a12, a22, a32, a13, a23]`."""
    like = src[1][0]
    rows_x, rows_y, rhs_x, rhs_y = [], [], [], []
    for (u, v), (x, y) in zip(src, dst, strict=True):
        u, v, x, y = (jnp.broadcast_to(jnp.asarray(c, like.dtype), like.shape)
                      for c in (u, v, x, y))
        zero, one = jnp.zeros_like(u), jnp.ones_like(u)
        rows_x.append(jnp.stack([u, v, one, zero, zero, zero, -u * x, -v * x], axis=-1))
        rows_y.append(jnp.stack([zero, zero, zero, u, v, one, -u * y, -v * y], axis=-1))
        rhs_x.append(x)
        rhs_y.append(y)
    system = jnp.stack(rows_x + rows_y, axis=-2)
    rhs = jnp.stack(rhs_x + rhs_y, axis=-1)
    a = jnp.linalg.solve(system, rhs[..., None])[..., 0]
    a = [a[..., k] for k in range(8)]
    return (a[0], a[1], a[2]), (a[3], a[4], a[5]), (a[6], a[7], jnp.ones_like(a[0]))


def quad_to_quad(
    src: Real[ArrayLike, "*#batch 4 2"] | Sequence,
    dst: Real[ArrayLike, "*#batch 4 2"] | Sequence,
    method: Method = "closed_form",
) -> Float[Array, "*#batch 3 3"]:
    """The homography `H` with `transform_points(H, src) = dst`: corner `k` of `src` to corner `k`
    of `dst`.

    `method="closed_form"` (default) composes the paper's §4.1 closed form without any linear
    solve: `H ∝ square_to_quad(dst) @ adjugate(square_to_quad(src))` (Heckbert 1989).
    `method="linear_solve"` solves the paper's §3 8×8 system (13) with `jnp.linalg.solve`: the
    reference path, slower. Both condition the corners first (corner 0 to the origin, power-of-two
    scale).

    **Arguments:**
    - `src`, `dst`: shape `(..., 4, 2)`, `(x, y)` points; their batch dims broadcast.
    - `method`: `"closed_form"` or `"linear_solve"`.

    **Returns:** `H`, shape `broadcast(...) + (3, 3)`, mapping source to destination (the matrix of
    `cv2.getPerspectiveTransform(src, dst)`), scaled so `H[2, 2] = 1` — or so that its largest
    entry is 1 where the exact `H[2, 2]` is zero, e.g. when the line at infinity of `dst` passes
    through the origin of `src`. The zero matrix where `src` or `dst` is degenerate
    (`is_degenerate`).
    """
    check_choice(method, "method", METHODS)
    s, d = as_points(src, "src", 4), as_points(dst, "dst", 4)
    batch = broadcast_batch("src", s.shape[:-2], "dst", d.shape[:-2])
    # promoted jointly, as jnp would: int32 with float32 is float32
    dtype, out_dtype = compute_dtype(s.dtype, d.dtype)
    s = jnp.broadcast_to(s.astype(dtype), batch + (4, 2))
    d = jnp.broadcast_to(d.astype(dtype), batch + (4, 2))
    eps = float(jnp.finfo(dtype).eps)

    def synthesise(s, d):
        cs, cd = _Conditioned(s, eps), _Conditioned(d, eps)
        if method == "closed_form":
            m = matmul(_unit_square_to_quad(cd.points), adj(_unit_square_to_quad(cs.points)))
        else:
            m = _linear_solve_normalised(cs.points, cd.points)
        return finish(_denormalise(m, cs, cd), cs.degenerate | cd.degenerate, eps, cs.source())

    return widened_call(synthesise, s, d).astype(out_dtype)


def get_perspective_transform(
    src: Real[ArrayLike, "*#batch 4 2"] | Sequence, dst: Real[ArrayLike, "*#batch 4 2"] | Sequence
) -> Float[Array, "*#batch 3 3"]:
    """`quad_to_quad(src, dst)` under the name that OpenCV and kornia use for it."""
    return quad_to_quad(src, dst)


def template_corners(out_shape: tuple[SupportsIndex, SupportsIndex], dtype=float
                     ) -> Float[Array, "4 2"]:
    """The corners of an `(h, w)` template at pixel centres: `(0,0), (w-1,0), (w-1,h-1), (0,h-1)`.

    The destination quad of `rectify` and of the refinement: `quad_to_quad(corners,
    template_corners((h, w)))` maps a quad of an image onto an `(h, w)` template.

    **Returns:** shape `(4, 2)`, `(x, y)` points, in `dtype` (a floating or integer dtype; an
    integer one too narrow for the corners is a `ValueError`).
    """
    h, w = check_out_shape(out_shape)
    d = check_dtype(dtype)
    if jnp.issubdtype(d, jnp.integer) and max(h, w) - 1 > jnp.iinfo(d).max:
        raise ValueError(f"`dtype` {d} cannot hold the corners of a {(h, w)} template (up to "
                         f"{max(h, w) - 1}); use a wider integer or a floating dtype")
    return jnp.asarray([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], d)


def rectangle_to_quad(shape: tuple[int, int], quad: Real[ArrayLike, "*batch 4 2"] | Sequence
                      ) -> Float[Array, "*batch 3 3"]:
    """`quad_to_quad(template_corners(shape), quad)`: the homography from the pixels of an
    `(h, w)` template to `quad`, for the refinement, which builds it at every evaluation.

    The template's corners reach the unit square by a scaling, `diag(1/(w-1), 1/(h-1), 1)`, so
    only `quad`'s closed form is computed (`square_to_quad`: a third of the arithmetic of
    `quad_to_quad`, whose graph the refinement's every solve would carry). The zero matrix where
    `quad` is degenerate, or the template a single row or column.

    **Arguments:** `shape`: the template's `(h, w)`; `quad`: `(..., 4, 2)`, where its corners
    TL, TR, BR, BL land, as in `square_to_quad`.

    **Returns:** `H`, shape `(..., 3, 3)`, template pixels -> `quad`, with `H[2, 2] = 1`.
    """
    height, width = check_out_shape(shape, "shape")
    h = square_to_quad(quad)
    # a single row or column of pixels is a degenerate rectangle: no homography
    scale = [1.0 / (width - 1), 1.0 / (height - 1), 1.0] if min(height, width) > 1 else [0.0] * 3
    return h * jnp.asarray(scale, h.dtype)


# ---------------------------------------------------------------------------------------------
# Applying a homography, and the paper's notation
# ---------------------------------------------------------------------------------------------


def transform_points(
    homography: Real[ArrayLike, "*#batch 3 3"] | Sequence,
    points: Real[ArrayLike, "*#batch N 2"] | Sequence,
    *,
    return_valid: bool | np.bool_ = False,
) -> Float[Array, "*#batch N 2"] | tuple[Float[Array, "*#batch N 2"], Bool[Array, "*#batch N"]]:
    """Apply homographies to points, with the perspective divide.

    `[x', y', w']ᵀ = H [x, y, 1]ᵀ`, result `(x'/w', y'/w')`. A point mapped to the line at infinity
    (`|w'|` within rounding of zero, `|w'| ≤ eps·(|H20 x| + |H21 y| + |H22|)`) has no image: it
    comes back as `(x', y')` undivided, finite, as in kornia, and is flagged by `return_valid`,
    as is an image beyond the dtype's range and a NaN point or matrix (not finite). The sign of
    `w'` is not checked, and the scale of `H` does not matter (a homography is defined up to
    scale: `H` is brought to a largest entry of its last row in `[0.5, 1)` by a power of two,
    exactly).

    **Arguments:**
    - `homography`: shape `(..., 3, 3)`.
    - `points`: shape `(..., N, 2)`; the batch dims broadcast against the homography's.
    - `return_valid`: also return the `(..., N)` bool mask of points with a finite image.

    **Returns:** shape `broadcast(...) + (N, 2)` (and the mask if asked), of the dtype the two
    inputs promote to (as `jnp.result_type`: float32 points through a float64 matrix come back
    float64); float16/bfloat16 are computed in float32 and returned as given, integers become
    the default float dtype.
    """
    check_bool(return_valid, "return_valid")
    h = as_matrix3(homography, "homography")
    p = as_points(points, "points")
    broadcast_batch("homography", h.shape[:-2], "points", p.shape[:-2])
    dtype, out_dtype = compute_dtype(h.dtype, p.dtype)
    h, p = h.astype(dtype), p.astype(dtype)
    # H scaled by the power of two that brings the largest entry of its last row (the one that
    # gives w', of the points' own units; of the whole matrix if that row is 0) to [0.5, 1):
    # exact, it changes no image, and a matrix near the dtype's largest or smallest numbers
    # would overflow or flush its products to zero (a constant to the derivatives: the images
    # do not depend on H's scale)
    magnitudes = jax.lax.stop_gradient(jnp.abs(h))
    last = jnp.max(magnitudes[..., 2, :], axis=-1)
    unit = power_of_two_unit(jnp.where(last > 0, last, jnp.max(magnitudes, axis=(-2, -1))))[
        ..., None]
    h = h * unit[..., None]
    x, y = p[..., 0], p[..., 1]
    row = [h[..., i, :, None] for i in range(3)]  # (..., 3, 1): broadcast over the N points
    xp = row[0][..., 0, :] * x + row[0][..., 1, :] * y + row[0][..., 2, :]
    yp = row[1][..., 0, :] * x + row[1][..., 1, :] * y + row[1][..., 2, :]
    wx, wy, wz = row[2][..., 0, :] * x, row[2][..., 1, :] * y, row[2][..., 2, :]
    w = wx + wy + wz
    magnitude = jnp.abs(wx) + jnp.abs(wy) + jnp.abs(wz)
    valid = jnp.abs(w) > jnp.finfo(dtype).eps * magnitude
    # double where: no inf/NaN in the gradient at w = 0; a point without an image comes back
    # undivided, in the units of the matrix as given
    w_safe = jnp.where(valid, w, unit)
    out = divide(jnp.stack([xp, yp], axis=-1), w_safe[..., None])
    valid = valid & jnp.all(jnp.isfinite(out), axis=-1)  # an image beyond the dtype's range
    out = out.astype(out_dtype)
    return (out, valid) if return_valid else out


def paper_matrix(homography: Real[ArrayLike, "*batch 3 3"] | Sequence
                 ) -> Real[Array, "*batch 3 3"]:
    """The paper's row-vector matrix `T = Hᵀ`, for which `[x' y' w'] = [u v 1] T`.

    Its entry `T[i-1, j-1]` is the paper's `a_ij` (`paper_coefficients` names them).

    **Arguments:** `homography`, shape `(..., 3, 3)`. **Returns:** `T`, shape `(..., 3, 3)`.
    """
    return jnp.swapaxes(as_matrix3(homography, "homography"), -1, -2)


def paper_coefficients(homography: Real[ArrayLike, "*batch 3 3"] | Sequence) -> dict[str, Array]:
    """The paper's coefficients `{"a11": ..., ..., "a33": ...}` of `T = Hᵀ`, each of shape `(...)`.

    `a_ij = T[i-1, j-1] = H[j-1, i-1]`; e.g. `a31, a32` are the translation and `a13, a23` the
    perspective terms, and `x = (a11 u + a21 v + a31) / (a13 u + a23 v + a33)`.
    """
    t = paper_matrix(homography)
    return {f"a{i + 1}{j + 1}": t[..., i, j] for i in range(3) for j in range(3)}
