"""Perspective warping of images through homographies, and rectification of quads.

`warp_perspective(image, H, out_shape)` gives `out[y, x] = image sampled at H⁻¹(x, y)`, with integer
pixel centres: the numbers of `cv2.warpPerspective` (without `WARP_INVERSE_MAP`, up to OpenCV's
1/32-px fixed-point rounding) and of `kornia.geometry.transform.warp_perspective(...,
align_corners=True)`. `rectify(image, quad, out_shape)` maps a quad of the image onto the whole
output.

The inverse map is applied as `adj(H)`, the adjugate (no inversion, defined for every `H`),
evaluated per output pixel from the nine entries: no per-pixel matrices. Sampling, and all
derivatives through it, are `sampling.sample`'s.

**Points behind the camera.** Each output pixel `q = (x, y, 1)` has one source point: with
`p̃ = adj(H) q` and `w(q) = p̃₃`, it is `p = (p̃₁/w, p̃₂/w)`, and `H (p, 1) = (det H / w(q)) q`.
The source plane's horizon, the line `(H (u, v, 1))₃ = 0` that `H` sends to infinity, splits the
source plane in two; the source points on one side are in front of the camera, those on the
other behind it, seen mirrored beyond the output's horizon (the "wrap-around" of a plain divide,
which OpenCV and kornia sample). Which side is in front cannot be read from the sign of `H`: a
homography is defined up to scale, `H` and `-H` are the same map, and a matrix normalised to
`H[2, 2] = 1` puts the source origin in front whether it is or not. So the convention here is
that the side in front is the side that more output pixels see inside the image (the
rectangle of source pixel centres): in terms of the output, the pixels with
`sign(w(q)) = s` are in front, `s = ±1` chosen by the count; for a source point `p`, it is in
front when `(H (p, 1))₃` has the sign `s · sign(det H)`. Ties go to the side more output pixels
see at all, then to `s = +1`. The counts are taken in closed form, row by row (a pixel exactly on
the image's border may count on either side, which can only decide a near-tie).

This never blanks a valid warp: when every output pixel that sees the image sees it from one side
(the cases where OpenCV and kornia show no mirrored copy), all of them are sampled, whatever the
sign of `H` and wherever the image's centre lands. When both sides are in view, the side seen
more is sampled and the other masked; `behind_camera="sample"` samples every pixel, as OpenCV
does.
`rectify` follows the same rule, under which the quad is always in front for a convex quad (the
whole output sees it from one side). Pixels with `|w|` within rounding of 0 are invalid. If
`det H = 0` or `H` has a NaN or Inf entry (e.g. the zero matrix that synthesis returns for a
degenerate quad), every output pixel is invalid; the output is then the padding's "nothing"
value (0, or `fill_value`), finite, with zero gradient. `H` is rescaled to unit size first (a
constant, so gradients are exact), so a huge or tiny finite scale of `H` changes nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, SupportsIndex, get_args

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import ArrayLike, Bool, Float, Real, Shaped

from ._checks import (
    as_image,
    as_matrix3,
    as_points,
    broadcast_batch,
    check_bool,
    check_choice,
    check_out_shape,
    check_warp_memory,
)
from .sampling import MODES, PADDINGS, Mode, Padding, image_is_finite, sample, sampling_dtypes
from .synthesis import adjugate, quad_to_quad, template_corners

__all__ = ["BEHIND_CAMERA", "rectify", "warp_perspective"]

BehindCamera = Literal["mask", "sample"]
BEHIND_CAMERA: tuple[str, ...] = get_args(BehindCamera)

# `(H, W)` or `(..., H, W, C)`: an array of rank >= 3 always ends in a channel axis
Image = Shaped[ArrayLike, "H W"] | Shaped[ArrayLike, "*#batch H W C"] | Sequence
# shape `broadcast(batch) + out_shape (+ (C,))`: jaxtyping allows one variadic dim per string
Warped = Float[Array, "..."]


def _backproject(h: Array, source_shape: tuple[int, int], out_shape: tuple[int, int],
                 behind_camera: str, dtype) -> tuple[Array, Array]:
    """Source coordinates `(u, v)` of every output pixel, shape `out_shape`; +Inf where invalid.

    `h` is one `(3, 3)` matrix; `source_shape` the `(height, width)` of the image sampled. The
    back-projection `adj(H) q` of an output pixel `q` has third entry `w(q)`; the pixels with
    `w > 0` and those with `w < 0` see the two sides of the source plane's horizon, and the side
    counted as in front is the one that more output pixels see inside the source image (ties:
    the one more output pixels see at all; then `w > 0`). With `behind_camera="sample"` both
    sides are sampled. `det H = 0` or `|w|` within rounding of 0 are invalid. The infinities
    are constants put in by `where` (never produced by arithmetic), so they carry no gradient;
    `sample` reads non-finite coordinates as invalid. (Inf, not NaN, so that `jax_debug_nans`
    stays quiet.)
    """
    # H and adj(H) are homogeneous: their scales change no coordinate, so constant rescalings to
    # unit size (which keep adj(H) from overflowing, the validity threshold and the derivative
    # 1/w² in range) leave every gradient exact. An H with a NaN/Inf entry, the zero matrix, or
    # det H = 0 becomes the zero map: all pixels invalid, finite, zero gradient (double where:
    # the cotangent of a NaN entry is a selected zero, never 0·NaN).
    h_scale = jax.lax.stop_gradient(jnp.max(jnp.abs(h)))
    h_ok = jnp.isfinite(h_scale) & (h_scale > 0)
    h = jnp.where(h_ok, h, 0.0) / jnp.where(h_ok, h_scale, 1.0)
    adj = adjugate(h)
    det = h[0, 0] * adj[0, 0] + h[0, 1] * adj[1, 0] + h[0, 2] * adj[2, 0]
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(adj)))
    usable = jax.lax.stop_gradient((scale > 0) & (det != 0))
    m = jnp.where(usable, adj, 0.0) / jnp.where(usable, scale, 1.0)
    height, width = out_shape
    x = jnp.arange(width, dtype=dtype)[None, :]
    y = jnp.arange(height, dtype=dtype)[:, None]
    wx, wy, wz = m[2, 0] * x, m[2, 1] * y, m[2, 2]
    w = wx + wy + wz
    tol = jnp.finfo(dtype).eps * (jnp.abs(wx) + jnp.abs(wy) + jnp.abs(wz))
    positive, negative = w > tol, w < -tol
    # double where: no 1/0 in the value or the gradient. One reciprocal rather than two divides:
    # XLA:CPU materialises each divide of the map in its own pass instead of fusing it into the
    # sampling loop
    r = 1 / jnp.where(positive | negative, w, 1.0)
    u = (m[0, 0] * x + m[0, 1] * y + m[0, 2]) * r
    v = (m[1, 0] * x + m[1, 1] * y + m[1, 2]) * r
    if behind_camera == "sample":
        valid = positive | negative
    else:
        valid = jnp.where(_front_is_positive(m, source_shape, out_shape), positive, negative)
    return jnp.where(valid, u, jnp.inf), jnp.where(valid, v, jnp.inf)


def _front_is_positive(m: Array, source_shape: tuple[int, int],
                       out_shape: tuple[int, int]) -> Array:
    """Whether the output pixels with `w > 0` (rather than `w < 0`) are in front, for the
    normalised `m ∝ adj(H)`: the side with more output pixels whose source point is inside the
    image (ties: more output pixels at all; then `w > 0`).

    Counted row by row in closed form, not pixel by pixel (a pass over the output would cost as
    much as a third of the warp): along output row `y`, `w`, `w·u` and `w·v` are linear in `x`, so
    on the side `s·w > 0` the conditions `0 <= u <= W-1`, `0 <= v <= H-1` are five linear
    inequalities in `x`, whose solutions are an interval; its integers in `[0, w_out - 1]` are the
    row's count. Pixels exactly on an interval's end may be counted on either side: this only
    decides near-ties.
    """
    src_height, src_width = source_shape
    out_height, out_width = out_shape
    m = jax.lax.stop_gradient(m)
    y = jnp.arange(out_height, dtype=m.dtype)
    a, b = m[2, 0], m[2, 1] * y + m[2, 2]  # w = a x + b along row y
    c, d = m[0, 0], m[0, 1] * y + m[0, 2]  # w u = c x + d
    e, f = m[1, 0], m[1, 1] * y + m[1, 2]  # w v = e x + f
    width_u, width_v = src_width - 1, src_height - 1
    inside = [(c, d), (width_u * a - c, width_u * b - d),
              (e, f), (width_v * a - e, width_v * b - f)]

    def count(constraints):
        """Integers x in [0, out_width - 1], summed over rows, with α x + β >= 0 for all."""
        lo, hi = jnp.zeros_like(y), jnp.full_like(y, out_width - 1)
        for alpha, beta in constraints:
            alpha = jnp.broadcast_to(alpha, y.shape)
            safe = jnp.where(alpha != 0, alpha, 1.0)  # double where: no x/0
            root = -beta / safe
            lo = jnp.where(alpha > 0, jnp.maximum(lo, root), lo)
            hi = jnp.where(alpha < 0, jnp.minimum(hi, root), hi)
            hi = jnp.where((alpha == 0) & (beta < 0), -1.0, hi)  # no x at all
        return jnp.sum(jnp.maximum(jnp.floor(hi) - jnp.ceil(lo) + 1, 0.0))

    def flipped(constraints):
        return [(-alpha, -beta) for alpha, beta in constraints]

    front = [(a, b)]
    in_pos, in_neg = count(front + inside), count(flipped(front + inside))
    all_pos, all_neg = count(front), count(flipped(front))
    return (in_pos > in_neg) | ((in_pos == in_neg) & (all_pos >= all_neg))


def _broadcast_vmap(fn, batch: tuple[int, ...], *args: Array):
    """Apply `fn` (written for unbatched args) over the broadcast `batch`, with one `vmap` per
    batch axis: an argument whose axis has size 1 is passed unbatched (`in_axes=None`), so a single
    image warped by many homographies is never copied. Every arg has `len(batch)` leading axes."""
    if not batch:
        return fn(*args)
    in_axes = []
    squeezed = []
    for a in args:
        if a.shape[0] == batch[0]:
            in_axes.append(0)
            squeezed.append(a)
        else:  # size 1, broadcast
            in_axes.append(None)
            squeezed.append(a[0])
    inner = lambda *xs: _broadcast_vmap(fn, batch[1:], *xs)  # noqa: E731
    return jax.vmap(inner, in_axes=tuple(in_axes))(*squeezed)


def _warp(img, h, out_shape, channels_axis, mode, padding, fill_value, behind_camera,
          return_mask):
    """The shared body of `warp_perspective` and `rectify`, after the argument checks."""
    out_shape = check_out_shape(out_shape)
    check_choice(mode, "mode", MODES)
    check_choice(padding, "padding", PADDINGS)
    check_bool(return_mask, "return_mask")
    check_choice(behind_camera, "behind_camera", BEHIND_CAMERA)
    spatial = 3 if channels_axis else 2
    image_batch = img.shape[: img.ndim - spatial]
    h_batch = h.shape[:-2]
    batch = broadcast_batch("image", image_batch, "H", h_batch)
    compute, _ = sampling_dtypes(img.dtype, h.dtype)
    check_warp_memory(out_shape, batch, img.shape[-1] if channels_axis else 1, mode, compute,
                      isinstance(img, jax.core.Tracer) or isinstance(h, jax.core.Tracer))
    h = h.astype(compute)
    source_shape = img.shape[img.ndim - spatial:][:2]

    n = len(batch)
    img = img.reshape((1,) * (n - len(image_batch)) + img.shape)
    h = h.reshape((1,) * (n - len(h_batch)) + h.shape)

    # one predicate for the whole batch, outside the vmap: a batched one would run both of
    # `sample`'s paths (with and without the guards for non-finite pixels)
    finite = image_is_finite(img)

    def one(image, hom):
        u, v = _backproject(hom, source_shape, out_shape, behind_camera, compute)
        return sample(image, u, v, mode=mode, padding=padding, fill_value=fill_value,
                      image_finite=finite)

    out, valid = _broadcast_vmap(one, batch, img, h)
    return (out, valid) if return_mask else out


def warp_perspective(
    image: Image,
    H: Real[ArrayLike, "*#batch 3 3"] | Sequence,
    out_shape: tuple[SupportsIndex, SupportsIndex],
    *,
    mode: Mode = "bilinear",
    padding: Padding = "zeros",
    fill_value: Real[ArrayLike, ""] | Real[ArrayLike, " C"] | Sequence = 0.0,
    behind_camera: BehindCamera = "mask",
    return_mask: bool | np.bool_ = False,
) -> Warped | tuple[Warped, Bool[Array, "*#batch h w"]]:
    """Warp `image` by the homography `H`: `out[y, x] = image sampled at H⁻¹(x, y)`.

    `H` maps source pixel coordinates to output pixel coordinates (the matrix of
    `quad_to_quad(src_corners, dst_corners)`, `cv2.getPerspectiveTransform`); pixel centres are
    integers. The numbers are those of `kornia.geometry.transform.warp_perspective(image, H,
    out_shape, align_corners=True)` and of an exact bilinear reference, and those of
    `cv2.warpPerspective` up to its 1/32-px fixed-point rounding — except for the pixels that
    see the source plane from behind the camera, which are masked (see the module docstring,
    and `behind_camera`).

    **Arguments:**

    - `image`: `(H, W)` — one single-channel image — or `(..., H, W, C)`, channels last, with
      leading batch dims: an image of rank 3 or more always has a trailing channel axis (give a
      batch of grayscale images a channel axis of size 1). float32/float64 are kept,
      float16/bfloat16 are sampled in float32 and returned in their dtype; integer images
      (uint8) are sampled in float32 and returned as float32 in their own units (0..255), not
      rounded.
    - `H`: shape `(..., 3, 3)`; its batch dims broadcast against the image's.
    - `out_shape`: `(height, width)` of the output, two positive Python ints.
    - `mode`: `"bilinear"`, `"nearest"` or `"bicubic"` (a = -0.75, as OpenCV and torch).
    - `padding`: `"zeros"`, `"border"`, `"reflection"` or `"fill"`, as in `sampling.sample`.
    - `fill_value`: for `"fill"`: a scalar or one value per channel.
    - `behind_camera`: `"mask"` (default): output pixels whose source point is behind the camera
      are invalid (the padding's "nothing" value). The side of the source plane in front is the
      one that more output pixels see inside the image, so every pixel is sampled whenever all
      of the image in view is on one side of the horizon; `"sample"`: sample those pixels too
      (the mirrored copy beyond the horizon), as OpenCV and kornia do.
    - `return_mask`: also return the validity mask.

    **Returns:** `out`, shape `broadcast(batch) + out_shape (+ (C,))`; with `return_mask`, also
    `mask`, bool, shape `broadcast(batch) + out_shape`: the pixel's pre-image is in front (or
    `behind_camera="sample"`) and inside the rectangle of source pixel centres,
    `[0, W-1] × [0, H-1]`.

    Differentiable w.r.t. `image` and `H` (so w.r.t. corners through `quad_to_quad`), in forward
    and reverse mode, under `jit` and `vmap`; gradients are never NaN (see `sampling.sample`):
    an `H` with a NaN or Inf entry gives an all-invalid output and a zero gradient.
    Differentiating w.r.t. `H` alone does no scatter into the image.

    **Raises** at trace time: `ValueError` for an image of rank < 2 or without pixels, `H` not
    `(..., 3, 3)`, batch dims that do not broadcast, a bad `out_shape`, `mode` or `padding`;
    `TypeError` for non-numeric input (strings, `None`, ragged lists, complex dtypes).
    `ValueError` also for an `out_shape` whose warp would need more memory than the default
    device has (estimated from the output size, channels, mode and dtype: output, mask and the
    sampler's intermediates, which run op by op are several times those of a `jit`-compiled
    warp). The environment variable `PERSP_JAX_MAX_BYTES` sets that limit instead: a number of
    bytes (`4e9`), or `inf` to switch the check off.
    """
    img = jnp.asarray(as_image(image, "image", batched=True))
    h = as_matrix3(H, "H")
    return _warp(img, h, out_shape, img.ndim >= 3, mode, padding, fill_value, behind_camera,
                 return_mask)


def rectify(
    image: Image,
    quad: Real[ArrayLike, "*#batch 4 2"] | Sequence,
    out_shape: tuple[SupportsIndex, SupportsIndex],
    **warp_kwargs,
) -> Warped | tuple[Warped, Bool[Array, "*#batch h w"]]:
    """Map the quad `quad` of `image` onto the whole `(h, w)` output.

    Corner `k` of `quad` (top-left, top-right, bottom-right, bottom-left, as `(x, y)` pixel
    coordinates of `image`) goes to corner `k` of the output, at the pixel centres
    `(0, 0), (w-1, 0), (w-1, h-1), (0, h-1)` (`template_corners`). This is
    `warp_perspective(image, quad_to_quad(quad, template_corners(out_shape)), out_shape)`: the
    whole output sees a convex quad from one side of the horizon, so it is never masked as
    behind the camera. A degenerate quad gives an all-invalid output (zero matrix, see the module
    docstring).

    **Arguments:** `image` as in `warp_perspective`; `quad`, shape `(..., 4, 2)`, batch dims
    broadcasting against the image's; `out_shape` `(h, w)`; `warp_kwargs`: `mode`, `padding`,
    `fill_value`, `behind_camera`, `return_mask` of `warp_perspective`.

    **Returns:** as `warp_perspective`. Differentiable w.r.t. `image` and `quad`. **Raises** as
    `warp_perspective` (including its memory limit, `PERSP_JAX_MAX_BYTES`).
    """
    unknown = set(warp_kwargs) - {"mode", "padding", "fill_value", "behind_camera", "return_mask"}
    if unknown:
        raise TypeError(f"rectify() got unexpected keyword arguments {sorted(unknown)}")
    img = jnp.asarray(as_image(image, "image", batched=True))
    q = as_points(quad, "quad", 4)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(sampling_dtypes(img.dtype)[0])
    h = quad_to_quad(q, template_corners(out_shape, q.dtype))
    options = {"mode": "bilinear", "padding": "zeros", "fill_value": 0.0,
               "behind_camera": "mask", "return_mask": False}
    options.update(warp_kwargs)
    return _warp(img, h, out_shape, img.ndim >= 3, **options)

