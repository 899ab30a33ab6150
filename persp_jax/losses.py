"""Photometric losses for corner refinement: objects that turn template and image values into a
least-squares residual vector.

A loss is an `AbstractLoss` (an `equinox.Module`). It compares the template values `t` with the
image values `v` sampled where the template pixels land, under per-pixel weights
`m_i = mask_i · valid_i` in `[0, 1]` (the template mask times a smooth validity ramp that is 0 for
samples outside the image), and returns residuals `r` whose sum of squares is `K` times the loss,
`K = max(Σ mask_i², 1)` (the template's own weight), so that a least-squares solver
(Levenberg–Marquardt) can use them directly. The built-in losses are

    loss = Σ r² / K = Σ_i m_i² ψ(e_i)² / max(Σ_i m_i², 1) / C

a weighted mean over the pixels that are inside the image, with errors `e` in units of the
template's standard deviation, so the loss is dimensionless (the same for 0..1 and 0..255 images)
and `Σ r²` grows with the template's size as a Gauss–Newton solver expects. Normalising by the
weight inside the image means a warp cannot lower the loss by pushing pixels out of the image, and
the `max(·, 1)` keeps a template wholly outside finite (residuals 0).

- `SSD()` (alias `"ssd"`): `e = (v - t) / σ_t` (sum of squared differences; `σ_t` is the
  template's standard deviation under its mask, a constant).
- `ZNCC()` (alias `"zncc"`): `e = (v - μ_v)/σ_v - (t - μ_t)/σ_t`, weighted means and standard
  deviations per channel; then `loss = 2 (1 - ZNCC)`. Invariant to a gain and bias change of the
  image, as OpenCV's ECC criterion.
- A robust kernel, `SSD(robust=Charbonnier(scale))` or `Huber(scale)` (aliases `"charbonnier"`,
  `"huber"` with `robust_scale`): `ψ` turns the squared error into a robust penalty `2ρ(e)`
  (`ψ(e) = sign(e) sqrt(2ρ(e))`), linear rather than quadratic beyond the scale `ε`, so occluded
  pixels pull far less; `ε` is in units of σ. Charbonnier, `ρ(e) = ε² (sqrt(1 + (e/ε)²) - 1)`, is
  smooth everywhere; Huber is `e²/2` inside `ε`, `ε(|e| - ε/2)` outside.

Each residual of `SSD` and `ZNCC` depends on its own pixel's value and validity, besides a few
sums over all pixels (`statistics`): the refinement forms their Jacobian in closed form from that
structure. Any other `AbstractLoss` (your own) is differentiated by forward-mode autodiff, one
tangent per corner coordinate.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Sequence
from typing import ClassVar, Literal, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import ArrayLike, Float, Real

from ._checks import check_pixel_arrays, check_real
from ._xla import before_reduction

__all__ = ["LOSSES", "ROBUST", "SSD", "ZNCC", "AbstractLoss", "AbstractRobust", "Charbonnier",
           "Huber", "as_loss", "photometric_residuals", "template_statistics"]

LossName = Literal["ssd", "zncc"]
RobustName = Literal["charbonnier", "huber"]
LOSSES: tuple[str, ...] = get_args(LossName)
ROBUST: tuple[str | None, ...] = (None, *get_args(RobustName))

# A standard deviation never counts as smaller than this fraction of the root mean square of the
# values (nor than the absolute floor below): a flat or empty patch gets finite normalised errors.
_STD_REL_FLOOR = 1e-6
_STD_ABS_FLOOR = 1e-12


# ---------------------------------------------------------------------------------------------
# Robust kernels
# ---------------------------------------------------------------------------------------------


class AbstractRobust(eqx.Module):
    """A robust kernel: `ψ(e)` with `ψ(e)² = 2ρ(e)`, `ψ(e) ≈ e` for `|e|` well under `scale`.

    Subclasses hold `scale` (the robust scale `ε`, a positive Python number, in template
    standard deviations) and implement `__call__(e) -> ψ(e)`, elementwise, smooth and finite at
    `e = 0`.
    """

    scale: eqx.AbstractVar[float]

    def __check_init__(self):
        if not (isinstance(self.scale, (int, float)) and np.isfinite(self.scale)
                and self.scale > 0):
            raise ValueError(f"`scale` of {type(self).__name__} must be a positive finite number, "
                             f"got {self.scale!r}")

    @abc.abstractmethod
    def __call__(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        """`ψ(e)`, of `e`'s shape."""


class Charbonnier(AbstractRobust):
    """`ρ(e) = ε² (sqrt(1 + (e/ε)²) - 1)`: quadratic near 0, linear beyond `ε`, smooth everywhere.
    """

    scale: float = eqx.field(default=0.02, static=True)

    def __call__(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        # 2ρ/e² = 2 / (1 + sqrt(1 + s)), s = (e/ε)²: no division by e anywhere
        s = jnp.square(e / self.scale)
        return e * jnp.sqrt(2.0 / (1.0 + jnp.sqrt(1.0 + s)))


class Huber(AbstractRobust):
    """`ρ(e) = e²/2` for `|e| <= ε`, `ε(|e| - ε/2)` beyond."""

    scale: float = eqx.field(default=0.02, static=True)

    def __call__(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        # 2ρ/e² = 1 inside, (2ε|e| - ε²)/e² outside (there e² > ε² > 0: double where)
        a = jnp.abs(e)
        outside = a > self.scale
        e2 = jnp.where(outside, jnp.square(e), 1.0)
        factor = jnp.where(outside, (2.0 * self.scale * a - self.scale ** 2) / e2, 1.0)
        return e * jnp.sqrt(factor)


_ROBUST_KERNELS = {"charbonnier": Charbonnier, "huber": Huber}


# ---------------------------------------------------------------------------------------------
# Losses
# ---------------------------------------------------------------------------------------------


class AbstractLoss(eqx.Module):
    """A photometric loss, as least-squares residuals: the interface `refine_corners(...,
    loss=...)` and `photometric_residuals` take.

    Implement `residuals(template, warped, mask, valid) -> r`:

    - `template`: the template's values, `(h, w, C)` (one pyramid level of it);
    - `warped`: the image sampled where those pixels land, `(h, w, C)`;
    - `mask`: the template's weights in `[0, 1]`, `(h, w)`;
    - `valid`: the samples' validity in `[0, 1]`, `(h, w)`: 0 outside the image, ramping to 1
      within a pixel of its border (weigh by it, so that pixels leaving the image stop counting);
    - returns the residuals `r`, 1-D, any length; the loss is `Σ r² / max(Σ mask², 1)` and
      should not fall as pixels leave the image (normalise by the weight inside, as the built-in
      losses do).

    It must be differentiable (finite derivatives) in `warped` and `valid`. The refinement
    differentiates it by forward-mode autodiff, one tangent per corner coordinate; `SSD` and
    `ZNCC` keep a closed-form Jacobian. Fields that are JAX arrays are traced; other fields
    (Python numbers) are compile-time constants.

    Example: a loss on the image gradients' orientation, blind to contrast and its sign (a
    gradient-orientation loss):

    ```python
    import equinox as eqx
    import jax.numpy as jnp
    import persp_jax as pj

    class Orientation(pj.AbstractLoss):
        eps: float = 1e-3  # gradients weaker than this (in image units) carry little weight

        def residuals(self, template, warped, mask, valid):
            def unit_gradient(img):  # (h-1, w-1, C, 2): forward differences, normalised
                g = jnp.stack([img[:-1, 1:] - img[:-1, :-1], img[1:, :-1] - img[:-1, :-1]], -1)
                return g / jnp.sqrt(jnp.sum(g**2, -1, keepdims=True) + self.eps**2)

            gt, gw = unit_gradient(template), unit_gradient(warped)
            sine = gt[..., 0] * gw[..., 1] - gt[..., 1] * gw[..., 0]  # of the angle between them
            weight = (mask * valid)[:-1, :-1, None]
            inside = jnp.maximum(jnp.sum(weight**2), 1.0)
            own = jnp.maximum(jnp.sum(mask**2), 1.0)
            return (weight * sine * jnp.sqrt(own / inside)).reshape(-1)

    result = pj.refine_corners(template, image, corners, loss=Orientation())
    ```
    """

    @abc.abstractmethod
    def residuals(
        self,
        template: Float[Array, "*pixels C"],
        warped: Float[Array, "*pixels C"],
        mask: Float[Array, "*pixels"],
        valid: Float[Array, "*pixels"],
    ) -> Float[Array, " M"]:
        """The residuals `r` (1-D), `Σ r² = max(Σ mask², 1) · loss`."""


# How many of the values (evenly strided) give the constant shift and scale of their moments.
_SHIFT_SAMPLES = 256


def _weighted_stats(values: ArrayLike, w2: ArrayLike, total: ArrayLike) -> tuple[Array, Array]:
    """Weighted mean and standard deviation per channel: values `(N, C)`, weights `(N,)`.

    From the moments of `(values - shift) / scale`, which are independent sums that XLA fuses
    into one pass over the pixels: `shift` the mean of a strided subset of the values (so that
    an offset, `image + 1000`, does not cancel the variance away), `scale` the power of two
    nearest their largest deviation from it (squares of values near 1e20, or 1e-25, would
    overflow or underflow float32). Both are constants to the derivatives (the moments do not
    depend on them); powers of two keep the scaling exact.
    """
    values = jnp.asarray(values)
    subset = jax.lax.stop_gradient(values[::max(1, values.shape[0] // _SHIFT_SAMPLES)])
    shift = jnp.mean(subset, axis=0)
    largest = jnp.max(jnp.abs(subset - shift), axis=0)
    # (a flat subset, or one that overflows: no scaling)
    usable = (largest > 0) & jnp.isfinite(largest)
    scale = jnp.exp2(jnp.round(jnp.log2(jnp.where(usable, largest, 1.0))))
    centred = (values - shift) / scale
    mean = jnp.sum(before_reduction(w2[:, None] * centred), axis=0) / total
    mean_square = jnp.sum(before_reduction(w2[:, None] * jnp.square(centred)), axis=0) / total
    var = jnp.maximum(mean_square - jnp.square(mean), 0.0)
    floor = (jnp.square(_STD_REL_FLOOR) * (mean_square + jnp.square(shift / scale))
             + jnp.square(_STD_ABS_FLOOR / scale))
    return mean * scale + shift, jnp.sqrt(var + floor) * scale


def template_statistics(template: Real[ArrayLike, "N C"] | Sequence,
                        mask: Real[ArrayLike, " N"] | Sequence) -> tuple[Array, Array]:
    """The sums over the template alone that the built-in losses need: its own weight
    `K = max(Σ mask², 1)` `()` and its standard deviation under `mask²` `(C,)` (the SSD's unit).

    Constant while the corners change: the refinement computes them once per pyramid level.
    """
    mask2 = jnp.square(mask)
    own = jnp.maximum(jnp.sum(mask2), 1.0)
    return own, _weighted_stats(template, mask2, own)[1]


class PixelLoss(AbstractLoss):
    """A loss whose residual `(i, c)` depends on `warped[i, c]` and `valid[i]` only, besides a few
    sums over all pixels (`statistics`) and the template's own (`template_statistics`): the
    structure the refinement's closed-form Jacobian relies on. Base of `SSD` and `ZNCC`.

    `robust`: `None` or an `AbstractRobust` applied to the errors. `uses_values`: whether
    `statistics` depend on the warped values (not only on the validity).
    """

    robust: AbstractRobust | None = eqx.field(default=None, static=True)
    uses_values: ClassVar[bool]

    def __check_init__(self):
        if self.robust is not None and not isinstance(self.robust, AbstractRobust):
            raise TypeError(f"`robust` must be None or a persp_jax.AbstractRobust, got "
                            f"{self.robust!r}")

    @abc.abstractmethod
    def statistics(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
                   mask: Float[Array, " N"], valid: Float[Array, " N"]) -> tuple[Array, ...]:
        """The sums over all pixels, weight inside the image `max(Σ (mask · valid)², 1)` first."""

    @abc.abstractmethod
    def errors(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
               statistics: tuple[Array, ...], template_stats: tuple[Array, Array]
               ) -> Float[Array, "N C"]:
        """The per-pixel errors `e`, before the robust kernel and the weights."""

    def pixel_residuals(
        self,
        template: Float[Array, "N C"],
        warped: Float[Array, "N C"],
        mask: Float[Array, " N"],
        valid: Float[Array, " N"],
        statistics: tuple[Array, ...],
        template_stats: tuple[Array, Array],
    ) -> Float[Array, " N*C"]:
        """The residuals, pixel-major, given `statistics` and `template_stats =
        template_statistics(template, mask)`."""
        own = template_stats[0]
        inside = statistics[0]
        error = self.errors(template, warped, statistics, template_stats)
        if self.robust is not None:
            error = self.robust(error)
        scale = mask * valid * jnp.sqrt(own / (inside * template.shape[-1]))
        return (scale[:, None] * error).reshape(-1)

    def residuals(
        self,
        template: Float[Array, "*pixels C"],
        warped: Float[Array, "*pixels C"],
        mask: Float[Array, "*pixels"],
        valid: Float[Array, "*pixels"],
    ) -> Float[Array, " M"]:
        c = template.shape[-1]
        t, v = template.reshape(-1, c), warped.reshape(-1, c)
        m, ok = mask.reshape(-1), valid.reshape(-1)
        return self.pixel_residuals(t, v, m, ok, self.statistics(t, v, m, ok),
                                    template_statistics(t, m))


def _inside(mask: Array, valid: Array) -> tuple[Array, Array]:
    """Per-pixel squared weights `(N,)` and their sum inside the image, at least 1, `()`."""
    w2 = jnp.square(mask) * jnp.square(valid)
    return w2, jnp.maximum(jnp.sum(before_reduction(w2)), 1.0)


class SSD(PixelLoss):
    """Sum of squared differences, in units of the template's standard deviation:
    `e = (v - t) / σ_t` (see the module doc). `robust`: `None` or an `AbstractRobust`."""

    uses_values: ClassVar[bool] = False

    def statistics(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
                   mask: Float[Array, " N"], valid: Float[Array, " N"]) -> tuple[Array, ...]:
        return (_inside(mask, valid)[1],)

    def errors(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
               statistics: tuple[Array, ...], template_stats: tuple[Array, Array]
               ) -> Float[Array, "N C"]:
        return (warped - template) / template_stats[1]


class ZNCC(PixelLoss):
    """Zero-mean normalised cross-correlation: `e = (v - μ_v)/σ_v - (t - μ_t)/σ_t` per channel,
    `loss = 2 (1 - ZNCC)`; ignores a gain and bias change of the image. `robust`: `None` or an
    `AbstractRobust`."""

    uses_values: ClassVar[bool] = True

    def statistics(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
                   mask: Float[Array, " N"], valid: Float[Array, " N"]) -> tuple[Array, ...]:
        """Weight inside the image `()`, then the template's and the warped values' weighted
        means and standard deviations `(C,)` each."""
        w2, inside = _inside(mask, valid)
        return (inside, *_weighted_stats(template, w2, inside),
                *_weighted_stats(warped, w2, inside))

    def errors(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
               statistics: tuple[Array, ...], template_stats: tuple[Array, Array]
               ) -> Float[Array, "N C"]:
        t_mean, t_std, v_mean, v_std = statistics[1:]
        return (warped - v_mean) / v_std - (template - t_mean) / t_std


_LOSSES = {"ssd": SSD, "zncc": ZNCC}


def _choices(names: tuple, kind: str) -> str:
    return f"one of {names} or a persp_jax.{kind} instance"


def _as_robust(robust, robust_scale) -> AbstractRobust | None:
    if robust is None or isinstance(robust, AbstractRobust):
        return robust
    if isinstance(robust, str) and robust in _ROBUST_KERNELS:
        return _ROBUST_KERNELS[robust](robust_scale)
    error = ValueError if isinstance(robust, str) else TypeError
    raise error(f"`robust` must be {_choices(ROBUST, 'AbstractRobust')}, got {robust!r}")


def as_loss(loss: str | AbstractLoss = "ssd", robust: str | AbstractRobust | None = None,
            robust_scale: float | Real[ArrayLike, ""] = 0.02) -> AbstractLoss:
    """The loss object that `loss`, `robust` and `robust_scale` name.

    **Arguments:**
    - `loss`: `"ssd"`, `"zncc"` (aliases of `SSD()`, `ZNCC()`) or an `AbstractLoss` instance.
    - `robust`: `None`, `"charbonnier"`, `"huber"` (aliases of `Charbonnier(robust_scale)`,
      `Huber(robust_scale)`) or an `AbstractRobust` instance: the robust kernel of a built-in loss
      (a loss of your own applies its own).
    - `robust_scale`: the scale of a kernel named by a string, in template standard deviations.

    **Raises:** `ValueError` for an unknown name, `TypeError` for an object of another type (both
    listing the choices), `ValueError` for a robust kernel that cannot apply (a loss of your own,
    or a built-in loss that already has one) and for a `robust_scale` that is not positive.
    """
    robust_scale = check_real(robust_scale, "robust_scale", low=0, low_open=True)
    kernel = _as_robust(robust, robust_scale)
    if isinstance(loss, str) and loss in _LOSSES:
        return _LOSSES[loss](robust=kernel)
    if not isinstance(loss, AbstractLoss):
        hint = (f"; call the class: {loss.__name__}()" if isinstance(loss, type)
                and issubclass(loss, AbstractLoss) else "")
        error = ValueError if isinstance(loss, str) else TypeError
        raise error(f"`loss` must be {_choices(LOSSES, 'AbstractLoss')}, got {loss!r}{hint}")
    if kernel is None:
        return loss
    if not isinstance(loss, PixelLoss):
        raise ValueError(f"`robust` applies to the built-in losses (SSD, ZNCC); the loss "
                         f"{type(loss).__name__} must apply its own robust kernel, got "
                         f"robust={robust!r}")
    if loss.robust is not None:
        raise ValueError(f"`robust` given twice: the loss {loss!r} already has a robust kernel")
    return dataclasses.replace(loss, robust=kernel)


def photometric_residuals(
    template: Real[ArrayLike, "*pixels C"] | Sequence,
    warped: Real[ArrayLike, "*pixels C"] | Sequence,
    mask: Real[ArrayLike, "*pixels"] | Sequence,
    valid: Real[ArrayLike, "*pixels"] | Sequence,
    *,
    loss: LossName | AbstractLoss = "ssd",
    robust: RobustName | AbstractRobust | None = None,
    robust_scale: float | Real[ArrayLike, ""] = 0.02,
) -> Float[Array, " M"]:
    """Residuals `r` with `Σ r² = K · loss`, `K = max(Σ mask², 1)` (see the module doc): the
    loss `as_loss(loss, robust, robust_scale)` of the template values against warped ones.

    **Arguments:**
    - `template`: template values, shape `(N, C)` (N pixels, C channels) or `(h, w, C)` (a loss
      that compares neighbouring pixels needs the image layout; the built-in ones do not).
    - `warped`: the image sampled where those pixels land, of the template's shape.
    - `mask`: the template's weights in `[0, 1]`, shape `(N,)` or `(h, w)`.
    - `valid`: the samples' validity in `[0, 1]` (0 outside the image), the mask's shape.
    Weights outside `[0, 1]` are clipped to it (a 0/255 mask reads as 0/1), non-finite ones
    count as 0.
    - `loss`: `"ssd"`, `"zncc"` or an `AbstractLoss`; `robust`: `None`, `"charbonnier"`,
      `"huber"` or an `AbstractRobust`; `robust_scale`: the scale of a kernel named by a string,
      in template standard deviations.

    **Returns:** residuals, 1-D: for the built-in losses shape `(N·C,)`, pixel-major. Finite for
    any finite input, including all-zero weights (residuals 0) and flat patches.
    """
    loss = as_loss(loss, robust, robust_scale)
    template, warped, mask, valid = check_pixel_arrays(template=template, warped=warped,
                                                       mask=mask, valid=valid)
    return loss.residuals(template, warped, unit_weights(mask), unit_weights(valid))


def unit_weights(weights: Array) -> Array:
    """`weights` clipped to `[0, 1]`, non-finite ones 0: the domain every loss assumes (squared
    weights of 1e30 would overflow; a 0/255 mask reads as 0/1)."""
    return jnp.where(jnp.isfinite(weights), jnp.clip(weights, 0.0, 1.0), 0.0)
