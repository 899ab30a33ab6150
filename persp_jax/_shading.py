"""Shading: a smooth illumination change across the template, fitted and taken into the template.

Real views of a plane are lit unevenly: a lamp to one side, vignetting, a screen's falloff. The
image then differs from the template by a gain and a bias that vary across it, which no global
photometric invariance (ZNCC's gain and bias, the quadratic map's curve) absorbs. At the true
corners the errors are then smooth and large where the template is bright, and a robust kernel
reads them as outliers: its weights follow the shading, and the optimum moves by a fraction of a
pixel or more.

`shaded_template` fits the image values warped at corners near the result as

    v ≈ (g₀ + g₁ x + g₂ y) · t + (b₀ + b₁ x + b₂ y) + c · t²

per channel (`x`, `y` the template pixel's position, from -1 to 1 across the template) by
iteratively reweighted least squares (an occluder does not tilt the fit), and returns the
template with the fitted variation across it, `t · (1 + (g₁ x + g₂ y)/g₀) + (b₁ x + b₂ y)/g₀`:
the global gain, bias and curve stay the loss's to absorb. Where the image is shaded that way, the
corrected template matches it exactly at the true corners; where it is not, the fitted slopes
are the noise's, of the order of the noise over the square root of the pixel count.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._xla import before_reduction
from .losses import _inside, _shift_and_scale, _weighted_stats

# Fits of the global gain and bias alone (the first unweighted, each after it reweighted by the
# errors of the one before), then of the whole model; and the Geman–McClure scale of the
# weights, in units of the image values' standard deviation.
_GLOBAL_PASSES = 4
_PASSES = 2
_ROBUST_SCALE = 0.5
# The global gain `g₀` (in standard deviations of the image per standard deviation of the
# template: the ZNCC where nothing is shaded) below which nothing is corrected: at corners the
# image does not match, or a negative of the template, the fit says nothing of the shading.
_LEAST_GAIN = 0.3
# The largest relative gain slope per axis: the corrected gain `1 ± |γ₁| ± |γ₂|` stays positive.
_MOST_SLOPE = 0.45
# Ridge on the normal equations, relative to their mean diagonal: a flat template makes the gain
# and bias columns collinear.
_RIDGE = 1e-6


def _standardised(values: Array, w2: Array, total: Array) -> tuple[Array, Array, Array]:
    """`values` `(N, C)` as `(v - μ)/σ` under the weights `w2` `(N,)` (of sum `total`), with `μ`
    and `σ` `(C,)`. Formed from the values shifted and scaled to about 1
    (`losses._shift_and_scale`, constants to the derivatives): values of any finite scale
    neither cancel nor overflow, and the derivatives of the tiny ones do not underflow."""
    shift, scale = _shift_and_scale(values, w2)
    scaled = (values - shift) / scale
    mean, std = _weighted_stats(scaled, w2, total)
    return (scaled - mean) / std, mean * scale + shift, std * scale


def shaded_template(template: Array, warped: Array, mask: Array, valid: Array,
                    shape: tuple[int, int]) -> Array:
    """The template `(N, C)` with the shading of `warped` `(N, C)` taken into it (module doc).

    `mask`, `valid` `(N,)`: the template's weights and the samples' validity, in `[0, 1]`;
    `shape`: the template's `(h, w)`, `N = h·w` pixels in row-major order. The template is
    returned unchanged in a channel where the fitted global gain is under `_LEAST_GAIN`; every
    value stays finite for finite inputs, also where nothing weighs.
    """
    height, width = shape
    w2, _ = _inside(mask, valid)  # (where nothing weighs, all pixels alike)
    total = jnp.sum(before_reduction(w2))
    t, t_mean, t_std = _standardised(template, w2, total)
    v, _, _ = _standardised(warped, w2, total)
    ys, xs = np.meshgrid(np.linspace(-1.0, 1.0, height), np.linspace(-1.0, 1.0, width),
                         indexing="ij")
    x = jnp.asarray(xs.reshape(-1, 1), t.dtype)
    y = jnp.asarray(ys.reshape(-1, 1), t.dtype)
    one = jnp.ones_like(t)
    # (the last column, the template's square, takes a tone curve of the image, which the
    # quadratic map absorbs; left out, the curve's misfit would pass for slopes wherever the
    # template's brightness varies across it)
    basis = jnp.stack([t, t * x, t * y, one, one * x, one * y, jnp.square(t)],
                      axis=-1)  # (N, C, 7)
    columns_count = basis.shape[-1]

    def fit(pixel_w2, columns):  # weighted least squares per channel on `columns`: (C, 7)
        weighted = pixel_w2[:, :, None] * basis * columns
        normal = jnp.einsum("ncj,nck->cjk", weighted, basis * columns,
                            precision=jax.lax.Precision.HIGHEST)
        rhs = jnp.einsum("ncj,nc->cj", weighted, v, precision=jax.lax.Precision.HIGHEST)
        # (a column left out is a zero row and column: the ridge gives it a coefficient 0)
        ridge = (_RIDGE * jnp.trace(normal, axis1=-2, axis2=-1)[:, None, None] / columns_count
                 + 1e-30)
        eye = jnp.eye(columns_count, dtype=normal.dtype)
        return jnp.linalg.solve(normal + ridge * eye, rhs[..., None])[..., 0]

    # the global gain and bias first, until the weights single an occluder out; then the slopes
    # and the curve with them: fitted together from the start, the slopes can dim the gain
    # over an occluder, which then misfits its neighbours too, and the weights settle on that
    global_columns = jnp.asarray([1, 0, 0, 1, 0, 0, 0], t.dtype)

    def reweight(i, coefficients):  # Geman–McClure's IRLS weights of the last fit's errors
        error = v - jnp.einsum("ncj,cj->nc", basis, coefficients)
        factor = 1.0 / jnp.square(1.0 + jnp.square(error / _ROBUST_SCALE))
        columns = jnp.where(i < _GLOBAL_PASSES - 1, global_columns, 1.0)
        return fit(w2[:, None] * jax.lax.stop_gradient(factor), columns)

    coefficients = jax.lax.fori_loop(
        0, _GLOBAL_PASSES + _PASSES - 1, reweight,
        fit(jnp.broadcast_to(w2[:, None], t.shape), global_columns))
    gain = coefficients[:, 0]
    ok = jnp.isfinite(coefficients).all(axis=-1) & (gain > _LEAST_GAIN)
    safe_gain = jnp.where(ok, gain, 1.0)
    relative = jnp.where(ok[:, None], jnp.concatenate([coefficients[:, 1:3],
                                                       coefficients[:, 4:6]], -1)
                         / safe_gain[:, None], 0.0)  # (C, 4): gain and bias slopes
    slopes = jnp.clip(relative[:, :2], -_MOST_SLOPE, _MOST_SLOPE)
    offsets = relative[:, 2:]
    shaded = (t * (1.0 + slopes[:, 0] * x + slopes[:, 1] * y)
              + offsets[:, 0] * x + offsets[:, 1] * y)
    return shaded * t_std + t_mean
