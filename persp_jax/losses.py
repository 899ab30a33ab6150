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
- `QuadraticZNCC()` (alias `"quadratic_zncc"`, the refinement's default): the ZNCC of the
  template against a standardised quadratic map of the image values, `e = f(u) - t'`, the map's
  curvature fitted to the template by least squares (with a ridge); `loss = 2 (1 - ρ)` as ZNCC's.
  Invariant to a gain and bias as ZNCC, and it absorbs a curved tone change (a gamma) that moves
  ZNCC's optimum.
- A robust kernel, `ZNCC(robust=GemanMcClure(scale))`, `Charbonnier(scale)` or `Huber(scale)`
  (aliases `"geman_mcclure"`, `"charbonnier"`, `"huber"` with `robust_scale`): `ψ` turns the
  squared error into a robust penalty `2ρ(e)` (`ψ(e) = sign(e) sqrt(2ρ(e))`), so that occluded
  pixels pull less; `ε` is in units of σ. Geman–McClure, `ρ(e) = (e²/2) / (1 + (e/ε)²)`, is
  bounded (`ε²/2`): a pixel far off the template pulls less the further off it is, and an
  occluder's pixels stop pulling at all. Charbonnier, `ρ(e) = ε² (sqrt(1 + (e/ε)²) - 1)`, and
  Huber, `e²/2` inside `ε`, `ε(|e| - ε/2)` outside, grow linearly beyond the scale. With a
  kernel, ZNCC's and QuadraticZNCC's statistics are weighted by it as well (iteratively
  reweighted least squares, the weights held constant in the derivatives).

Each residual of the built-in losses depends on its own pixel's value and validity, besides a few
sums over all pixels (`statistics`): the refinement forms their Jacobian in closed form from that
structure. Any other `AbstractLoss` (your own) is differentiated by forward-mode autodiff, one
tangent per corner coordinate.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Sequence
from typing import ClassVar, Literal, get_args

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import ArrayLike, Float, Real

from ._checks import check_pixel_arrays, check_real
from ._xla import before_reduction, materialised

__all__ = ["LOSSES", "ROBUST", "SSD", "ZNCC", "AbstractLoss", "AbstractRobust", "Charbonnier",
           "GemanMcClure", "Huber", "QuadraticZNCC", "as_loss", "photometric_residuals",
           "template_statistics"]

LossName = Literal["ssd", "zncc", "quadratic_zncc"]
RobustName = Literal["geman_mcclure", "charbonnier", "huber"]
LOSSES: tuple[str, ...] = get_args(LossName)
ROBUST: tuple[str | None, ...] = (None, *get_args(RobustName))

# A standard deviation never counts as smaller than this fraction of the root mean square of the
# values (nor than the floor below): a flat or empty patch gets finite normalised errors.
_STD_REL_FLOOR = 1e-6
# ... nor than this, in units of the values' largest deviation from their shift (the scale of
# `_shift_and_scale`; a flat patch has none, and its unit is 1): a scale of the values, as
# images of values near 1e-20, changes no normalised error.
_STD_ABS_FLOOR = 1e-12
# The least variance, in `_shift_and_scale`'s units, that `QuadraticZNCC`'s higher moments are
# divided by (see there).
_MOMENT_VARIANCE_FLOOR = 1e-8


# ---------------------------------------------------------------------------------------------
# Robust kernels
# ---------------------------------------------------------------------------------------------


# The robust scales a kernel accepts, in template standard deviations: beyond them the kernel
# is the plain square or a constant in float32, and its derivatives overflow (`(e/ε)²`).
_SCALE_RANGE = (1e-6, 1e6)


def _number(value):
    """`value` as a Python float where `check_real` reads it as a finite real number (a Python
    or NumPy number, or a concrete 0-d array; not a bool); anything else as it is, for the
    field's check to refuse: the options of the kernels and losses are static (hashable)."""
    try:
        return check_real(value, "value")
    except ValueError:
        return value


class AbstractRobust(eqx.Module):
    """A robust kernel: `ψ(e)` with `ψ(e)² = 2ρ(e)`, `ψ(e) ≈ e` for `|e|` well under `scale`.

    Subclasses hold `scale` (the robust scale `ε`, a positive Python number, in template
    standard deviations) and implement `__call__(e) -> ψ(e)`, elementwise, smooth and finite at
    `e = 0`. `convex`: whether `ρ` is convex (a class attribute, True unless a subclass says
    otherwise); `refine_corners` applies a kernel that is not at the finest level only.
    """

    scale: eqx.AbstractVar[float]
    convex: ClassVar[bool] = True

    def __check_init__(self):
        low, high = _SCALE_RANGE
        if not (isinstance(self.scale, float) and low <= self.scale <= high):
            raise ValueError(f"`scale` of {type(self).__name__} must be a real number in "
                             f"[{low:g}, {high:g}], got {self.scale!r}")

    @abc.abstractmethod
    def __call__(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        """`ψ(e)`, of `e`'s shape."""

    def factor(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        """`ψ(e) / e` (1 at `e = 0`), of `e`'s shape: the factor by which the kernel scales an
        error, whose square is the pixel's weight in iteratively reweighted least squares (the
        robust ZNCC's statistics). The built-in kernels have it in closed form."""
        # double where: ψ(e)/e at e = 0 is 0/0, and its gradient NaN
        tiny = jnp.abs(e) < 1e-30
        safe = jnp.where(tiny, 1.0, e)
        return jnp.where(tiny, 1.0, self(safe) / safe)


def _signed(e: Array, magnitude: Array) -> Array:
    """`sign(e) · magnitude`, as a choice (the product's derivative is 0 · inf at an infinite
    `magnitude`)."""
    return jnp.where(e < 0, -magnitude, magnitude)


def _large(a: Array) -> tuple[Array, Array, Array]:
    """Whether `|a|` is so large that `1 + a²` is `a²` to working precision (beyond
    `2/sqrt(eps)`, the relative difference is under `eps/8`), then `a` where it is not (else 0)
    and `|a|` where it is (else 1): double where, so that each of a kernel's two forms sees only
    inputs it is finite at. Beyond that the kernels take their asymptotic forms: `a²` overflows
    float32 beyond 1.8e19, and `(1 + a²)^-1.5` in the derivatives underflows beyond 1e12."""
    large = jnp.abs(a) > float(2.0 / np.sqrt(jnp.finfo(a.dtype).eps))
    return large, jnp.where(large, 0.0, a), jnp.where(large, jnp.abs(a), 1.0)


def _hypot1(a: Array) -> Array:
    """`sqrt(1 + a²)` for any `a`, infinite included, with the formula's derivatives."""
    large, small_a, large_a = _large(a)
    return jnp.where(large, large_a, jnp.sqrt(1.0 + jnp.square(small_a)))


@jax.custom_jvp
def _over_hypot1(a: Array) -> Array:
    """`a / sqrt(1 + a²)` for any `a`: for large `|a|`, `sign(a) (1 - 1/(2a²))` (`a / |a|` is
    NaN at an infinite `a`)."""
    large, small_a, large_a = _large(a)
    return jnp.where(large, _signed(a, 1.0 - 0.5 * jnp.square(1.0 / large_a)),
                     small_a / _hypot1(small_a))


@_over_hypot1.defjvp
def _over_hypot1_jvp(primals, tangents):
    # (1 + a²)^-1.5 in closed form: the derivative of the quotient, 1/h - a²/h³, cancels to a
    # relative error of eps·a² (half the value in float32 at a = 2000)
    (a,), (t,) = primals, tangents
    inverse = 1.0 / _hypot1(a)
    return _over_hypot1(a), t * inverse * jnp.square(inverse)


class Charbonnier(AbstractRobust):
    """`ρ(e) = ε² (sqrt(1 + (e/ε)²) - 1)`: quadratic near 0, linear beyond `ε`, smooth everywhere.
    """

    scale: float = eqx.field(default=0.02, static=True, converter=_number)

    def __call__(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        # ψ = ε a sqrt(2 / (1 + sqrt(1 + a²))), a = e/ε; for large |a| the same with
        # sqrt(1 + a²) = |a|, written sqrt(2ε) sqrt(|e| - ε + ε/(1 + |a|)): finite where e/ε
        # overflows, infinite at an infinite error, never inf · 0
        large, small_a, large_a = _large(e / self.scale)
        near = self.scale * small_a * jnp.sqrt(2.0 / (1.0 + _hypot1(small_a)))
        far_e = jnp.where(large, jnp.abs(e), self.scale)
        far = math.sqrt(2.0 * self.scale) * jnp.sqrt(far_e - self.scale
                                                    + self.scale / (1.0 + large_a))
        return jnp.where(large, _signed(e, far), near)

    def factor(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        # 2ρ/e² = 2 / (1 + sqrt(1 + a²)): no division by e; for large |a|, 2ε / (ε + |e|)
        # (finite where e/ε overflows)
        large, small_a, _ = _large(e / self.scale)
        far = math.sqrt(2.0 * self.scale) * jax.lax.rsqrt(self.scale + jnp.where(
            large, jnp.abs(e), 1.0))
        return jnp.where(large, far, jnp.sqrt(2.0 / (1.0 + _hypot1(small_a))))


class Huber(AbstractRobust):
    """`ρ(e) = e²/2` for `|e| <= ε`, `ε(|e| - ε/2)` beyond."""

    scale: float = eqx.field(default=0.02, static=True, converter=_number)

    def __call__(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        # ψ = e inside, sign(e) sqrt(2ε (|e| - ε/2)) outside, as sqrt(2ε) sqrt(|e| - ε/2): no
        # product that overflows, or that is inf · 0 in the derivative at an infinite error
        outside, a, _ = self._outside(e)
        return jnp.where(outside, _signed(e, math.sqrt(2.0 * self.scale)
                                          * jnp.sqrt(a - 0.5 * self.scale)), e)

    def factor(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        # 2ρ/e² = 1 inside, (2ε|e| - ε²)/e² = r (2 - r) outside: no square of e, which
        # overflows, and √r as √ε/√|e| (r itself underflows to 0 at the largest errors)
        outside, a, r = self._outside(e)
        return jnp.where(outside, jnp.sqrt(self.scale * (2.0 - r)) * jax.lax.rsqrt(a), 1.0)

    def _outside(self, e: Array) -> tuple[Array, Array, Array]:
        """Whether `|e| > ε`, then `|e|` there (else `ε`: double where, `r` and `√|e|` are
        finite at `e = 0`) and `r = ε / |e|`."""
        outside = jnp.abs(e) > self.scale
        a = jnp.where(outside, jnp.abs(e), self.scale)
        return outside, a, self.scale / a


class GemanMcClure(AbstractRobust):
    """`ρ(e) = (e²/2) / (1 + (e/ε)²)`, `ψ(e) = e / sqrt(1 + (e/ε)²)`: quadratic near 0, bounded
    by `ε²/2`, smooth everywhere. Its influence `ρ'(e)` is largest at `e = ε` and falls beyond it:
    pixels of an occluder, far off the template, stop pulling the corners (a kernel that grows
    linearly still lets them pull, each with the force of a pixel at `ε`). The default scale
    0.5 (in σ, the errors' unit) is the one the refinement defaults to. Not convex: far from
    the optimum the loss is flat, so `refine_corners` applies it at the finest level only.
    """

    scale: float = eqx.field(default=0.5, static=True, converter=_number)
    convex: ClassVar[bool] = False

    def __call__(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        return self.scale * _over_hypot1(e / self.scale)

    def factor(self, e: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
        # 1 / sqrt(1 + a²); for large |a|, ε / |e| (finite where e/ε overflows)
        large, small_a, _ = _large(e / self.scale)
        return jnp.where(large, self.scale / jnp.where(large, jnp.abs(e), 1.0),
                         1.0 / _hypot1(small_a))


_ROBUST_KERNELS = {"geman_mcclure": GemanMcClure, "charbonnier": Charbonnier, "huber": Huber}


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
    differentiates it by forward-mode autodiff, one tangent per corner coordinate; `SSD`,
    `ZNCC` and `QuadraticZNCC` keep a closed-form Jacobian. Fields that are JAX arrays are
    traced; other fields (Python numbers) are compile-time constants.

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

    def coarse_loss(self) -> AbstractLoss:
        """The loss `refine_corners` solves the coarser pyramid levels with (every level but the
        finest, whose only job is to bring the corners into the next level's basin): this loss
        itself, unless a subclass says otherwise (the built-in losses: without a robust kernel
        that is not convex; `QuadraticZNCC`: the ZNCC)."""
        return self


# How many of the values (evenly strided) give the constant shift and scale of their moments.
_SHIFT_SAMPLES = 256


def _shift_and_scale(values: Array, weights: Array) -> tuple[Array, Array]:
    """Per channel, a constant `shift` and power-of-two `scale` for values `(N, C)` weighted by
    `weights` `(N,)`, so that their weighted moments about `shift`, in units of `scale`, neither
    cancel nor overflow in float32.

    `shift` is the weighted mean of a strided subset of the values (an offset, `image + 1000`,
    or values whose weighted part sits far from the rest, as a template partly outside the
    image, would otherwise cancel the variance away; where the subset weighs nothing, its plain
    mean), `scale` the power of two nearest their largest deviation from it, or, where they do
    not deviate (a flat subset), nearest the shift itself (squares of values near 1e20, or
    1e-25, would overflow or underflow float32). Both are constants to the
    derivatives (the moments do not depend on them).
    Finite for any finite values, up to float32's largest.
    """
    stride = max(1, values.shape[0] // _SHIFT_SAMPLES)
    subset = jax.lax.stop_gradient(values[::stride])
    w = jax.lax.stop_gradient(weights[::stride])[:, None]
    w = jnp.where(jnp.sum(w) > 0, w, 1.0)
    counted = w > 0
    # the weights normalised before the sum: a sum of values near float32's largest (3e38)
    # would overflow
    shift = jnp.sum(jnp.where(counted, (w / jnp.sum(w)) * subset, 0.0), axis=0)
    largest = jnp.max(jnp.where(counted, jnp.abs(subset - shift), 0.0), axis=0)
    return shift, _power_of_two(jnp.where(largest > 0, largest, jnp.abs(shift)))


def _power_of_two(x: Array) -> Array:
    """The power of two nearest `x > 0`, 1 where `x` is 0 or not finite (no scaling); the
    exponent kept where its reciprocal is a normal number (XLA may divide by it as a product with
    the reciprocal, and a subnormal one is flushed to 0)."""
    usable = (x > 0) & jnp.isfinite(x)
    return jnp.exp2(jnp.clip(jnp.round(jnp.log2(jnp.where(usable, x, 1.0))), -125.0, 125.0))


def _standardised(values: Array, mean: Array, std: Array) -> Array:
    """`(values - mean) / std`, both divided by a power of two near `std` first (a constant to
    the derivatives, and exact): the quotient's derivative w.r.t. `std`, `-(values - mean)/std²`,
    would underflow `std²` to 0 and read inf for standard deviations under 1e-19 in float32
    (images of values near 1e-20, which the statistics' scaling handles)."""
    unit = _power_of_two(jax.lax.stop_gradient(std))
    return ((values - mean) / unit) / (std / unit)


def _variance_floor(mean_square: Array, shift: Array, scale: Array) -> Array:
    """The least variance of values whose scaled second moment about `shift` is `mean_square`
    (`_STD_REL_FLOOR`, `_STD_ABS_FLOOR`), in the scaled units of `_shift_and_scale`."""
    return (jnp.square(_STD_REL_FLOOR) * (mean_square + jnp.square(shift / scale))
            + jnp.square(_STD_ABS_FLOOR))


def _weighted_stats(values: ArrayLike, w2: ArrayLike, total: ArrayLike) -> tuple[Array, Array]:
    """Weighted mean and standard deviation per channel: values `(N, C)`, weights `(N,)`.

    From the moments of `(values - shift) / scale` (`_shift_and_scale`), which are independent
    sums that XLA fuses into one pass over the pixels.
    """
    values = jnp.asarray(values)
    shift, scale = _shift_and_scale(values, w2)
    centred = (values - shift) / scale
    mean = jnp.sum(before_reduction(w2[:, None] * centred), axis=0) / total
    mean_square = jnp.sum(before_reduction(w2[:, None] * jnp.square(centred)), axis=0) / total
    var = jnp.maximum(mean_square - jnp.square(mean), 0.0)
    return (mean * scale + shift,
            jnp.sqrt(var + _variance_floor(mean_square, shift, scale)) * scale)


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
    structure the refinement's closed-form Jacobian relies on. Base of the built-in losses.

    `robust`: `None` or an `AbstractRobust` applied to the errors. `uses_values`: whether
    `statistics` depend on the warped values (not only on the validity).
    """

    robust: AbstractRobust | None = eqx.field(default=None, static=True)
    uses_values: ClassVar[bool]

    def __check_init__(self):
        if self.robust is not None and not isinstance(self.robust, AbstractRobust):
            raise TypeError(f"`robust` must be None or a persp_jax.AbstractRobust, got "
                            f"{self.robust!r}")

    def coarse_loss(self) -> PixelLoss:
        """This loss, without its robust kernel if that is not convex (`GemanMcClure`): a
        bounded penalty is flat far from the optimum, which would narrow the basin that the
        coarse levels are there to widen; the occluder is told apart at the finest level, where
        the corners are close. A convex kernel (`Charbonnier`, `Huber`) applies at every
        level."""
        return self if self.robust is None or self.robust.convex else dataclasses.replace(
            self, robust=None)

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
    """Per-pixel squared weights `(N,)` of the statistics and their sum inside the image, at
    least 1, `()`.

    Where no pixel weighs (all masked out, or all outside the image) every residual is 0, and
    the statistics are those of all the pixels alike (weights `1/N`): with weights 0 the values
    would be standardised by the variance floor alone, and their derivatives overflow.
    """
    w2 = jnp.square(mask) * jnp.square(valid)
    total = jnp.sum(before_reduction(w2))
    w2 = jnp.where(total > 0, w2, 1.0 / w2.shape[0])
    return w2, jnp.maximum(total, 1.0)


# The normalised losses' statistics under a robust kernel's weights are re-estimated until no
# pixel's weight changes by more than this, at most this many times.
_REWEIGHTING_TOLERANCE = 0.02
_MOST_REWEIGHTING_PASSES = 8


def _reweighted(statistics, errors, robust: AbstractRobust | None, template: Array,
                warped: Array, mask: Array, valid: Array) -> tuple[Array, ...]:
    """`statistics(template, warped, mask, valid)`, re-estimated with every pixel's mask scaled by
    the kernel's `factor` of its errors under the statistics before (iteratively reweighted least
    squares) until the weights settle: no pixel's weight changes by more than
    `_REWEIGHTING_TOLERANCE` (0.02), or `_MOST_REWEIGHTING_PASSES` (8) estimates. The weight
    inside the image, first, stays the plain one (the residuals' normalisation). Without a
    kernel, the plain statistics.

    An occluder that takes a large part of the template shifts and widens the plain statistics,
    and the first weights, from errors under them, single it out only in part; each pass
    singles it out more. So the passes go on while the weights change: where the template
    agrees with the image they settle at once (two reweighted estimates, the fewest), and a
    large occluder gets more.

    The weights are held constant in the derivatives: the normal equations then cost what the
    plain statistics' cost, and where the reweighting has settled (the statistics a fixed point
    of it) the derivative it leaves out vanishes to first order, as the derivative of a fit with
    respect to its own optimal parameters does. Their pixels' sums are the plain ones'.
    """
    if robust is None:
        return statistics(template, warped, mask, valid)
    # the weight inside the image, the statistics' first entry, kept from the plain statistics
    inside = _inside(mask, valid)[1]
    # the passes only find the weights, whose derivatives are left out: a loop over constants
    # (reverse-mode autodiff cannot pass through a while loop)
    fixed = [jax.lax.stop_gradient(a) for a in (template, warped, mask, valid, inside)]

    def weight(stats):
        factor = robust.factor(errors(fixed[0], fixed[1], stats))
        # one weight per pixel: the root mean square of its channels' factors; a buffer, which
        # XLA:CPU would otherwise recompute inside each of the statistics' sums
        return materialised(jnp.sqrt(jnp.mean(jnp.square(factor), axis=-1)))

    def unsettled(carry):
        estimates, _, change = carry
        return (estimates < 2) | ((estimates < _MOST_REWEIGHTING_PASSES)
                                  & (change > _REWEIGHTING_TOLERANCE))

    def reweight(carry):
        estimates, w, _ = carry
        estimate = statistics(fixed[0], fixed[1], fixed[2] * w, fixed[3])
        # in the statistics' dtype, which a kernel of one's own may not keep
        new = weight((fixed[4], *estimate[1:])).astype(w.dtype)
        return estimates + 1, new, jnp.max(jnp.abs(new - w))

    # the plain estimate is the loop's first (weights 1), not a copy of the statistics before
    # it: a copy less to compile wherever the loss is evaluated
    ones = jnp.ones(fixed[2].shape, jnp.result_type(*fixed[:4]))
    _, w, _ = jax.lax.while_loop(unsettled, reweight, (0, ones, jnp.asarray(jnp.inf, ones.dtype)))
    return (inside, *statistics(template, warped, mask * w, valid)[1:])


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
        return _standardised(warped, template, template_stats[1])


class _ReweightedLoss(PixelLoss):
    """A loss whose statistics depend on the warped values and are reweighted by its robust
    kernel (`_reweighted`): subclasses give the plain statistics and the errors under them."""

    uses_values: ClassVar[bool] = True

    @abc.abstractmethod
    def _plain_statistics(self, template: Array, warped: Array, mask: Array, valid: Array
                          ) -> tuple[Array, ...]:
        """The statistics without the kernel's weights, weight inside the image first."""

    @staticmethod
    @abc.abstractmethod
    def _errors(template: Array, warped: Array, statistics: tuple[Array, ...]) -> Array:
        """The per-pixel errors under `statistics`."""

    def statistics(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
                   mask: Float[Array, " N"], valid: Float[Array, " N"]) -> tuple[Array, ...]:
        """`_plain_statistics`, reweighted by the robust kernel, if any."""
        return _reweighted(self._plain_statistics, self._errors, self.robust, template, warped,
                           mask, valid)

    def errors(self, template: Float[Array, "N C"], warped: Float[Array, "N C"],
               statistics: tuple[Array, ...], template_stats: tuple[Array, Array]
               ) -> Float[Array, "N C"]:
        return self._errors(template, warped, statistics)


class ZNCC(_ReweightedLoss):
    """Zero-mean normalised cross-correlation: `e = (v - μ_v)/σ_v - (t - μ_t)/σ_t` per channel,
    `loss = 2 (1 - ZNCC)`; ignores a gain and bias change of the image. `robust`: `None` or an
    `AbstractRobust`: then the means and standard deviations are weighted by the kernel too
    (re-estimated until the weights settle, each pixel's weight scaled by the square of the
    kernel's `factor` of its errors under the estimate before), so that an occluder, which
    would shift and widen them and leave the rest of the template misfit at the true corners,
    takes little part in them. Those weights are held constant in the derivatives."""

    def _plain_statistics(self, template: Array, warped: Array, mask: Array, valid: Array
                          ) -> tuple[Array, ...]:
        """Weight inside the image `()`, then the template's and the warped values' weighted
        means and standard deviations `(C,)` each."""
        w2, inside = _inside(mask, valid)
        return (inside, *_weighted_stats(template, w2, inside),
                *_weighted_stats(warped, w2, inside))

    @staticmethod
    def _errors(template: Array, warped: Array, statistics: tuple[Array, ...]) -> Array:
        t_mean, t_std, v_mean, v_std = statistics[1:]
        return _standardised(warped, v_mean, v_std) - _standardised(template, t_mean, t_std)


class QuadraticZNCC(_ReweightedLoss):
    """ZNCC against a quadratic intensity map of the image: `e = f(u) - t'`, where
    `t' = (t - μ_t)/σ_t` is the standardised template, `u = (v - μ_v)/σ_v` the standardised
    image values, and `f(u) = (u + c·q) / sqrt(1 + c² E[q²])` the standardised quadratic map, with
    `q = u² - 1 - skew·u` the part of `u²` that `1` and `u` do not explain (per channel, weighted
    means). So `loss = 2 (1 - ρ)`, `ρ` the correlation of the template with `f(u)`: the ZNCC's
    loss, against a map that also bends.

    ZNCC absorbs a gain and bias of the image; this also absorbs a curved monotone intensity
    change (a camera's tone curve, a gamma, a different exposure of a non-linear sensor), under
    which the ZNCC's optimum moves by a fraction of a pixel or more. Invariant to a gain and bias
    of either image, as ZNCC; like it, and unlike a free fit of the template by a quadratic, it
    counts a negative of the template as the worst match, not as a perfect one (a shift by half
    a period of a stripe or a checkerboard is no match).

    `c = E[t'q] / (E[q²] + ridge)`, the ridge-regularised least-squares coefficient of `q` in the
    template. `ridge` (default 0.1, against `E[q²] = 2` for Gaussian values) keeps it stable where
    the image's values take two levels (a printed marker, a page of text: there `q` vanishes and
    the loss is the ZNCC's). `robust`: `None` or an `AbstractRobust`, as `ZNCC` (the statistics,
    the map's coefficient among them, reweighted by the kernel). In
    `refine_corners` the coarser pyramid levels are solved with the ZNCC (`coarse_loss`).
    """

    uses_values: ClassVar[bool] = True
    ridge: float = eqx.field(default=0.1, static=True, converter=_number)

    def __check_init__(self):
        if not (isinstance(self.ridge, float) and np.isfinite(self.ridge) and self.ridge > 0):
            raise ValueError(f"`ridge` of QuadraticZNCC must be a positive finite number, got "
                             f"{self.ridge!r}")

    def coarse_loss(self) -> ZNCC:
        """The ZNCC, with this loss's robust kernel as `PixelLoss.coarse_loss` keeps it: on a
        coarse, blurred pyramid level a map that bends also fits some wrong alignments, and
        starts far off (beyond ~16 px for a 128-px template) then end in a wrong basin more often
        than with the straight map; the finest level, where the corners are fixed, uses the
        quadratic map."""
        return ZNCC(robust=self.robust).coarse_loss()

    def _plain_statistics(self, template: Array, warped: Array, mask: Array, valid: Array
                          ) -> tuple[Array, ...]:
        """Weight inside the image `()`, then the warped values' weighted mean and standard
        deviation, the template's, and the coefficients of `u` and `u² - 1` in `f(u)` `(C,)`
        each."""
        w2, inside = _inside(mask, valid)
        t_shift, t_scale = _shift_and_scale(template, w2)
        v_shift, v_scale = _shift_and_scale(warped, w2)
        # raw moments of the shifted and scaled values: one pass over the pixels, where moments
        # about the weighted means would need a second one
        s, x = (template - t_shift) / t_scale, (warped - v_shift) / v_scale
        x2 = jnp.square(x)

        def mean(a):
            return jnp.sum(before_reduction(w2[:, None] * a), axis=0) / inside

        ex, ex2, ex3, ex4 = mean(x), mean(x2), mean(x2 * x), mean(jnp.square(x2))
        es, es2, esx, esx2 = mean(s), mean(jnp.square(s)), mean(s * x), mean(s * x2)
        central2 = jnp.maximum(ex2 - jnp.square(ex), 0.0)
        var = central2 + _variance_floor(ex2, v_shift, v_scale)
        t_var = (jnp.maximum(es2 - jnp.square(es), 0.0)
                 + _variance_floor(es2, t_shift, t_scale))
        std, t_std = jnp.sqrt(var), jnp.sqrt(t_var)
        # the higher moments' ratios with the variances held above a floor (in the scaled units
        # the largest deviation is about 1, so only a flat patch, whose variance is its own
        # floor, ~1e-24, reaches it): a flat patch's variance squared, and the square of that in
        # the derivative, would underflow float32 to 0 and the ratios be 0 / 0
        moment_var = jnp.maximum(var, _MOMENT_VARIANCE_FLOOR)
        moment_std = jnp.sqrt(moment_var)
        moment_t_std = jnp.sqrt(jnp.maximum(t_var, _MOMENT_VARIANCE_FLOOR))
        skew = (ex3 - 3.0 * ex * ex2 + 2.0 * ex ** 3) / (moment_var * moment_std)
        kurtosis = ((ex4 - 4.0 * ex * ex3 + 6.0 * jnp.square(ex) * ex2 - 3.0 * ex ** 4)
                    / jnp.square(moment_var))
        corr = (esx - es * ex) / (moment_t_std * moment_std)  # E[t'u], the ZNCC
        # E[t'u²] = E[(s - E s)(x - E x)²] / (σ_s σ_x²)
        by_square = ((esx2 - 2.0 * ex * esx + jnp.square(ex) * es - es * central2)
                     / (moment_t_std * moment_var))
        # E[q²] >= 0 (Cauchy–Schwarz) up to rounding
        q_var = jnp.maximum(kurtosis - 1.0 - jnp.square(skew), 0.0)
        # |E[t'q]| <= sqrt(E[q²]), so |c| <= max over x of x / (x² + ridge): held there against
        # rounding (a nearly flat image's higher moments are mostly rounding)
        # a Python float: a NumPy float64 scalar would promote float32 statistics to float64
        bound = float(0.5 / np.sqrt(self.ridge))
        c = jnp.clip((by_square - skew * corr) / (q_var + self.ridge), -bound, bound)
        # u + c·q = (1 - c·skew)·u + c·(u² - 1), of variance 1 + c² E[q²] (u and q uncorrelated)
        norm = jax.lax.rsqrt(1.0 + jnp.square(c) * q_var)
        return (inside, ex * v_scale + v_shift, std * v_scale, es * t_scale + t_shift,
                t_std * t_scale, (1.0 - c * skew) * norm, c * norm)

    @staticmethod
    def _errors(template: Array, warped: Array, statistics: tuple[Array, ...]) -> Array:
        v_mean, v_std, t_mean, t_std, b, c = statistics[1:]
        u = _standardised(warped, v_mean, v_std)
        return b * u + c * (jnp.square(u) - 1.0) - _standardised(template, t_mean, t_std)


_LOSSES = {"ssd": SSD, "zncc": ZNCC, "quadratic_zncc": QuadraticZNCC}


def _choices(names: tuple, kind: str) -> str:
    return f"one of {names} or a persp_jax.{kind} instance"


def _as_robust(robust, robust_scale) -> AbstractRobust | None:
    if robust is None or isinstance(robust, AbstractRobust):
        return robust
    if isinstance(robust, str) and robust in _ROBUST_KERNELS:
        kernel = _ROBUST_KERNELS[robust]
        return kernel() if robust_scale is None else kernel(robust_scale)
    error = ValueError if isinstance(robust, str) else TypeError
    raise error(f"`robust` must be {_choices((*ROBUST, 'auto'), 'AbstractRobust')}, got "
                f"{robust!r}")


def as_loss(loss: str | AbstractLoss = "ssd",
            robust: str | AbstractRobust | None = None,
            robust_scale: float | Real[ArrayLike, ""] | None = None) -> AbstractLoss:
    """The loss object that `loss`, `robust` and `robust_scale` name.

    **Arguments:**
    - `loss`: `"ssd"`, `"zncc"`, `"quadratic_zncc"` (aliases of `SSD()`, `ZNCC()`,
      `QuadraticZNCC()`) or an `AbstractLoss` instance.
    - `robust`: `None`, `"geman_mcclure"`, `"charbonnier"`, `"huber"` (aliases of
      `GemanMcClure(robust_scale)`, `Charbonnier(robust_scale)`, `Huber(robust_scale)`), an
      `AbstractRobust` instance: the robust kernel of a built-in loss (a loss of your own applies
      its own); or `"auto"` (the refinement's default): `"geman_mcclure"` for a loss named by a
      string, and a loss object as it is, with its own kernel or none.
    - `robust_scale`: the scale of a kernel named by a string, in template standard deviations,
      from 1e-6 to 1e6; `None`: the kernel's default (`GemanMcClure` 0.5, `Charbonnier` and
      `Huber` 0.02). Given with no kernel named by a string (`robust=None`, a kernel object, or
      `"auto"` with a loss object), it is a `ValueError`: it would be ignored.

    **Raises:** `ValueError` for an unknown name, `TypeError` for an object of another type (both
    listing the choices), `ValueError` for a robust kernel that cannot apply (a loss of your own,
    or a built-in loss that already has one) and for a `robust_scale` outside `[1e-6, 1e6]` or
    one that would be ignored.
    """
    if robust_scale is not None:
        robust_scale = check_real(robust_scale, "robust_scale", low=_SCALE_RANGE[0],
                                  high=_SCALE_RANGE[1])
    given = robust
    if isinstance(robust, str) and robust == "auto":
        robust = "geman_mcclure" if isinstance(loss, str) else None
    if robust_scale is not None and not isinstance(robust, str):
        why = ("a loss object keeps its own kernel" if isinstance(given, str)
               else f"`robust={given!r}` names no kernel")
        raise ValueError(f"`robust_scale` is the scale of a robust kernel named by a string, "
                         f"and would be ignored: {why}")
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
        raise ValueError(f"`robust` applies to the built-in losses (SSD, ZNCC, QuadraticZNCC); "
                         f"the loss {type(loss).__name__} must apply its own robust kernel, got "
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
    robust: RobustName | Literal["auto"] | AbstractRobust | None = None,
    robust_scale: float | Real[ArrayLike, ""] | None = None,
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
    count as 0; a pixel whose template (or warped) value is NaN or infinite counts as masked
    out (or invalid).
    - `loss`: `"ssd"`, `"zncc"`, `"quadratic_zncc"` or an `AbstractLoss`; `robust`: `None`,
      `"geman_mcclure"`, `"charbonnier"`, `"huber"`, `"auto"` or an `AbstractRobust`;
      `robust_scale`: the scale of a kernel named by a string, in template standard deviations
      (`None`: the kernel's default); see `as_loss`.

    **Returns:** residuals, 1-D: for the built-in losses shape `(N·C,)`, pixel-major. Finite for
    any finite input, including all-zero weights (residuals 0) and flat patches.
    """
    loss = as_loss(loss, robust, robust_scale)
    template, warped, mask, valid = check_pixel_arrays(template=template, warped=warped,
                                                       mask=mask, valid=valid)
    mask, valid = unit_weights(mask), unit_weights(valid)
    # a pixel whose template or warped value is not finite leaves the loss as a masked or
    # invalid one (double where: 0·NaN would still be NaN in every normalised residual)
    template_ok = jnp.all(jnp.isfinite(template), axis=-1)
    warped_ok = jnp.all(jnp.isfinite(warped), axis=-1)
    return loss.residuals(jnp.where(template_ok[..., None], template, 0.0),
                          jnp.where(warped_ok[..., None], warped, 0.0),
                          jnp.where(template_ok, mask, 0.0), jnp.where(warped_ok, valid, 0.0))


def unit_weights(weights: Array) -> Array:
    """`weights` clipped to `[0, 1]`, non-finite ones 0: the domain every loss assumes (squared
    weights of 1e30 would overflow; a 0/255 mask reads as 0/1)."""
    return jnp.where(jnp.isfinite(weights), jnp.clip(weights, 0.0, 1.0), 0.0)
