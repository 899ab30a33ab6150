"""Gaussian image pyramids with integer pixel centres, for coarse-to-fine refinement.

Level 0 is the image itself. Level `l + 1` is level `l` blurred by the 5-tap binomial kernel
`(1, 4, 6, 4, 1) / 16` (a Gaussian of σ ≈ 1 px, the kernel of `cv2.pyrDown`), with the border
reflected about the edge pixels (`cv2.BORDER_REFLECT_101`), and then decimated by keeping the
even rows and columns: pixel `[i, j]` of level `l + 1` is the blurred level-`l` pixel
`[2i, 2j]`. A level of size `n` has `(n + 1) // 2` pixels along that axis at the next level, as
`cv2.pyrDown`.

Coordinates. With integer pixel centres (pixel `[i, j]` at `x = j`, `y = i`) the centre of
level-`(l+1)` pixel `j` is the centre of level-`l` pixel `2j`, so a point `p` in level-0 pixels is
at `p / 2**l` in level-`l` pixels — a pure scaling, no half-pixel offset (a pyramid that averaged
2×2 blocks instead would put level-`(l+1)` pixel `j` at `2j + 1/2`). `to_level` and `from_level`
apply it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import SupportsIndex

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import ArrayLike, Float, Real, Shaped

from ._checks import as_image, check_int, check_levels, compute_dtype

__all__ = ["MIN_LEVEL_SIZE", "blur", "default_levels", "from_level", "gaussian_pyramid", "pyr_down",
           "to_level"]

# The smallest side, in pixels, that a template may have at the coarsest level of a pyramid. A
# 5-tap blur of anything smaller is mostly border, and 8 free corner coordinates need far more
# than a few dozen pixels to be well determined.
MIN_LEVEL_SIZE = 8

# The side the default number of levels aims for at the coarsest level: large enough for the
# template to keep recognisable structure, small enough that corner errors of an eighth of the
# template size shrink to a pixel or two there. 16 rather than 24 (one more level for 128 and
# 256 px): starts 8-16 px off converged more often (`bench/RESULTS.md`), the extra level's
# 16-px solve costing little.
_DEFAULT_COARSEST = 16

_BINOMIAL = (1.0, 4.0, 6.0, 4.0, 1.0)
# ... convolved with itself: two blurs in one pass. A blur with a symmetric kernel commutes with
# the reflection of the border, so the borders agree too (up to rounding).
_BINOMIAL_TWICE = (1.0, 8.0, 28.0, 56.0, 70.0, 56.0, 28.0, 8.0, 1.0)


def default_levels(height: SupportsIndex, width: SupportsIndex,
                   coarsest: SupportsIndex = _DEFAULT_COARSEST) -> int:
    """The number of pyramid levels for a template of `(height, width)` pixels.

    The largest `L` whose coarsest level keeps a side of at least `coarsest` pixels:
    `L = 1 + floor(log2(min(height, width) / coarsest))`, at least 1. With the default 16:
    32 px -> 2 levels, 64 px -> 3, 128 px -> 4, 256 px -> 5, 512 px -> 6.
    """
    side = min(check_int(height, "height"), check_int(width, "width"))
    coarsest = check_int(coarsest, "coarsest")
    if side < 2 * coarsest:
        return 1
    return 1 + int(math.floor(math.log2(side / coarsest)))


def _blur_axis(image: Array, axis: int, step: int = 1, twice: bool = False) -> Array:
    """The binomial blur along `axis`, border reflected about the edge pixel (REFLECT_101), kept
    at every `step`-th pixel (from the first): decimating here, rather than after, saves the
    pixels that would be thrown away. `twice`: the blur applied twice, in one pass.

    Without a padded copy of `image` (XLA:CPU would write one out, an extra pass over memory):
    the outputs whose taps all lie inside read `image` directly, the few at either end read it
    at reflected indices, and the three parts are joined.
    """
    n = image.shape[axis]
    if n == 1:
        return image
    if twice and n <= len(_BINOMIAL_TWICE) // 2:  # too short to reflect by 4: two passes
        return _blur_axis(_blur_axis(image, axis), axis, step)
    kernel = np.asarray(_BINOMIAL_TWICE if twice else _BINOMIAL)
    kernel = kernel / kernel.sum()
    half = len(kernel) // 2
    outputs = np.arange(0, n, step)
    # the taps of every output, reflected about the edge pixels (REFLECT_101); a side of 2
    # pixels cannot reflect by 2, so it reflects about the edge itself (`-1 -> 0`) there
    taps = outputs[:, None] + np.arange(-half, half + 1)[None, :]
    if n > half:
        taps = np.abs(taps)
        taps = np.where(taps > n - 1, 2 * (n - 1) - taps, taps)
    else:
        taps = np.where(taps < 0, -1 - taps, taps)
        taps = np.where(taps > n - 1, 2 * n - 1 - taps, taps)
    inside = np.all(taps == outputs[:, None] + np.arange(-half, half + 1)[None, :], axis=1)
    first = int(np.argmax(inside)) if inside.any() else len(outputs)
    last = len(outputs) - int(np.argmax(inside[::-1])) if inside.any() else len(outputs)

    def take(rows):  # the weighted taps of the outputs `rows` (a range), by explicit indices
        parts = [jnp.take(image, taps[rows, k], axis=axis) for k in range(len(kernel))]
        return sum(float(w) * p for w, p in zip(kernel, parts, strict=True))

    pieces = []
    if first > 0:
        pieces.append(take(slice(0, first)))
    if last > first:
        start = outputs[first] - half
        pieces.append(sum(
            float(w) * jax.lax.slice_in_dim(image, start + k, start + k + (last - first - 1) * step
                                            + 1, step, axis)
            for k, w in enumerate(kernel)))
    if last < len(outputs):
        pieces.append(take(slice(last, len(outputs))))
    return pieces[0] if len(pieces) == 1 else jnp.concatenate(pieces, axis=axis)


def blur_axes(x: Array, axes: tuple[int, int]) -> Array:
    """`blur` along the two `axes` of `x` (any other axes are batch or channel axes), in `x`'s
    dtype: for arrays that carry an image grid among other axes."""
    return _blur_axis(_blur_axis(x, axes[0]), axes[1])


def normalised(weighted: Array, total: Array) -> Array:
    """A normalised convolution's quotient: `weighted = filter(w·v)` over `total = filter(w)`
    (broadcasting), 0 where the filter weighs nothing, without 0/0 (where the window weighs
    nothing, so does the pixel itself)."""
    some = total > 0
    return jnp.where(some, weighted / jnp.where(some, total, 1.0), 0.0)


def blur(image: Shaped[ArrayLike, "H W *C"] | Sequence) -> Float[Array, "H W *C"]:
    """The pyramid's binomial blur `(1, 4, 6, 4, 1) / 16` along both axes, without decimation
    (border reflected about the edge pixels): `cv2.GaussianBlur(image, (5, 5), 0)`'s kernel.

    **Arguments:** `image`, shape `(H, W)` or `(H, W, C)`. **Returns:** the same shape.
    """
    img = jnp.asarray(as_image(image, "image"))
    dtype, out_dtype = compute_dtype(img.dtype)
    return blur_axes(img.astype(dtype), (0, 1)).astype(out_dtype)


def pyr_down(image: Shaped[ArrayLike, "H W *C"] | Sequence) -> Float[Array, "h w *C"]:
    """One pyramid step: binomial blur, then keep the even rows and columns.

    **Arguments:** `image`, shape `(H, W)` or `(H, W, C)`.

    **Returns:** shape `((H + 1) // 2, (W + 1) // 2)` (plus `C`); pixel `[i, j]` is the blurred
    input at `[2i, 2j]`, so a point `p` of the input is at `p / 2` in the output. Integer images
    are promoted to the default float dtype, float16/bfloat16 are computed in float32.
    """
    img = jnp.asarray(as_image(image, "image"))
    dtype, out_dtype = compute_dtype(img.dtype)
    return _blur_axis(_blur_axis(img.astype(dtype), 0, 2), 1, 2).astype(out_dtype)


def gaussian_pyramid(image: Shaped[ArrayLike, "H W *C"] | Sequence, levels: SupportsIndex
                     ) -> list[Array]:
    """The Gaussian pyramid `[level 0 (the image), level 1, …, level levels-1]`.

    **Arguments:**
    - `image`: shape `(H, W)` or `(H, W, C)`; `jax.vmap` for batches.
    - `levels`: the number of levels, at least 1 (`default_levels` suggests one).

    **Returns:** a list of `levels` arrays; level `l` has shape about `(H / 2**l, W / 2**l)`, and a
    level-0 point `p` lies at `to_level(p, l) = p / 2**l` in it.
    """
    levels = check_levels(levels)
    img = jnp.asarray(as_image(image, "image"))
    dtype, _ = compute_dtype(img.dtype)
    pyramid = [img.astype(dtype)]
    for _ in range(levels - 1):
        pyramid.append(pyr_down(pyramid[-1]))
    return pyramid


def prefiltered_levels(image: Shaped[ArrayLike, "H W *C"] | Sequence, levels: int) -> list[Array]:
    """`gaussian_pyramid(blur(image), levels)[1:]`, the coarser levels of the pyramid of the
    blurred image, without the blurred image itself: level 1 takes the prefilter's blur and the
    pyramid's in one decimating 9-tap pass per axis (the binomial kernel convolved with itself).
    A blur of a whole photograph at full resolution would be most of a refinement's cost outside
    its solves.

    **Arguments:** `image` `(H, W)` or `(H, W, C)`, `levels` >= 1. **Returns:** `levels - 1`
    arrays, as `gaussian_pyramid`'s levels 1 on.
    """
    levels = check_levels(levels)
    img = jnp.asarray(as_image(image, "image"))
    if levels == 1:
        return []
    dtype, _ = compute_dtype(img.dtype)
    first = _blur_axis(_blur_axis(img.astype(dtype), 0, 2, twice=True), 1, 2, twice=True)
    return [first] + gaussian_pyramid(first, levels - 1)[1:]


def to_level(points: Real[ArrayLike, "*batch 2"] | Sequence, level: int
             ) -> Float[Array, "*batch 2"]:
    """Level-0 pixel coordinates to level-`level` ones: `p / 2**level` (exact in binary)."""
    return jnp.asarray(points) * (0.5 ** level)


def from_level(points: Real[ArrayLike, "*batch 2"] | Sequence, level: int
               ) -> Float[Array, "*batch 2"]:
    """Level-`level` pixel coordinates to level-0 ones: `p * 2**level` (exact in binary)."""
    return jnp.asarray(points) * (2.0 ** level)
