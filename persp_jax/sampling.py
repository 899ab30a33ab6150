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

# Coordinates are clipped to [-_MARGIN, size - 1 + _MARGIN] before the taps are formed (except for
# reflection): beyond that band every tap of every kernel lies outside the image, so the value
# (zeros, fill, or the clamped border) is constant there and the clip changes nothing, while it
# keeps floor() far from integer overflow for huge coordinates.
_MARGIN = 3.0


def sampling_dtypes(image_dtype, *coordinate_dtypes) -> tuple[np.dtype, np.dtype]:
    """The (compute, return) dtypes of sampling an image of `image_dtype`.

    float32/float64 images are sampled and returned in their dtype (coordinates of a wider dtype
    widen the computation: a float32 image at float64 coordinates is sampled in float64);
    float16/bfloat16 images are sampled in float32 and returned in their dtype; integer and bool
    images (uint8) are sampled in float32 and returned as float32, in the image's own units
    (0..255 for uint8), not rounded or clipped back to integers. Integer
    coordinates do not widen the computation.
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


def _reflect_index(i: Array, size: int) -> Array:
    """Reflect integer tap indices about the first and last pixel centres (period 2(size-1))."""
    if size == 1:
        return jnp.zeros_like(i)
    period = 2 * (size - 1)
    m = jnp.mod(i, period)
    return jnp.where(m >= size, period - m, m)


class _AxisTaps:
    """Taps along one axis: `index[k]` (in range), `weight[k]` (masked for zeros padding) and
    `dweight[k]` = d weight[k] / d coordinate."""

    def __init__(self, coord: Array, size: int, mode: str, padding: str, derivative: bool):
        if mode == "nearest":
            # round half to even, as torch's grid_sample (nearbyint)
            base, offsets = jnp.round(coord), (0,)
            weights = [jnp.ones_like(coord)]
            dweights = [jnp.zeros_like(coord)]
        else:
            base = jnp.floor(coord)
            t = coord - base
            if mode == "bilinear":
                one = jnp.ones_like(t)
                offsets, weights, dweights = (0, 1), [1 - t, t], [-one, one]
            else:
                offsets = (-1, 0, 1, 2)
                weights, dweights = _cubic_weights(t)
        base = base.astype(jnp.int32)
        self.index, self.weight, self.dweight = [], [], []
        for off, w, dw in zip(offsets, weights, dweights, strict=True):
            i = base + off
            if padding == "reflection":
                i = _reflect_index(i, size)
            elif padding == "zeros":
                inside = (i >= 0) & (i < size)
                w = jnp.where(inside, w, 0.0)
                dw = jnp.where(inside, dw, 0.0)
                i = jnp.clip(i, 0, size - 1)
            else:  # border
                i = jnp.clip(i, 0, size - 1)
            self.index.append(i)
            self.weight.append(w)
            self.dweight.append(dw if derivative else None)


def _interpolate(image: Array, x: Array, y: Array, mode: str, padding: str, derivative: bool):
    """Value (and d/dx, d/dy if `derivative`) of the interpolant of `image` (H, W, C) at (x, y).

    `padding` is "zeros", "border" or "reflection" here ("fill" is built on "zeros" by the
    caller). Shapes: x, y `S`; results `S + (C,)`. Gathers are flat-index row gathers from the
    `(H*W, C)` view, promised in bounds (every index has been clipped or reflected into range).
    """
    height, width, _ = image.shape
    flat = image.reshape(height * width, image.shape[-1])
    tx = _AxisTaps(x, width, mode, padding, derivative)
    ty = _AxisTaps(y, height, mode, padding, derivative)
    value = dvdx = dvdy = None
    for iy, wy, dwy in zip(ty.index, ty.weight, ty.dweight, strict=True):
        row_value = row_dx = None
        row_start = iy * width
        for ix, wx, dwx in zip(tx.index, tx.weight, tx.dweight, strict=True):
            tap = flat.at[row_start + ix].get(mode="promise_in_bounds")
            row_value = _acc(row_value, wx[..., None] * tap)
            if derivative:
                row_dx = _acc(row_dx, dwx[..., None] * tap)
        value = _acc(value, wy[..., None] * row_value)
        if derivative:
            dvdx = _acc(dvdx, wy[..., None] * row_dx)
            dvdy = _acc(dvdy, dwy[..., None] * row_value)
    return value, dvdx, dvdy


def _acc(total, term):
    return term if total is None else total + term


# ---------------------------------------------------------------------------------------------
# The differentiable core
# ---------------------------------------------------------------------------------------------


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4))
def _sample_core(image: Array, x: Array, y: Array, mode: str, padding: str) -> Array:
    return _interpolate(image, x, y, mode, padding, derivative=False)[0]


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def _sample_core_jvp(mode, padding, primals, tangents):
    image, x, y = primals
    t_image, t_x, t_y = tangents
    wants_xy = mode != "nearest" and not (_is_zero(t_x) and _is_zero(t_y))
    value, dvdx, dvdy = _interpolate(image, x, y, mode, padding, derivative=wants_xy)
    t_out = jnp.zeros_like(value)
    if wants_xy:
        if not _is_zero(t_x):
            t_out = t_out + dvdx * t_x[..., None]
        if not _is_zero(t_y):
            t_out = t_out + dvdy * t_y[..., None]
    if not _is_zero(t_image):
        # linear in the image: JAX transposes these gathers into a scatter-add
        t_out = t_out + _interpolate(t_image, x, y, mode, padding, derivative=False)[0]
    return value, t_out


_sample_core.defjvp(_sample_core_jvp, symbolic_zeros=True)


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
    `"reflection"` reduced modulo the period `2(W-1)`).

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
        xs = jnp.mod(xs, 2 * (width - 1)) if width > 1 else jnp.zeros_like(xs)
        ys = jnp.mod(ys, 2 * (height - 1)) if height > 1 else jnp.zeros_like(ys)
    else:
        xs = jnp.clip(xs, -_MARGIN, width - 1 + _MARGIN)
        ys = jnp.clip(ys, -_MARGIN, height - 1 + _MARGIN)

    core_padding = "zeros" if padding == "fill" else padding
    values = _sample_core(img, xs, ys, mode, core_padding)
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
    taps = _AxisTaps(coord, size, mode, "zeros", derivative=False)
    return functools.reduce(jnp.add, taps.weight)
