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

Implementation: the image is padded once (zeros, edge or reflection, 1-4 pixels by mode) and the
coordinates clipped (or reflected) into the band the padding covers, so every tap is in bounds and
the 2×2 (bilinear) or 4×4 (bicubic) taps of a point are read as a few contiguous runs by
`lax.gather`, with no per-tap masks. `"fill"` is the `"zeros"` result plus the fill value times
the analytic weight that fell outside. Cost: about one pass over the output per channel plus one
copy of the image.
"""

from __future__ import annotations

import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.custom_derivatives import SymbolicZero
from jaxtyping import ArrayLike, Bool, Float, Shaped

from ._checks import check_choice, compute_dtype

__all__ = ["MODES", "PADDINGS", "sample", "sampling_dtypes"]

MODES = ("bilinear", "nearest", "bicubic")
PADDINGS = ("zeros", "border", "reflection", "fill")

Mode = Literal["bilinear", "nearest", "bicubic"]
Padding = Literal["zeros", "border", "reflection", "fill"]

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
# Per-axis taps: indices into the image, weights, and weight derivatives, for one axis
# ---------------------------------------------------------------------------------------------


def _cubic_weights(t: Array) -> tuple[list[Array], list[Array]]:
    """Weights of the taps at offsets -1, 0, 1, 2 for fractional part `t`, and their d/dt."""
    a = _CUBIC_A

    def near(s):  # |s| <= 1
        return ((a + 2) * s - (a + 3)) * s * s + 1, (3 * (a + 2) * s - 2 * (a + 3)) * s

    def far(s):  # 1 < |s| < 2
        return ((a * s - 5 * a) * s + 8 * a) * s - 4 * a, (3 * a * s - 10 * a) * s + 8 * a

    (w0, d0), (w1, d1), (w2, d2), (w3, d3) = far(t + 1), near(t), near(1 - t), far(2 - t)
    return [w0, w1, w2, w3], [d0, d1, -d2, -d3]


# Per mode: the offsets of the taps from `floor(x)` (`round(x)` for nearest), and the band
# `[-BAND, size - 1 + BAND]` outside which every tap of a zeros/border image reads the same value
# (0 or the edge pixel), so that clipping coordinates to it changes no value.
_TAP_OFFSETS = {"nearest": (0,), "bilinear": (0, 1), "bicubic": (-1, 0, 1, 2)}
_BAND = {"nearest": 1, "bilinear": 1, "bicubic": 2}


def _pad_width(mode: str) -> int:
    """Pixels of padding so that every tap of a coordinate inside the band is in the image."""
    offsets = _TAP_OFFSETS[mode]
    return _BAND[mode] + max(-offsets[0], offsets[-1])


def _axis_weights(coord: Array, mode: str, derivative: bool):
    """`(base, weights, dweights)` along one axis: taps at `base + _TAP_OFFSETS[mode]`."""
    if mode == "nearest":
        # round half to even, as torch's grid_sample (nearbyint)
        base = jnp.round(coord)
        return base, [jnp.ones_like(coord)], [jnp.zeros_like(coord)]
    base = jnp.floor(coord)
    t = coord - base
    if mode == "bilinear":
        one = jnp.ones_like(t)
        return base, [1 - t, t], [-one, one]
    weights, dweights = _cubic_weights(t)
    return base, weights, (dweights if derivative else None)


def _interpolate(padded: Array, x: Array, y: Array, mode: str, derivative: bool):
    """Value (and d/dx, d/dy if `derivative`) of the interpolant of `padded` (Hp, Wp, C) at (x, y).

    Coordinates are in the padded image's frame and every tap is promised to lie inside it (the
    caller clipped or reflected them). The `K × K` taps of a point are `K` runs of `K·C`
    contiguous values of the image. Shapes: x, y `S`; results `S + (C,)`.
    """
    _, wp, channels = padded.shape
    offsets = _TAP_OFFSETS[mode]
    k = len(offsets)
    bx, wx, dwx = _axis_weights(x, mode, derivative)
    by, wy, dwy = _axis_weights(y, mode, derivative)
    top = by.astype(jnp.int32) + offsets[0]
    left = (bx.astype(jnp.int32) + offsets[0]) * channels
    row_length = k * channels
    # Measured on XLA:CPU (512², 3 channels): the bilinear value alone is fastest as one 2 × 2C
    # window gathered from the 2-D view; bicubic (5x faster) and the value-with-derivatives pass
    # (1.2-2x) are fastest as K separate runs of K·C values gathered from the flat 1-D view.
    if k == 2 and not derivative:
        dims = jax.lax.GatherDimensionNumbers(
            offset_dims=(x.ndim, x.ndim + 1), collapsed_slice_dims=(), start_index_map=(0, 1)
        )
        window = jax.lax.gather(
            padded.reshape(padded.shape[0], wp * channels), jnp.stack([top, left], axis=-1), dims,
            slice_sizes=(k, row_length), mode="promise_in_bounds",
        ).reshape(x.shape + (k, k, channels))
        tap_rows = [window[..., r, :, :] for r in range(k)]
    else:
        dims = jax.lax.GatherDimensionNumbers(
            offset_dims=(x.ndim,), collapsed_slice_dims=(), start_index_map=(0,)
        )
        flat, start = padded.reshape(-1), top * (wp * channels) + left
        tap_rows = [
            jax.lax.gather(
                flat, (start + r * wp * channels)[..., None], dims, slice_sizes=(row_length,),
                mode="promise_in_bounds",
            ).reshape(x.shape + (k, channels))
            for r in range(k)
        ]  # K arrays of shape S + (K, C)
    rows = [_combine(wx, taps) for taps in tap_rows]  # each S + (C,)
    value = _combine(wy, rows)
    if not derivative:
        return value, None, None
    dvdx = _combine(wy, [_combine(dwx, taps) for taps in tap_rows])
    dvdy = _combine(dwy, rows)
    # one stacked result: XLA:CPU then computes the three in one loop over the taps, instead of
    # materialising the gathered taps for three separate loops (measured 1.3x faster)
    value, dvdx, dvdy = jnp.stack([value, dvdx, dvdy])
    return value, dvdx, dvdy


def _combine(weights: list[Array], taps) -> Array:
    """`Σ_k weights[k][..., None] · taps[k]`, for taps given as a list or along axis -2."""
    terms = [w[..., None] * (taps[k] if isinstance(taps, list) else taps[..., k, :])
             for k, w in enumerate(weights)]
    return functools.reduce(jnp.add, terms)


# ---------------------------------------------------------------------------------------------
# The differentiable core
# ---------------------------------------------------------------------------------------------


@functools.partial(jax.custom_jvp, nondiff_argnums=(3,))
def _sample_core(padded: Array, x: Array, y: Array, mode: str) -> Array:
    return _interpolate(padded, x, y, mode, derivative=False)[0]


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def _sample_core_jvp(mode, primals, tangents):
    padded, x, y = primals
    t_padded, t_x, t_y = tangents
    wants_xy = mode != "nearest" and not (_is_zero(t_x) and _is_zero(t_y))
    value, dvdx, dvdy = _interpolate(padded, x, y, mode, derivative=wants_xy)
    t_out = jnp.zeros_like(value)
    if wants_xy:
        # channel by channel, not `dvdx * t_x[..., None]`: the transpose of that broadcast is a
        # reduction over the channel axis, which XLA:CPU runs an order of magnitude slower than
        # the C plain adds that the transpose of this stack becomes
        terms = [_channel_products(d, t) for d, t in ((dvdx, t_x), (dvdy, t_y)) if not _is_zero(t)]
        t_out = t_out + functools.reduce(jnp.add, terms)
    if not _is_zero(t_padded):
        # linear in the image: JAX transposes this gather into a scatter-add
        t_out = t_out + _interpolate(t_padded, x, y, mode, derivative=False)[0]
    return value, t_out


_sample_core.defjvp(_sample_core_jvp, symbolic_zeros=True)


def _channel_products(derivative: Array, tangent: Array) -> Array:
    return jnp.stack([derivative[..., c] * tangent for c in range(derivative.shape[-1])], axis=-1)


def _reflect_coordinate(c: Array, size: int) -> Array:
    """Reflect real coordinates about the first and last pixel centres into `[0, size - 1]`.

    The interpolant of the reflected image is symmetric about both centres, so sampling it at the
    reflected coordinate gives exactly what tap-by-tap reflection (torch's rule) gives.
    """
    if size == 1:
        return jnp.zeros_like(c)
    period = 2 * (size - 1)
    m = jnp.mod(c, period)
    return jnp.where(m > size - 1, period - m, m)


def _pad_image(img: Array, padding: str, width: int) -> Array:
    if padding == "zeros":
        return jnp.pad(img, ((width, width), (width, width), (0, 0)))
    if padding == "border" or min(img.shape[:2]) == 1:
        return jnp.pad(img, ((width, width), (width, width), (0, 0)), mode="edge")
    # numpy's "reflect" (edge pixel not repeated) is the reflection about the pixel centres
    return jnp.pad(img, ((width, width), (width, width), (0, 0)), mode="reflect")


# ---------------------------------------------------------------------------------------------
# Public entry point
# ---------------------------------------------------------------------------------------------


def sample(
    image: Shaped[ArrayLike, "H W *C"],
    x: Float[ArrayLike, "*S"],
    y: Float[ArrayLike, "*S"],
    *,
    mode: Mode = "bilinear",
    padding: Padding = "zeros",
    fill_value: float | Float[ArrayLike, " C"] = 0.0,
) -> tuple[Float[Array, "*S *C"], Bool[Array, "*S"]]:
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
    - `fill_value`: for `"fill"`: a scalar or one value per channel, shape `(C,)`.

    **Returns:** `(values, valid)`.

    - `values`: shape `S` for a 2-D image, `S + (C,)` for a 3-D one.
    - `valid`: bool, shape `S`: `x, y` finite and the point inside the rectangle of pixel
      centres, `0 <= x <= W-1` and `0 <= y <= H-1` (for every mode), i.e. the bilinear sample
      used only real pixels. Outside it the value comes from the padding rule.

    **Edge behaviour.** Non-finite coordinates (NaN, ±Inf) give invalid samples whose value is
    the padding's "nothing here" value (0, or `fill_value` for `"fill"`), with zero gradient.
    Huge finite coordinates are fine (clipped to a band where the value no longer changes; for
    `"reflection"` reflected into `[0, W-1]`, which gives the same value).

    **Derivatives** (`jax.grad`, `jax.vjp`, `jax.jvp`, `jax.jacfwd`; `jax.jit`/`jax.vmap` work):
    w.r.t. `image`, exact (the sample is linear in the image); w.r.t. `x`, `y`, the derivative of
    the piecewise polynomial interpolant, taken from the right at integer positions (the
    `floor`/`floor+1` taps, so an identity warp has a non-zero gradient); zero for `"nearest"`,
    for clipped far-outside points, and where a `"border"` tap pair reads one edge pixel; never
    NaN. Differentiating only w.r.t. `x, y` does no scatter.
    """
    check_choice(mode, "mode", MODES)
    check_choice(padding, "padding", PADDINGS)
    img = jnp.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"`image` must have shape (H, W) or (H, W, C), got shape {img.shape}")
    if not (jnp.issubdtype(img.dtype, jnp.floating) or jnp.issubdtype(img.dtype, jnp.integer)
            or img.dtype == jnp.bool_):
        raise TypeError(f"`image` must be a real floating or integer array, got dtype {img.dtype}")
    if img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"`image` must have at least one pixel, got shape {img.shape}")
    x, y = jnp.asarray(x), jnp.asarray(y)
    if x.shape != y.shape:
        raise ValueError(f"`x` and `y` must have the same shape, got {x.shape} and {y.shape}")
    for name, c in (("x", x), ("y", y)):
        if not (jnp.issubdtype(c.dtype, jnp.floating) or jnp.issubdtype(c.dtype, jnp.integer)):
            raise TypeError(f"`{name}` must be a real array, got dtype {c.dtype}")
    dtype, out_dtype = sampling_dtypes(img.dtype, x.dtype, y.dtype)
    channels = img.shape[2:]
    img = img.astype(dtype).reshape(img.shape[:2] + (-1,))
    x, y = x.astype(dtype), y.astype(dtype)
    height, width = img.shape[:2]

    finite = jnp.isfinite(x) & jnp.isfinite(y)
    valid = finite & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    # double where: the non-finite coordinates are replaced before any arithmetic touches them
    xs, ys = jnp.where(finite, x, 0.0), jnp.where(finite, y, 0.0)
    if padding == "reflection":
        xs, ys = _reflect_coordinate(xs, width), _reflect_coordinate(ys, height)
    else:
        band = _BAND[mode]
        xs = jnp.clip(xs, -band, width - 1 + band)
        ys = jnp.clip(ys, -band, height - 1 + band)

    pad = _pad_width(mode)
    padded = _pad_image(img, "zeros" if padding == "fill" else padding, pad)
    values = _sample_core(padded, xs + pad, ys + pad, mode)
    nothing = jnp.zeros((), dtype)
    if padding == "fill":
        fill = _fill_vector(fill_value, img.shape[-1], dtype)
        coverage = _coverage(xs, width, mode) * _coverage(ys, height, mode)
        values = values + (1 - coverage)[..., None] * fill
        nothing = fill
    values = jnp.where(finite[..., None], values, nothing)
    return values.reshape(x.shape + channels).astype(out_dtype), valid


def _fill_vector(fill_value, channels: int, dtype) -> Array:
    fill = jnp.asarray(fill_value, dtype)
    if fill.ndim > 1 or (fill.ndim == 1 and fill.shape[0] not in (1, channels)):
        raise ValueError(
            f"`fill_value` must be a scalar or have shape ({channels},), got shape {fill.shape}"
        )
    return jnp.broadcast_to(fill, (channels,))


def _coverage(coord: Array, size: int, mode: str) -> Array:
    """Σ of the interpolation weights of the taps inside `[0, size-1]` along one axis."""
    base, weights, _ = _axis_weights(coord, mode, derivative=False)
    return functools.reduce(jnp.add, [
        jnp.where((base + off >= 0) & (base + off <= size - 1), w, 0.0)
        for off, w in zip(_TAP_OFFSETS[mode], weights, strict=True)
    ])
