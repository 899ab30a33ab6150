"""Photometric losses for corner refinement, written as least-squares residual vectors.

Every loss here compares template values `t` with the image values `v` sampled where the template
pixels land, pixel by pixel, under per-pixel weights `m_i = mask_i · valid_i` in `[0, 1]` (the
template mask times a smooth validity ramp that is 0 for samples outside the image). It returns
residuals `r` whose sum of squares is `K` times the loss, `K = Σ mask_i²` (the template's own
weight), so that a least-squares solver (Levenberg–Marquardt) can use them directly:

    loss = Σ r² / K = Σ_i m_i² ψ(e_i)² / max(Σ_i m_i², 1) / C

a weighted mean over the pixels that are inside the image, with errors `e` in units of the
template's standard deviation, so the loss is dimensionless (the same for 0..1 and 0..255 images)
and `Σ r²` grows with the template's size as a Gauss–Newton solver expects. Normalising by the
weight inside the image means a warp cannot lower the loss by pushing pixels out of the image, and
the `max(·, 1)` keeps a template wholly outside finite (residuals 0).

- `loss="ssd"`: `e = (v - t) / σ_t` (sum of squared differences; `σ_t` is the template's
  standard deviation under its mask, a constant).
- `loss="zncc"`: `e = (v - μ_v)/σ_v - (t - μ_t)/σ_t`, weighted means and standard deviations per
  channel; then `loss = 2 (1 - ZNCC)`. Invariant to a gain and bias change of the image, as
  OpenCV's ECC criterion.
- `robust=None | "charbonnier" | "huber"`: `ψ` turns the squared error into a robust penalty
  `2ρ(e)` (`ψ(e) = sign(e) sqrt(2ρ(e))`), linear rather than quadratic beyond the scale `ε`, so
  occluded pixels pull far less; `ε = robust_scale` (errors are in units of σ).
  Charbonnier, `ρ(e) = ε² (sqrt(1 + (e/ε)²) - 1)`, is smooth everywhere; Huber is `e²/2` inside
  `ε`, `ε(|e| - ε/2)` outside.
"""

from __future__ import annotations

from typing import Literal, get_args

import jax
import jax.numpy as jnp
from jax import Array
from jaxtyping import ArrayLike, Float, Real

from ._checks import check_choice
from ._xla import before_reduction

__all__ = ["LOSSES", "ROBUST", "Loss", "Robust", "photometric_residuals", "pixel_residuals",
           "residual_statistics", "robust_residual", "statistics_use_values", "template_statistics"]

Loss = Literal["ssd", "zncc"]
Robust = Literal["charbonnier", "huber"]
LOSSES: tuple[str, ...] = get_args(Loss)
ROBUST: tuple[str | None, ...] = (None, *get_args(Robust))

# A standard deviation never counts as smaller than this fraction of the root mean square of the
# values (nor than the absolute floor below): a flat or empty patch gets finite normalised errors.
_STD_REL_FLOOR = 1e-6
_STD_ABS_FLOOR = 1e-12


def robust_residual(e: Array, kind: Robust | None, scale: Array | float) -> Array:
    """`ψ(e) = e · sqrt(2ρ(e) / e²)`, written so that it is smooth and finite at `e = 0`.

    **Arguments:** `e` errors (any shape); `kind` one of `ROBUST`; `scale` the robust scale `ε`
    (positive, broadcastable). **Returns:** `ψ(e)`, same shape; `ψ(e) ≈ e` for `|e| << ε`.
    """
    check_choice(kind, "robust", ROBUST)
    if kind is None:
        return e
    if kind == "charbonnier":
        # 2ρ/e² = 2 / (1 + sqrt(1 + s)), s = (e/ε)²: no division by e anywhere
        s = jnp.square(e / scale)
        return e * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + s)))
    # huber: 2ρ/e² = 1 inside, (2ε|e| - ε²)/e² outside (there e² > ε² > 0: double where)
    a = jnp.abs(e)
    outside = a > scale
    e2 = jnp.where(outside, jnp.square(e), 1.0)
    factor = jnp.where(outside, (2.0 * scale * a - jnp.square(scale)) / e2, 1.0)
    return e * jnp.sqrt(factor)


def _weighted_stats(values: ArrayLike, w2: ArrayLike, total: ArrayLike, shift: ArrayLike
                    ) -> tuple[Array, Array]:
    """Weighted mean and standard deviation per channel: values `(N, C)`, weights `(N,)`.

    From the moments of `values - shift` (a constant near the mean, against cancellation), which
    are independent sums that XLA fuses into one pass over the pixels.
    """
    centred = values - shift
    mean = jnp.sum(before_reduction(w2[:, None] * centred), axis=0) / total
    mean_square = jnp.sum(before_reduction(w2[:, None] * jnp.square(centred)), axis=0) / total
    var = jnp.maximum(mean_square - jnp.square(mean), 0.0)
    floor = (jnp.square(_STD_REL_FLOOR) * (mean_square + jnp.square(shift))
             + jnp.square(_STD_ABS_FLOOR))
    return mean + shift, jnp.sqrt(var + floor)


def photometric_residuals(
    template: Real[ArrayLike, "N C"],
    warped: Real[ArrayLike, "N C"],
    mask: Real[ArrayLike, " N"],
    valid: Real[ArrayLike, " N"],
    *,
    loss: Loss = "ssd",
    robust: Robust | None = None,
    robust_scale: float = 0.02,
) -> Float[Array, " N*C"]:
    """Residuals `r` with `Σ r² = K · loss`, `K = Σ mask²` (see the module doc).

    **Arguments:**
    - `template`: template values, shape `(N, C)` (N pixels, C channels).
    - `warped`: the image sampled where those pixels land, shape `(N, C)`.
    - `mask`: the template's weights in `[0, 1]`, shape `(N,)`.
    - `valid`: the samples' validity in `[0, 1]` (0 outside the image), shape `(N,)`.
    - `loss`: `"ssd"` or `"zncc"`; `robust`: `None`, `"charbonnier"` or `"huber"`;
      `robust_scale`: the robust scale `ε`, in template standard deviations.

    **Returns:** residuals, shape `(N·C,)`. Finite for any finite input, including all-zero
    weights (residuals 0) and flat patches.
    """
    check_choice(loss, "loss", LOSSES)
    check_choice(robust, "robust", ROBUST)
    stats = residual_statistics(template, warped, mask, valid, loss=loss)
    return pixel_residuals(template, warped, mask, valid, stats,
                           template_statistics(template, mask), loss=loss, robust=robust,
                           robust_scale=robust_scale)


def template_statistics(template: Real[ArrayLike, "N C"], mask: Real[ArrayLike, " N"]
                        ) -> tuple[Array, Array]:
    """The sums over the template alone that `pixel_residuals` needs: its own weight
    `K = max(Σ mask², 1)` `()` and its standard deviation under `mask²` `(C,)` (the SSD's unit).

    Constant while the corners change: the refinement computes them once per pyramid level.
    """
    mask2 = jnp.square(mask)
    own = jnp.maximum(jnp.sum(mask2), 1.0)
    # the template's plain mean: a constant shift near its weighted mean
    shift = jax.lax.stop_gradient(jnp.mean(template, axis=0))
    return own, _weighted_stats(template, mask2, own, shift)[1]


def residual_statistics(
    template: Real[ArrayLike, "N C"],
    warped: Real[ArrayLike, "N C"],
    mask: Real[ArrayLike, " N"],
    valid: Real[ArrayLike, " N"],
    *,
    loss: Loss = "ssd",
) -> tuple[Array, ...]:
    """The sums over all pixels that `photometric_residuals` depends on through `warped` and
    `valid`: the weight inside the image `()`, and for `"zncc"` the template's and the warped
    values' weighted means and standard deviations `(C,)` each. Everything else is per pixel
    (`pixel_residuals`), which is what lets `_residuals` apply the chain rule in closed form.
    """
    check_choice(loss, "loss", LOSSES)
    w2 = jnp.square(mask) * jnp.square(valid)
    inside = jnp.maximum(jnp.sum(before_reduction(w2)), 1.0)
    if loss == "ssd":
        return (inside,)
    # the template's plain mean: a constant shift near both images' means
    shift = jax.lax.stop_gradient(jnp.mean(template, axis=0))
    return (inside, *_weighted_stats(template, w2, inside, shift),
            *_weighted_stats(warped, w2, inside, shift))


def statistics_use_values(loss: str) -> bool:
    """Whether `residual_statistics(..., loss=loss)` depend on the warped values (`"zncc"`), not
    only on the validity (`"ssd"`)."""
    check_choice(loss, "loss", LOSSES)
    return loss != "ssd"


def pixel_residuals(
    template: Real[ArrayLike, "N C"],
    warped: Real[ArrayLike, "N C"],
    mask: Real[ArrayLike, " N"],
    valid: Real[ArrayLike, " N"],
    stats: tuple[Array, ...],
    template_stats: tuple[Array, Array],
    *,
    loss: Loss = "ssd",
    robust: Robust | None = None,
    robust_scale: float = 0.02,
) -> Float[Array, " N*C"]:
    """`photometric_residuals` given `stats = residual_statistics(...)` and `template_stats =
    template_statistics(template, mask)`: residual `(i, c)` depends on `warped[i, c]` and
    `valid[i]` only, besides the statistics (and the template and mask).
    """
    check_choice(loss, "loss", LOSSES)
    check_choice(robust, "robust", ROBUST)
    own, t_std = template_stats
    inside = stats[0]
    channels = template.shape[-1]
    if loss == "ssd":
        error = (warped - template) / t_std
    else:
        t_mean, t_std, v_mean, v_std = stats[1:]
        error = (warped - v_mean) / v_std - (template - t_mean) / t_std
    error = robust_residual(error, robust, robust_scale)
    scale = mask * valid * jnp.sqrt(own / (inside * channels))
    return (scale[:, None] * error).reshape(-1)
