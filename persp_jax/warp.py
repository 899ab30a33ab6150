"""Perspective warping of images through homographies, and rectification of quads.

`warp_perspective(image, H, out_shape)` gives `out[y, x] = image sampled at H⁻¹(x, y)`, with integer
pixel centres: the numbers of `cv2.warpPerspective` (without `WARP_INVERSE_MAP`, up to OpenCV's
1/32-px fixed-point rounding) and of `kornia.geometry.transform.warp_perspective(...,
align_corners=True)`. `rectify(image, quad, out_shape)` maps a quad of the image onto the whole
output.

The inverse map is applied as `adj(H)`, the adjugate (no inversion, defined for every `H`),
evaluated per output pixel from the nine entries: no per-pixel matrices. Sampling, and all
derivatives through it, are `sampling.sample`'s.

**Points behind the camera.** A homography is a projective map: output pixels beyond the image of
the source's line at infinity have pre-images on the far side of the source plane, where a plain
divide "wraps around" and samples the image a second time, mirrored (OpenCV and kornia do this).
Here such pixels are invalid. The source side that counts as in front is the side of a reference
point — the source image's centre for `warp_perspective`, the quad's centroid for `rectify` — so
that `H` and `-H` warp the same way: an output pixel `q` is valid when its pre-image `p` satisfies
`sign((H p)₃) = sign((H c)₃)` for the reference point `c`. If `(H c)₃ = 0` or `det H = 0` (e.g. the
zero matrix that synthesis returns for a degenerate quad), every output pixel is invalid; the output
is then the padding's "nothing" value (0, or `fill_value`), finite, with zero gradient.
"""

from __future__ import annotations

import operator

import jax
import jax.numpy as jnp
from jax import Array
from jaxtyping import ArrayLike, Bool, Float, Real, Shaped

from ._checks import as_matrix3, as_points, broadcast_batch, check_choice
from .sampling import MODES, PADDINGS, Mode, Padding, sample, sampling_dtypes
from .synthesis import adjugate, quad_to_quad

__all__ = ["rectify", "template_corners", "warp_perspective"]

# `(H, W)` or `(..., H, W, C)`: an array of rank >= 3 always ends in a channel axis
Image = Shaped[ArrayLike, "H W"] | Shaped[ArrayLike, "*#batch H W C"]
# shape `broadcast(batch) + out_shape (+ (C,))`: jaxtyping allows one variadic dim per string
Warped = Float[Array, "..."]


def _check_out_shape(out_shape) -> tuple[int, int]:
    try:
        dims = tuple(out_shape)
        ok = len(dims) == 2 and all(
            not isinstance(d, bool) and operator.index(d) > 0 for d in dims
        )
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(
            f"`out_shape` must be two positive ints (height, width), got {out_shape!r}"
        )
    return int(dims[0]), int(dims[1])


def _check_image(image) -> Array:
    img = jnp.asarray(image)
    if img.ndim < 2:
        raise ValueError(
            f"`image` must have shape (..., H, W) or (..., H, W, C), got shape {img.shape}"
        )
    if not (jnp.issubdtype(img.dtype, jnp.floating) or jnp.issubdtype(img.dtype, jnp.integer)
            or img.dtype == jnp.bool_):
        raise TypeError(f"`image` must be a real floating or integer array, got dtype {img.dtype}")
    return img


def template_corners(out_shape: tuple[int, int], dtype=float) -> Float[Array, "4 2"]:
    """The corners of an `(h, w)` template at pixel centres: `(0,0), (w-1,0), (w-1,h-1), (0,h-1)`.

    **Returns:** shape `(4, 2)`, `(x, y)` points, in `dtype`.
    """
    h, w = _check_out_shape(out_shape)
    return jnp.asarray([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype)


def _backproject(h: Array, front: Array, out_shape: tuple[int, int], dtype) -> tuple[Array, Array]:
    """Source coordinates `(u, v)` of every output pixel, shape `out_shape`; +Inf where invalid.

    `h` is one `(3, 3)` matrix and `front` one `(2,)` source point on the side counted as in
    front. The infinities are constants put in by `where` (never produced by arithmetic), so they
    carry no gradient; `sample` reads non-finite coordinates as invalid. (Inf, not NaN, so that
    `jax_debug_nans` stays quiet.)
    """
    adj = adjugate(h)
    # Orientation: (H p)_3 at the front point, times det H, fixes which sign of the back-projected
    # w means "in front" (adj(H) q = det(H) / (H p)_3 · p for q ∝ H p).
    det = h[0, 0] * adj[0, 0] + h[0, 1] * adj[1, 0] + h[0, 2] * adj[2, 0]
    lam = h[2, 0] * front[0] + h[2, 1] * front[1] + h[2, 2]
    orientation = jax.lax.stop_gradient(jnp.sign(det) * jnp.sign(lam))
    # adj(H) is homogeneous: its scale changes no coordinate, so a constant rescaling to unit size
    # (which keeps the validity threshold and the derivative 1/w² in range) leaves every gradient
    # exact.
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(adj)))
    m = adj * (orientation / jnp.where(scale > 0, scale, 1.0))
    height, width = out_shape
    x = jnp.arange(width, dtype=dtype)[None, :]
    y = jnp.arange(height, dtype=dtype)[:, None]
    wx, wy, wz = m[2, 0] * x, m[2, 1] * y, m[2, 2]
    w = wx + wy + wz
    in_front = w > jnp.finfo(dtype).eps * (jnp.abs(wx) + jnp.abs(wy) + jnp.abs(wz))
    # double where: no 1/0 in the value or the gradient. One reciprocal rather than two divides:
    # XLA:CPU materialises each divide of the map in its own pass instead of fusing it into the
    # sampling loop
    r = 1 / jnp.where(in_front, w, 1.0)
    u = (m[0, 0] * x + m[0, 1] * y + m[0, 2]) * r
    v = (m[1, 0] * x + m[1, 1] * y + m[1, 2]) * r
    return jnp.where(in_front, u, jnp.inf), jnp.where(in_front, v, jnp.inf)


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


def _warp(img, h, front, out_shape, channels_axis, mode, padding, fill_value, return_mask):
    """The shared body of `warp_perspective` and `rectify`, after the argument checks."""
    out_shape = _check_out_shape(out_shape)
    check_choice(mode, "mode", MODES)
    check_choice(padding, "padding", PADDINGS)
    spatial = 3 if channels_axis else 2
    image_batch = img.shape[: img.ndim - spatial]
    h_batch = h.shape[:-2]
    batch = broadcast_batch("image", image_batch, "H", h_batch)
    compute, _ = sampling_dtypes(img.dtype, h.dtype)
    h = h.astype(compute)
    # not broadcast to the batch: size-1 axes go to vmap unbatched, and under explicit sharding
    # a broadcast constant would be an unsharded batch axis beside the sharded ones
    front = front.astype(compute)

    def one(image, hom, fr):
        u, v = _backproject(hom, fr, out_shape, compute)
        return sample(image, u, v, mode=mode, padding=padding, fill_value=fill_value)

    n = len(batch)
    img = img.reshape((1,) * (n - len(image_batch)) + img.shape)
    h = h.reshape((1,) * (n - len(h_batch)) + h.shape)
    front = front.reshape((1,) * (n - (front.ndim - 1)) + front.shape)
    out, valid = _broadcast_vmap(one, batch, img, h, front)
    return (out, valid) if return_mask else out


def warp_perspective(
    image: Image,
    H: Real[ArrayLike, "*#batch 3 3"],
    out_shape: tuple[int, int],
    *,
    mode: Mode = "bilinear",
    padding: Padding = "zeros",
    fill_value: Real[ArrayLike, ""] | Real[ArrayLike, " C"] = 0.0,
    return_mask: bool = False,
) -> Warped | tuple[Warped, Bool[Array, "*#batch h w"]]:
    """Warp `image` by the homography `H`: `out[y, x] = image sampled at H⁻¹(x, y)`.

    `H` maps source pixel coordinates to output pixel coordinates (the matrix of
    `quad_to_quad(src_corners, dst_corners)`, `cv2.getPerspectiveTransform`); pixel centres are
    integers. The numbers are those of `kornia.geometry.transform.warp_perspective(image, H,
    out_shape, align_corners=True)` and of an exact bilinear reference, and those of
    `cv2.warpPerspective` up to its 1/32-px fixed-point rounding — except beyond the horizon,
    which is invalid here (see the module docstring).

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
    - `return_mask`: also return the validity mask.

    **Returns:** `out`, shape `broadcast(batch) + out_shape (+ (C,))`; with `return_mask`, also
    `mask`, bool, shape `broadcast(batch) + out_shape`: the pixel's pre-image is in front (see
    above) and inside the rectangle of source pixel centres, `[0, W-1] × [0, H-1]`.

    Differentiable w.r.t. `image` and `H` (so w.r.t. corners through `quad_to_quad`), in forward
    and reverse mode, under `jit` and `vmap`; gradients are never NaN (see `sampling.sample`).
    Differentiating w.r.t. `H` alone does no scatter into the image.

    **Raises** at trace time: `ValueError` for an image of rank < 2, `H` not `(..., 3, 3)`,
    batch dims that do not broadcast, a bad `out_shape`, `mode` or `padding`; `TypeError` for
    non-numeric input.
    """
    img = _check_image(image)
    h = as_matrix3(H, "H")
    height, width = img.shape[-3:-1] if img.ndim >= 3 else img.shape
    front = jnp.asarray([(width - 1) / 2, (height - 1) / 2])
    return _warp(img, h, front, out_shape, img.ndim >= 3, mode, padding, fill_value, return_mask)


def rectify(
    image: Image,
    quad: Real[ArrayLike, "*#batch 4 2"],
    out_shape: tuple[int, int],
    **warp_kwargs,
) -> Warped | tuple[Warped, Bool[Array, "*#batch h w"]]:
    """Map the quad `quad` of `image` onto the whole `(h, w)` output.

    Corner `k` of `quad` (top-left, top-right, bottom-right, bottom-left, as `(x, y)` pixel
    coordinates of `image`) goes to corner `k` of the output, at the pixel centres
    `(0, 0), (w-1, 0), (w-1, h-1), (0, h-1)` (`template_corners`). This is
    `warp_perspective(image, quad_to_quad(quad, template_corners(out_shape)), out_shape)`, except
    that the quad's centroid (not the image centre) decides which side of the source plane is in
    front. A degenerate quad gives an all-invalid output (zero matrix, see the module docstring).

    **Arguments:** `image` as in `warp_perspective`; `quad`, shape `(..., 4, 2)`, batch dims
    broadcasting against the image's; `out_shape` `(h, w)`; `warp_kwargs`: `mode`, `padding`,
    `fill_value`, `return_mask` of `warp_perspective`.

    **Returns:** as `warp_perspective`. Differentiable w.r.t. `image` and `quad`.
    """
    unknown = set(warp_kwargs) - {"mode", "padding", "fill_value", "return_mask"}
    if unknown:
        raise TypeError(f"rectify() got unexpected keyword arguments {sorted(unknown)}")
    img = _check_image(image)
    q = as_points(quad, "quad", 4)
    if not jnp.issubdtype(q.dtype, jnp.floating):
        q = q.astype(sampling_dtypes(img.dtype)[0])
    h = quad_to_quad(q, template_corners(out_shape, q.dtype))
    front = jnp.mean(q, axis=-2)
    options = {"mode": "bilinear", "padding": "zeros", "fill_value": 0.0, "return_mask": False}
    options.update(warp_kwargs)
    return _warp(img, h, front, out_shape, img.ndim >= 3, **options)

