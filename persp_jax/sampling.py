"""Differentiable point sampling of images: the one gather-and-interpolate kernel behind warping.

`sample(image, x, y)` reads an `(H, W)` or `(H, W, C)` image at real pixel coordinates, with integer
pixel centres (pixel `[i, j]` sits at `x = j`, `y = i`, as OpenCV and kornia's
`align_corners=True`). There are no batch dims at this level: callers `jax.vmap`.

Derivatives come from a `jax.custom_jvp` rule rather than from autodiff through the gathers:

- w.r.t. `x, y` the tangent is the analytic image gradient of the interpolant, computed from the
  very taps the value was computed from (one set of gathers serves value and derivative), so
  reverse mode needs no scatter when only the coordinates are differentiated;
- w.r.t. the image the tangent is the same interpolation applied to the image tangent (it is
  linear in the image), which JAX transposes into a scatter-add only when that cotangent is used;
- forward mode (`jax.jvp`, `jax.jacfwd`) works as well as reverse mode.

The taps are `floor(x) + k`: at integer positions the derivative is the one-sided difference
towards `+x`, never zero as it would be with `ceil(x)` for the upper tap.

Implementation (shaped by what XLA:CPU runs fast: one loop over the output with no selects on
it, no copy of the image where avoidable). Along each axis a point has K taps (K = 1, 2, 4 for
nearest, bilinear, bicubic): K weights for a window of K consecutive pixels.

- Nearest and bilinear with `"zeros"` or `"border"` (the common case): a window of the image
  itself, clipped into it; pixel `p` weighs the kernel at `x - p`, which vanishes at the window's
  pixels that are not taps, while the taps left out are outside the image (for `"border"` the
  coordinate is clipped to the pixel centres first, which for these kernels is clamping each tap).
- Bicubic, and `"reflection"`: the taps `floor(x) + k` as a window of the image padded once (1-4
  pixels: zeros, edge or reflection), since clamping or reflecting each tap is no window of the
  image; the weights come from the fractional part.

The K × K taps of a point are K² gathers of one pixel's C values from the flat image, or K runs
of K·C values (bicubic, and the derivative pass). `"fill"` is the zeros sample of the image
plus the fill times the weight of the taps outside it, from the two axes' (the weights are
separable). Non-finite coordinates get zero weights. Cost: one pass over the output reading K²
pixels per point, plus a copy of the image for bicubic and `"reflection"`.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.custom_derivatives import SymbolicZero
from jaxtyping import ArrayLike, Bool, Float, Real, Shaped

from ._checks import as_array, as_image, check_choice, compute_dtype

__all__ = ["MODES", "PADDINGS", "Mode", "Padding", "image_is_finite", "sample",
           "sample_with_gradient", "sampling_dtypes"]

Mode = Literal["bilinear", "nearest", "bicubic"]
Padding = Literal["zeros", "border", "reflection", "fill"]
MODES: tuple[str, ...] = get_args(Mode)
PADDINGS: tuple[str, ...] = get_args(Padding)

# The bicubic kernel's parameter: OpenCV's INTER_CUBIC and torch's grid_sample use a = -0.75.
_CUBIC_A = -0.75


def sampling_dtypes(image_dtype, *coordinate_dtypes) -> tuple[np.dtype, np.dtype]:
    """The (compute, return) dtypes of sampling an image of `image_dtype`.

    float32/float64 images are sampled and returned in their dtype (coordinates of a wider dtype
    widen the computation: a float32 image at float64 coordinates is sampled in float64);
    float16/bfloat16 images are sampled in float32 and returned in their dtype; integer and bool
    images (uint8) are sampled in float32 and returned as float32, in the image's own units
    (0..255 for uint8), not rounded or clipped back to integers. Integer coordinates do not
    widen the computation.
    """
    image_dtype = jnp.dtype(image_dtype)
    if not jnp.issubdtype(image_dtype, jnp.floating):
        image_dtype = jnp.dtype(jnp.float32)
    floats = [jnp.dtype(d) for d in coordinate_dtypes if jnp.issubdtype(d, jnp.floating)]
    return compute_dtype(image_dtype, *floats)[0], image_dtype


# ---------------------------------------------------------------------------------------------
# Per-axis taps: pixel indices inside the image, weights, and weight derivatives, for one axis
# ---------------------------------------------------------------------------------------------


def _keys_near(s: Array) -> tuple[Array, Array]:
    """The bicubic kernel and its derivative at distances `0 <= s <= 1`."""
    a = _CUBIC_A
    return ((a + 2) * s - (a + 3)) * s * s + 1, (3 * (a + 2) * s - 2 * (a + 3)) * s


def _keys_far(s: Array) -> tuple[Array, Array]:
    """The bicubic kernel and its derivative at distances `1 <= s <= 2`."""
    a = _CUBIC_A
    return ((a * s - 5 * a) * s + 8 * a) * s - 4 * a, (3 * a * s - 10 * a) * s + 8 * a


# Per mode: the offsets of the taps from `floor(x)` (`round(x)` for nearest), and the band
# `[-BAND, size - 1 + BAND]` outside which every tap of a zeros/border image reads the same value
# (0 or the edge pixel), so that clipping coordinates to it changes no value.
_TAP_OFFSETS = {"nearest": (0,), "bilinear": (0, 1), "bicubic": (-1, 0, 1, 2)}
_BAND = {"nearest": 1, "bilinear": 1, "bicubic": 2}


class _Taps(NamedTuple):
    """The K taps of the points along one axis, K arrays each of the points' shape: the weights
    and their derivatives w.r.t. the coordinate (from the right), for the K consecutive pixels
    from `start` of the image padded by `pad` pixels on each side."""

    weight: list[Array]
    dweight: list[Array] | None
    start: Array
    pad: int = 0


def _to_index(f: Array, size: int) -> Array:
    """The int32 value of the integral floats `f`, all within a few pixels of `[0, size - 1]`.

    Read from the mantissa after adding 1.5·2^p (p = 23 in float32, 52 in float64): XLA:CPU's
    float-to-int conversion saturates (compares and selects for NaN and overflow), which keeps the
    sampling loop scalar; this is one add and one integer subtract.
    """
    if f.dtype == jnp.float32 and size < 2**21:
        int_type, magic = jnp.int32, 1.5 * 2.0**23
    elif f.dtype == jnp.float64 and jax.config.jax_enable_x64:
        int_type, magic = jnp.int64, 1.5 * 2.0**52
    else:
        return f.astype(jnp.int32)
    bits = jax.lax.bitcast_convert_type(f + magic, int_type)
    return (bits - jax.lax.bitcast_convert_type(jnp.asarray(magic, f.dtype), int_type)).astype(
        jnp.int32)


def _window_taps(c: Array, size: int, mode: str, derivative: bool) -> _Taps:
    """Taps as a window of K consecutive pixels clipped into the image (nearest and bilinear with
    zeros; with border, on coordinates clipped to the pixel centres).

    Each pixel `p` of the window weighs `kernel(c - p)`: the kernel vanishes at the pixels that
    are not taps of `c`, and the taps left out of the window are outside the image, where zeros
    read 0. An axis shorter than K is zero-padded to K by `_interpolate`.
    """
    k = len(_TAP_OFFSETS[mode])
    base = jnp.round(c) if mode == "nearest" else jnp.floor(c)
    start = jnp.clip(_to_index(base, size) + _TAP_OFFSETS[mode][0], 0, max(size, k) - k)
    if mode == "nearest":
        # round half to even, as torch's grid_sample (nearbyint)
        weight = [(start.astype(c.dtype) == base).astype(c.dtype)]
        return _Taps(weight, [jnp.zeros_like(c)] if derivative else None, start)
    distance = [c - start.astype(c.dtype) - j for j in range(k)]
    if mode == "bilinear":
        weight = [jnp.maximum(1 - jnp.abs(d), 0) for d in distance]
        # right derivatives of the tents at d0 = c - start in [-1, 2): (1, 0) left of the window,
        # (-1, 1) inside it, (0, -1) right of it (d0 = 2 only for clipped points, slope 0)
        left, inside = ((distance[0] < b).astype(c.dtype) for b in (0, 1))
        dweight = [2 * left - inside, 2 * inside - left - 1]
    else:
        weight, dweight = [], []
        for d in distance:
            s = jnp.abs(d)
            (wn, dn), (wf, df) = _keys_near(s), _keys_far(s)
            weight.append(jnp.where(s < 1, wn, jnp.where(s < 2, wf, 0.0)))
            dweight.append(jnp.sign(d) * jnp.where(s < 1, dn, jnp.where(s < 2, df, 0.0)))
    return _Taps(weight, dweight if derivative else None, start)


def _padded_taps(c: Array, size: int, mode: str, derivative: bool) -> _Taps:
    """Taps `floor(c) + offset` (`round(c)` for nearest) as a window of the image padded by
    `_pad_width(mode)` pixels on each side (bicubic; reflection), weights from the fractional
    part: per-tap clamping or reflection, which no window of the unpadded image expresses."""
    if mode == "nearest":
        # round half to even, as torch's grid_sample (nearbyint)
        base = jnp.round(c)
        weight, dweight = [jnp.ones_like(c)], [jnp.zeros_like(c)]
    else:
        base = jnp.floor(c)
        t = c - base
        if mode == "bilinear":
            one = jnp.ones_like(t)
            weight, dweight = [1 - t, t], [-one, one]
        else:  # bicubic: taps at distances t + 1, t, 1 - t, 2 - t
            (w0, d0), (w1, d1) = _keys_far(t + 1), _keys_near(t)
            (w2, d2), (w3, d3) = _keys_near(1 - t), _keys_far(2 - t)
            weight, dweight = [w0, w1, w2, w3], [d0, d1, -d2, -d3]
    pad = _pad_width(mode)
    start = _to_index(base, size) + (_TAP_OFFSETS[mode][0] + pad)
    return _Taps(weight, dweight if derivative else None, start, pad)


def _pad_width(mode: str) -> int:
    """Pixels of padding so that every tap of a coordinate inside the band is in the image."""
    offsets = _TAP_OFFSETS[mode]
    return _BAND[mode] + max(-offsets[0], offsets[-1])


def _pad_image(img: Array, padding: str, width: int) -> Array:
    if padding == "zeros":
        return jnp.pad(img, ((width, width), (width, width), (0, 0)))
    if padding == "border":
        return jnp.pad(img, ((width, width), (width, width), (0, 0)), mode="edge")
    # numpy's "reflect" (edge pixel not repeated) is the reflection about the pixel centres; an
    # axis of one pixel reflects onto itself (the edge pixel), each axis on its own
    for axis in (0, 1):
        pads = [(0, 0)] * 3
        pads[axis] = (width, width)
        img = jnp.pad(img, pads, mode="edge" if img.shape[axis] == 1 else "reflect")
    return img


def _reflect_coordinate(c: Array, size: int) -> tuple[Array, Array]:
    """Real coordinates reflected about the first and last pixel centres into `[0, size - 1]`,
    and the derivative of the reflection (±1, from the right).

    The interpolant of the reflected image is symmetric about both centres, so sampling it at the
    reflected coordinate gives exactly what tap-by-tap reflection (torch's rule) gives.
    """
    if size == 1:
        return jnp.zeros_like(c), jnp.zeros_like(c)
    period = 2 * (size - 1)
    m = jnp.mod(c, period)
    mirrored = m > size - 1
    return jnp.where(mirrored, period - m, m), jnp.where(mirrored, -1.0, 1.0).astype(c.dtype)


def _axis_taps(c: Array, size: int, mode: str, padding: str, derivative: bool,
               window: bool | None = None) -> _Taps:
    """The taps of the coordinates `c` along an axis of `size` pixels.

    Non-finite coordinates get zero weights (with zeros: a point far outside). The others are
    reflected into the image (`"reflection"`) or clipped: to the pixel centres for a `"border"`
    window (where nearest and bilinear read the edge pixel, as clamped taps do), else to the band
    `[-BAND, size - 1 + BAND]` outside which no value changes. The derivative of that step (0
    where clipped or non-finite, ±1 where reflected, from the right) is folded into the weight
    derivatives here rather than left to autodiff: the JVPs of `where` and `clip` (selects) keep
    XLA:CPU from vectorising the sampling loop.
    """
    # windows of the image itself for nearest and bilinear with zeros and border: no image copy
    # (`window=False`: the taps themselves, wherever they are)
    if window is None:
        window = padding in ("zeros", "border") and mode != "bicubic"
    finite = jnp.isfinite(c)
    if padding == "reflection":
        c, slope = _reflect_coordinate(jnp.where(finite, c, 0.0), size)
        slope = slope * finite
    else:
        lo, hi = (0, size - 1) if padding == "border" and window else (-_BAND[mode],
                                                                       size - 1 + _BAND[mode])
        slope = ((c >= lo) & (c < hi)).astype(c.dtype)  # false for NaN and ±Inf
        c = jnp.clip(jnp.where(finite, c, lo), lo, hi)
    if window:
        taps = _window_taps(c, size, mode, derivative)
    else:
        taps = _padded_taps(c, size, mode, derivative)
    if padding != "zeros":  # no weight vanishes at the point that stands in for a non-finite one
        taps = taps._replace(weight=[w * finite for w in taps.weight])
    if derivative:
        taps = taps._replace(dweight=[dw * slope for dw in taps.dweight])
    return taps


def _pixels(flat: Array, index: Array, channels: int, count: int = 1) -> Array:
    """The `channels` values of `count` consecutive pixels from the flat offsets `index` (shape
    S): shape S + (C,), or S + (count, C) if `count > 1`."""
    dims = jax.lax.GatherDimensionNumbers(
        offset_dims=(index.ndim,), collapsed_slice_dims=(), start_index_map=(0,)
    )
    run = jax.lax.gather(flat, index[..., None], dims, slice_sizes=(count * channels,),
                         mode="promise_in_bounds")
    return run if count == 1 else run.reshape(index.shape + (count, channels))


def _interpolate(image: Array, x: Array, y: Array, mode: str, padding: str, derivative: bool,
                 guard: bool = False):
    """Value (and d/dx, d/dy if `derivative`) of the interpolant of `image` (H, W, C) at (x, y).

    Any real `x`, `y` (see `_axis_taps`). Measured on XLA:CPU, the bilinear and nearest value is
    fastest as `K²` gathers of the `C` values of one pixel from the flat image (rather than runs
    of `K·C` values or a whole window in one gather); bicubic, and the derivative pass (where XLA
    materialises the gathered taps for several loops), as `K` runs of `K·C` values.
    Shapes: x, y `S`; results `S + (C,)`.

    With `guard`, a tap multiplied by a weight of 0 (outside the kernel's support: a window
    clipped into the image, an integer coordinate) reads 0 rather than its pixel, and a
    non-finite derivative is 0: a non-finite pixel then reaches only the values that weigh it
    (0·NaN is NaN), and no derivative is NaN. It costs selects on every tap, so callers guard
    only images that have a non-finite pixel (`_interpolate_checked`).
    """
    tx = _axis_taps(x, image.shape[1], mode, padding, derivative)
    ty = _axis_taps(y, image.shape[0], mode, padding, derivative)
    k = len(_TAP_OFFSETS[mode])
    if tx.pad:
        image = _pad_image(image, padding, tx.pad)
    short = (max(k - image.shape[0], 0), max(k - image.shape[1], 0))
    if any(short):  # a window needs K pixels along each axis: zeros beyond the image
        image = jnp.pad(image, ((0, short[0]), (0, short[1]), (0, 0)))
    _, width, channels = image.shape
    # one offset per point, then constants (fewer integer adds than row and column offsets per
    # tap)
    first = (ty.start * width + tx.start) * channels
    offsets = [[first + (r * width + j) * channels for j in range(k)] for r in range(k)]
    flat = image.reshape(-1)
    if derivative or k == 4:  # K runs of K·C values
        runs = [_pixels(flat, row[0], channels, k) for row in offsets]
        tap_rows = [[run[..., j, :] for j in range(k)] for run in runs]
    else:
        tap_rows = [[_pixels(flat, o, channels) for o in row] for row in offsets]  # K × K, S + (C,)
    def guarded(weights, terms):  # each term reads 0 where its weight is 0: never 0·NaN
        if not guard:
            return terms
        return [jnp.where(w[..., None] != 0, t, 0.0) for w, t in zip(weights, terms, strict=True)]

    row_sums = [_combine(tx.weight, guarded(tx.weight, taps)) for taps in tap_rows]
    value = _combine(ty.weight, guarded(ty.weight, row_sums))  # rows of weight 0 may hold one too
    if not derivative:
        return value, None, None
    drows = [_combine(tx.dweight, guarded(tx.dweight, taps)) for taps in tap_rows]
    dvdx = _combine(ty.weight, guarded(ty.weight, drows))
    dvdy = _combine(ty.dweight, guarded(ty.dweight, row_sums))
    if guard:  # 0 where a tap that matters is not finite: a loss can mask such values out
        dvdx, dvdy = (jnp.where(jnp.isfinite(d), d, 0.0) for d in (dvdx, dvdy))
    # one stacked result: XLA:CPU then computes the three in one loop over the taps, instead of
    # materialising the gathered taps for three separate loops
    value, dvdx, dvdy = jnp.stack([value, dvdx, dvdy])
    return value, dvdx, dvdy


def _axis_outside(c: Array, size: int, mode: str, derivative: bool
                  ) -> tuple[Array, Array | None]:
    """The summed weight of the taps of `c` (`"zeros"`' taps) outside an axis of `size` pixels,
    and its derivative w.r.t. `c` (from the right, as the taps'), or None: exactly 0 where every
    tap is inside."""
    taps = _axis_taps(c, size, mode, "zeros", derivative, window=False)
    pixels = [taps.start - taps.pad + j for j in range(len(taps.weight))]
    outside = [((p < 0) | (p >= size)).astype(c.dtype) for p in pixels]

    def total(weights):
        return functools.reduce(jnp.add, [o * w for o, w in zip(outside, weights, strict=True)])

    return total(taps.weight), (total(taps.dweight) if derivative else None)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3, 4))
def _outside_weight(x: Array, y: Array, height: int, width: int, mode: str) -> Array:
    """The weight of the taps of `(x, y)` outside the image: `1 - (1 - o_x)(1 - o_y)` from the
    two axes' (the weights are separable and sum to 1), exactly 0 where every tap is inside."""
    ox, oy = _axis_outside(x, width, mode, False)[0], _axis_outside(y, height, mode, False)[0]
    return ox + oy - ox * oy


@_outside_weight.defjvp
def _outside_weight_jvp(height, width, mode, primals, tangents):
    (x, y), (t_x, t_y) = primals, tangents
    ox, dox = _axis_outside(x, width, mode, True)
    oy, doy = _axis_outside(y, height, mode, True)
    return ox + oy - ox * oy, dox * (1 - oy) * t_x + doy * (1 - ox) * t_y


def _combine(weights: list[Array], taps: list[Array]) -> Array:
    """`Σ_k weights[k][..., None] · taps[k]`."""
    return functools.reduce(jnp.add, [w[..., None] * t for w, t in zip(weights, taps, strict=True)])


# ---------------------------------------------------------------------------------------------
# The differentiable core
# ---------------------------------------------------------------------------------------------


def _interpolate_checked(image, x, y, finite, mode, padding, derivative):
    """`_interpolate`, guarded only where the image is not known to be finite: `finite` is a
    Python bool (one path) or a traced bool (a `lax.cond`, whose outputs are the value and its
    derivatives only, so that differentiating around it keeps no extra residuals)."""
    def run(guard):
        def interpolate(i, u, v):
            return _interpolate(i, u, v, mode, padding, derivative, guard)
        return interpolate
    if isinstance(finite, bool):
        return run(not finite)(image, x, y)
    return jax.lax.cond(finite, run(False), run(True), image, x, y)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def _sample_core(image: Array, x: Array, y: Array, finite, mode: str, padding: str) -> Array:
    return _interpolate_checked(image, x, y, finite, mode, padding, derivative=False)[0]


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def _sample_core_jvp(mode, padding, primals, tangents):
    image, x, y, finite = primals
    t_image, t_x, t_y, _ = tangents
    wants_xy = mode != "nearest" and not (_is_zero(t_x) and _is_zero(t_y))
    value, dvdx, dvdy = _interpolate_checked(image, x, y, finite, mode, padding, wants_xy)
    t_out = jnp.zeros_like(value)
    if wants_xy:
        # channel by channel, not `dvdx * t_x[..., None]`: the transpose of that broadcast is a
        # reduction over the channel axis, which XLA:CPU runs an order of magnitude slower than
        # the C plain adds that the transpose of this stack becomes
        terms = [_channel_products(d, t) for d, t in ((dvdx, t_x), (dvdy, t_y)) if not _is_zero(t)]
        t_out = t_out + functools.reduce(jnp.add, terms)
    if not _is_zero(t_image):
        # linear in the image: JAX transposes this gather into a scatter-add (the weights are
        # finite: no guard needed)
        t_out = t_out + _interpolate(t_image, x, y, mode, padding, derivative=False)[0]
    return value, t_out


_sample_core.defjvp(_sample_core_jvp, symbolic_zeros=True)


def _channel_products(derivative: Array, tangent: Array) -> Array:
    return jnp.stack([derivative[..., c] * tangent for c in range(derivative.shape[-1])], axis=-1)


def image_is_finite(image: Array) -> Array:
    """A bool scalar, True only if every pixel of `image` (any shape) is finite: the sum is
    (one cheap pass; a sum that overflows merely sends a finite image down the guarded path)."""
    return jnp.isfinite(jnp.sum(image))


# ---------------------------------------------------------------------------------------------
# Public entry points
# ---------------------------------------------------------------------------------------------


def sample(
    image: Shaped[ArrayLike, "H W"] | Sequence | Shaped[ArrayLike, "H W C"] | Sequence,
    x: Real[ArrayLike, "*S"] | Sequence,
    y: Real[ArrayLike, "*S"] | Sequence,
    *,
    mode: Mode = "bilinear",
    padding: Padding = "zeros",
    fill_value: Real[ArrayLike, ""] | Real[ArrayLike, " C"] | Sequence = 0.0,
    image_finite: bool | Bool[ArrayLike, ""] | Sequence | None = None,
) -> tuple[Float[Array, "..."], Bool[Array, "..."]]:  # S + (C,) and S: see below
    """Sample `image` at the real pixel coordinates `(x, y)`: differentiable, NaN-free.

    Pixel `[i, j]` has its centre at `x = j`, `y = i` (integer centres, OpenCV and kornia's
    `align_corners=True`), so `sample(img, j, i)` is exactly `img[i, j]` in every mode.

    **Arguments:**

    - `image`: shape `(H, W)` or `(H, W, C)`, channels last. No batch dims: `jax.vmap` over them.
      Dtypes as in `sampling_dtypes`: float32/float64 kept, float16/bfloat16 sampled in float32,
      integer (uint8) images sampled in float32 and returned as float32 in their own units.
    - `x`, `y`: real coordinates of one common shape `S` (any shape, including `()`).
    - `mode`: `"bilinear"` (taps `floor(x)`, `floor(x)+1`), `"nearest"` (`round(x)`, ties to even,
      as torch) or `"bicubic"` (taps `floor(x)-1 … floor(x)+2`, Keys kernel with a = -0.75, as
      OpenCV and torch).
    - `padding`: what taps outside the image read, as torch's `grid_sample` (per tap):
      `"zeros"` 0; `"border"` the nearest edge pixel; `"reflection"` the image reflected about its
      first and last pixel centres (`-1 -> 1`, `W -> W-2`); `"fill"` `fill_value` — the
      `"zeros"` result plus `fill_value · (1 - Σ weights of the taps inside)`, as kornia's
      `padding_mode="fill"`.
    - `fill_value`: for `"fill"`: a scalar or one value per channel, shape `(C,)` (checked for
      every padding, used by `"fill"` only). Any value, NaN or ±Inf included: it reaches only
      the values that weigh a tap outside, as a non-finite pixel does.
    - `image_finite`: whether every pixel of `image` is known to be finite (see "Non-finite
      pixels"); None (default): found out here, by one pass over the image (`image_is_finite`).
      A Python bool picks one path when traced; a wrong True lets a NaN spread. Under `jax.vmap`
      over images, pass it for the whole batch (`jnp.all(jnp.isfinite(images))`, unbatched):
      a batched predicate makes both of the paths below run.

    **Returns:** `(values, valid)`.

    - `values`: shape `S` for a 2-D image, `S + (C,)` for a 3-D one.
    - `valid`: bool, shape `S`: `x, y` finite and the point inside the rectangle of pixel
      centres, `0 <= x <= W-1` and `0 <= y <= H-1` (for every mode), i.e. the bilinear sample
      used only real pixels. Outside it the value comes from the padding rule.

    **Edge behaviour.** Non-finite coordinates (NaN, ±Inf) give invalid samples whose value is
    the padding's "nothing here" value (0, or `fill_value` for `"fill"`), with zero gradient.
    Huge finite coordinates are fine (clipped to a band where the value no longer changes; for
    `"reflection"` reflected into `[0, W-1]`, which gives the same value).

    **Non-finite pixels.** A NaN or Inf pixel reaches only the values that weigh it (non-zero
    interpolation weight): those are NaN (or ±Inf), every other value is what it would be with
    any finite pixel there (a tap of weight 0 — a window clipped at the image's edge, an integer
    coordinate — never multiplies it). The derivatives of a non-finite value w.r.t. `x, y` are 0,
    so a loss that masks such values out (`jnp.where(jnp.isfinite(v), v, 0)`) has a finite
    gradient. Images whose pixel sum is finite take a path without these guards (a `lax.cond`;
    the guards cost selects on every tap).

    **Derivatives** (`jax.grad`, `jax.vjp`, `jax.jvp`, `jax.jacfwd`; `jax.jit`/`jax.vmap` work):
    w.r.t. `image`, exact (the sample is linear in the image); w.r.t. `x`, `y`, the derivative of
    the piecewise polynomial interpolant, taken from the right at integer positions (the
    `floor`/`floor+1` taps, so an identity warp has a non-zero gradient); zero for `"nearest"`,
    for clipped far-outside points, and where a `"border"` tap pair reads one edge pixel; never
    NaN. Differentiating only w.r.t. `x, y` does no scatter.
    """
    check_choice(mode, "mode", MODES)
    check_choice(padding, "padding", PADDINGS)
    img = jnp.asarray(as_image(image, "image"))
    x, y = jnp.asarray(as_array(x, "x")), jnp.asarray(as_array(y, "y"))
    if x.shape != y.shape:
        raise ValueError(f"`x` and `y` must have the same shape, got {x.shape} and {y.shape}")
    dtype, out_dtype = sampling_dtypes(img.dtype, x.dtype, y.dtype)
    channels = img.shape[2:]
    img = img.astype(dtype).reshape(img.shape[:2] + (-1,))
    x, y = x.astype(dtype), y.astype(dtype)
    height, width = img.shape[:2]

    finite = jnp.isfinite(x) & jnp.isfinite(y)
    valid = finite & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    fill = _fill_vector(fill_value, img.shape[-1], dtype)  # checked whatever the padding
    image_finite = image_is_finite(img) if image_finite is None else _check_finite_flag(
        image_finite)
    if padding == "fill":
        # The zeros sample plus the fill times the weight of the taps outside, exact for any
        # fill (a sample of `img - fill` loses the image under a large fill, and a NaN fill would
        # reach every value).
        outside = _outside_weight(x, y, height, width, mode)[..., None]
        # a non-finite fill reaches the values that weigh it, with no derivative, as a pixel does
        usable = jnp.isfinite(fill)
        values = (_sample_core(img, x, y, image_finite, mode, "zeros")
                  + jnp.where(usable, jnp.where(usable, fill, 0.0) * outside,
                              jnp.where(outside != 0.0, fill, 0.0)))
    else:
        values = _sample_core(img, x, y, image_finite, mode, padding)
    return values.reshape(x.shape + channels).astype(out_dtype), valid


def _check_finite_flag(image_finite) -> Array:
    """`image_finite` as a `()` bool array: a Python or NumPy bool, or a 0-d bool array (which
    may be traced), else a `TypeError` naming it."""
    if isinstance(image_finite, (bool, np.bool_)):
        return jnp.asarray(image_finite)
    flag = as_array(image_finite, "image_finite", allow_bool=True)
    if flag.shape != () or flag.dtype != np.bool_:
        raise TypeError("`image_finite` must be None, True, False or a 0-d bool array, got "
                        f"shape {tuple(flag.shape)} and dtype {flag.dtype}")
    return jnp.asarray(flag)


def _fill_vector(fill_value, channels: int, dtype) -> Array:
    fill = jnp.asarray(as_array(fill_value, "fill_value"), dtype)
    if fill.ndim > 1 or (fill.ndim == 1 and fill.shape[0] not in (1, channels)):
        raise ValueError(
            f"`fill_value` must be a scalar or have shape ({channels},), got shape {fill.shape}"
        )
    return jnp.broadcast_to(fill, (channels,))


def sample_with_gradient(image: Float[ArrayLike, "H W C"], x: Float[ArrayLike, "*S"],
                         y: Float[ArrayLike, "*S"],
                         *, mode: Mode = "bilinear", padding: Padding = "border",
                         image_finite: bool | Bool[ArrayLike, ""] | Sequence | None = None,
                         ) -> tuple[Array, Array, Array]:
    """The sample of `sample` and its derivatives w.r.t. `x` and `y`, from one set of taps:
    `(values, d/dx, d/dy)`, each `S + (C,)`.

    For callers that assemble a Jacobian themselves (the refinement's residuals). `image` must
    already be `(H, W, C)` in the coordinates' float dtype; `padding` is `"zeros"`, `"border"`
    or `"reflection"`. The derivatives are the ones `sample`'s JVP uses (from the right at
    integer positions, 0 where clipped, 0 for `"nearest"`). Non-finite pixels and
    `image_finite` as in `sample`: a non-finite pixel reaches only the values that weigh it,
    whose derivatives are 0.
    """
    check_choice(mode, "mode", MODES)
    check_choice(padding, "padding", PADDINGS[:3])
    finite = image_is_finite(image) if image_finite is None else _check_finite_flag(image_finite)
    if mode == "nearest":  # piecewise constant
        value = _interpolate_checked(image, x, y, finite, mode, padding, False)[0]
        return value, jnp.zeros_like(value), jnp.zeros_like(value)
    return _interpolate_checked(image, x, y, finite, mode, padding, True)
