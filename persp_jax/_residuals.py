"""The photometric residual of one pyramid level as a function of the 8 corner coordinates.

The residual of template pixel `(u, v)` (level-0 template pixels) is the loss of `losses.py`
between its template value and the image sampled at `H(corners) · (u, v)`, divided by `2**l` to
get level-`l` image pixels (`pyramid.to_level`).

Coordinates: the solver's unknowns `y` are the corners in level-`l` pixels (`to_level` of the
level-0 corners), so at every level the Jacobian has the scale of that level's pixels, and the
damping and tolerances of the solver mean the same thing at every level.

Jacobian. A Gauss–Newton solver needs `∂r/∂y`, `N × 8`: by the chain rule the image gradient at
the warped positions times `∂(warped position)/∂y`. `sampling.sample_with_gradient` gives the
first factor from the very taps the value was computed from (one gather serves value and
derivative: the exact derivative of the bilinear interpolant, as `sample`'s custom JVP), and the
second is elementwise arithmetic on the 3×3 homography. Being the exact derivative of the
residual, it keeps the Levenberg–Marquardt model, its step acceptance and the implicit adjoint
consistent with the loss (a smoothed image gradient, as in Lucas–Kanade, converged to a point
that is not the loss minimum where residuals stay non-zero, and the solver then stalled
rejecting steps).

`LevelResidual.__call__` carries a custom JVP that forms that Jacobian once, as a dense `8 × M`
matrix (`value_and_jacobian` applies the chain rule in closed form: per-pixel image and loss
derivatives, the loss's global sums by reverse mode, the warped positions' derivatives from the
homography's `9 × 8` Jacobian), and answers every tangent with a matrix-vector product. With
JAX's own linearisation each application of the linearisation (optimistix's solvers apply it many
times per step) re-ran the per-pixel tangent arithmetic of the warp, the sampling and the loss,
and it closed over a dozen per-pixel intermediates carried through the solver's loop; the dense
matrix makes each application a small matmul. Tangents of the data (template, image, mask: the
implicit adjoint's) go through the plain residual's JVP, only when they are non-zero.

The default solver (`levenberg_marquardt.NormalEquationsLevenbergMarquardt`) does not linearise
at all: it takes `normal_equations`, the residuals with `JᵀJ` and `Jᵀr` from that same matrix,
formed only for a step that will use them.

With `blur_grid` (the finest level with `refine_corners(..., polish=False)`) the sampled values
are blurred on the template's grid before the loss, and their derivatives with them.

Speed on XLA:CPU (`_xla.py`): the template's own statistics are computed once per level
(`level_data`), the per-pixel samples, geometry and per-residual coefficients are materialised
once each, and the loss's sums read their operand through `before_reduction`; the normal
equations are formed in `y`'s 8 coordinates rather than through H's 9 entries.

The loss is an object (`losses.AbstractLoss`), a field of `LevelResidual`, as are the sampler's
settings (`mode`, `padding`): the plain residual and the Jacobian read them from there. The
closed form above holds for the built-in losses (`losses.PixelLoss`: per pixel given a few sums);
any other loss gets its Jacobian by forward-mode autodiff of the plain residual, one tangent per
corner coordinate (`jax.jacfwd`), and `__call__` is then the plain residual.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
from jax import Array
from jax.custom_derivatives import SymbolicZero

from ._checks import check_choice
from ._xla import before_reduction, materialised
from .losses import AbstractLoss, PixelLoss, template_statistics
from .pyramid import blur_axes, from_level, normalised, to_level
from .sampling import MODES, PADDINGS, Mode, Padding, sample, sample_with_gradient
from .synthesis import rectangle_to_quad, template_corners, transform_points

# Width, in level pixels, of the ramp over which a sample's weight falls from 1 to 0 as it
# approaches the border of the image (the line through the outermost pixel centres).
_BORDER_RAMP = 1.0
# ... and the extra distance, in level pixels, at which `LevelResidual.inside_ramp` counts a
# template as clear of that ramp: far more than the rounding of a warped position.
_INSIDE_MARGIN = 0.01


def _ramp(distance: Array) -> Array:
    """Smoothstep from 0 (at or beyond the border) to 1 (`_BORDER_RAMP` inside): C¹."""
    s = jnp.clip(distance / _BORDER_RAMP, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


class LevelData(eqx.Module):
    """The arrays one level's residual needs (passed to the solver as `args`, never closed over).

    - `template`: template values at this level, `(N, C)`; `mask`: their mask, `(N,)`.
    - `grid`: where those pixels are, in level-0 template pixels, `(N, 2)`.
    - `image`: this level's image, `(H_l, W_l, C)`.
    - `template_stats`: `losses.template_statistics(template, mask)`, computed once per level
      (`level_data`) rather than at every residual evaluation (used by the built-in losses).
    """

    template: Array
    mask: Array
    grid: Array
    image: Array
    template_stats: tuple[Array, Array]


def level_data(template: Array, mask: Array, grid: Array, image: Array) -> LevelData:
    """`LevelData` with its template statistics."""
    return LevelData(template, mask, grid, image, template_statistics(template, mask))


class LevelResidual(eqx.Module):
    """`fn(y, data) -> residuals` for `optimistix.least_squares`, with the options; `y` are the
    corners in level-`level` pixels.

    `loss`: a `losses.AbstractLoss`. `mode`, `padding`: how the image is sampled
    (`sampling.sample`'s options; the padding one of `"zeros"`, `"border"`, `"reflection"`). The
    default `"border"` keeps values and derivatives continuous at the image's border, where the
    validity ramp, not the padding, takes the samples out of the loss.

    `warped` also gives the per-pixel validity (for the coverage of the template in the image).

    `blur_grid`: `None`, or the `(h, w)` grid of the template pixels (`N = h·w`, row-major), on
    which the image values are blurred after sampling (`pyramid.blur`, border reflected): the
    residual then compares the blurred template with the *warped image blurred in the template's
    frame*. That is a smooth loss (as a blurred image is) whose optimum is still the true warp for
    any homography, where a blur of the image before the warp commutes with translations only.
    The template given in the data must be blurred the same way. The validity stays per pixel:
    within the blur's 2 pixels of the image border, a template pixel's blurred value takes in
    border-clamped samples.
    """

    level: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    loss: AbstractLoss
    blur_grid: tuple[int, int] | None = eqx.field(static=True, default=None)
    mode: Mode = eqx.field(static=True, default="bilinear")
    padding: Padding = eqx.field(static=True, default="border")

    def __check_init__(self):
        if not isinstance(self.loss, AbstractLoss):
            raise TypeError(f"`loss` must be a persp_jax.AbstractLoss, got {self.loss!r}")
        check_choice(self.mode, "mode", MODES)
        # `sample_with_gradient`'s paddings
        check_choice(self.padding, "padding", PADDINGS[:3])

    @property
    def grid_shape(self) -> tuple[int, int]:
        """The `(h, w)` of this level's template: `pyramid.pyr_down`'s `(n + 1) // 2` per level."""
        height, width = self.height, self.width
        for _ in range(self.level):
            height, width = (height + 1) // 2, (width + 1) // 2
        return height, width

    def positions(self, homography: Array, data: LevelData) -> tuple[Array, Array]:
        """Where the template pixels land, in this level's pixels `(N, 2)`, and whether they have
        an image (`transform_points`' flag) `(N,)`: the one perspective divide, which the
        Jacobian differentiates too."""
        points, finite = transform_points(homography, data.grid, return_valid=True)
        return to_level(points, self.level), finite

    def homography(self, y: Array) -> Array:
        """The `3 × 3` homography from the level-0 template frame to level-0 image pixels."""
        corners = from_level(y, self.level)
        return rectangle_to_quad((self.height, self.width), corners)

    def validity(self, x: Array, y: Array, finite: Array, data: LevelData) -> Array:
        """The samples' validity `(N,)` at the level positions `x`, `y`: 0 outside the image (or
        where `finite` is False: the position, or the sample, is not finite), ramping to 1 over
        `_BORDER_RAMP` inside it."""
        height, width = data.image.shape[:2]
        inside = _ramp(x) * _ramp(width - 1 - x) * _ramp(y) * _ramp(height - 1 - y)
        return jnp.where(finite, inside, 0.0)

    def smoothed(self, values: Array, weights: Array) -> Array:
        """`values` `(..., N, C)` blurred over `blur_grid` as a normalised convolution with the
        template pixels' `weights` `(N,)` (the mask): `blur(w·v) / blur(w)`, so that no value of
        a masked-out pixel reaches its neighbours (the template must be blurred the same way,
        `refine._normalised`); 0 where the window weighs nothing. Unchanged without a
        `blur_grid`."""
        if self.blur_grid is None:
            return values
        weighted = values * weights[:, None]
        grid = weighted.reshape(*values.shape[:-2], *self.blur_grid, values.shape[-1])
        total = blur_axes(weights.reshape(self.blur_grid), (0, 1)).reshape(-1, 1)
        return normalised(blur_axes(grid, (-3, -2)).reshape(values.shape), total)

    def finite_samples(self, values: Array, finite: Array, weights: Array
                       ) -> tuple[Array, Array]:
        """`values` `(N, C)` with those that are not finite (they weigh a NaN or Inf image pixel)
        set to 0, and `finite` `(N,)` cleared there, and where a blur over `blur_grid` takes such
        a sample in with a positive weight (`weights` `(N,)`): these pixels leave the loss as
        those outside the image do (a validity of 0 alone would not stop a NaN: 0·NaN is NaN)."""
        ok = jnp.all(jnp.isfinite(values), axis=-1)
        values = jnp.where(ok[:, None], values, 0.0)
        if self.blur_grid is not None:
            # a sum of non-negative terms: 0 exactly when no weighted sample was lost
            lost = jnp.where(ok, 0.0, weights).astype(values.dtype).reshape(self.blur_grid)
            ok = blur_axes(lost, (0, 1)).reshape(-1) == 0
        return values, finite & ok

    def warped(self, y: Array, data: LevelData) -> tuple[Array, Array]:
        """The image values where the template pixels land `(N, C)` (blurred over `blur_grid`,
        if any), and their validity `(N,)`.

        `y` are the corners in this level's pixels (`pyramid.to_level` of the level-0 corners):
        so the Jacobian's scale, and the solver's tolerances on `y`, are those of the level.
        """
        positions, finite = self.positions(self.homography(y), data)
        x, y_pos = positions.T
        values, _ = sample(data.image, x, y_pos, mode=self.mode, padding=self.padding)
        values, finite = self.finite_samples(values, finite, data.mask)
        return self.smoothed(values, data.mask), self.validity(x, y_pos, finite, data)

    def __call__(self, y: Array, data: LevelData) -> Array:
        """The residuals `(M,)`, differentiable w.r.t. `y` through the dense Jacobian (the
        built-in losses), or by JAX's own rules (any other)."""
        if isinstance(self.loss, PixelLoss):
            return _residual_with_jacobian(self, y, data)
        return self.plain(y, data)

    def plain(self, y: Array, data: LevelData) -> Array:
        """The residuals `(N·C,)`, differentiated by JAX's own rules."""
        return self.residuals(*self.warped(y, data), data)

    def residuals(self, values: Array, valid: Array, data: LevelData) -> Array:
        """The residuals `(M,)` of the image values `values` `(N, C)` with validity `valid`: the
        loss's, on this level's `(h, w)` grid."""
        if isinstance(self.loss, PixelLoss):
            stats = self.loss.statistics(data.template, values, data.mask, valid)
            return self.loss.pixel_residuals(data.template, values, data.mask, valid, stats,
                                             data.template_stats)
        shape = self.grid_shape
        if data.mask.size != shape[0] * shape[1]:
            raise ValueError(f"the level-{self.level} data have {data.mask.size} template pixels, "
                             f"not the {shape} of a {(self.height, self.width)} template")
        r = self.loss.residuals(data.template.reshape(*shape, -1), values.reshape(*shape, -1),
                                data.mask.reshape(shape), valid.reshape(shape))
        return jnp.reshape(r, -1)

    def value_and_jacobian(self, y: Array, data: LevelData) -> tuple[Array, Array]:
        """The residuals `(M,)` and their Jacobian w.r.t. the flattened `y`, transposed: `(8, M)`
        (the layout XLA:CPU forms the normal equations fastest from; `(M, 8)` also cost it a
        transpose)."""
        r, jacobian = self._linearisation(y, data)
        return r, jacobian()

    def _generic_linearisation(self, y: Array, data: LevelData
                               ) -> tuple[Array, Callable[[], Array]]:
        """`_linearisation` for any loss: forward mode through the plain residual."""
        r = self.plain(y, data)
        return r, lambda: jax.jacfwd(self.plain)(y, data).reshape(r.size, y.size).T

    def normal_equations(self, y: Array, data: LevelData,
                         needed: Callable[[Array], Array] | None = None
                         ) -> tuple[Array, Array, Array]:
        """The residuals `r` `(M,)` and the Gauss–Newton normal equations at `y`: `JᵀJ`
        `(8, 8)` and `Jᵀr` `(8,)`, `J` the residuals' Jacobian w.r.t. the flattened `y`
        (`value_and_jacobian`). For `levenberg_marquardt.NormalEquationsLevenbergMarquardt`.

        `needed(r)`, if given, says (a `()` bool) whether the normal equations will be used: where
        not (a rejected or a final step), they are zeros and the Jacobian is never formed (a
        `lax.cond`: under a batched `jax.vmap` that steps in lockstep, both branches run).
        """
        r, jacobian = self._linearisation(y, data)

        def formed():
            jac = jacobian()
            highest = jax.lax.Precision.HIGHEST
            return jnp.matmul(jac, jac.T, precision=highest), jnp.matmul(jac, r, precision=highest)

        if needed is None:
            return r, *formed()
        jtj, jtr = jax.lax.cond(needed(r), formed, lambda: (jnp.zeros((y.size, y.size), r.dtype),
                                                            jnp.zeros(y.size, r.dtype)))
        return r, jtj, jtr

    def _linearisation(self, y: Array, data: LevelData) -> tuple[Array, Callable[[], Array]]:
        """The residuals `(M,)`, and a function forming their Jacobian `(8, M)` (so that it can be
        formed only where needed: the sums' and the loss's derivatives are traced there too).

        The chain rule in closed form, split at the warped positions and at the loss's sums:

        - a position `p = (H·g)/w` (`g = (u, v, 1)` the template pixel) moves with `y` as
          `∂x/∂y = (∂H₀/∂y·g - x ∂H₂/∂y·g)/w`, likewise `y` with `H₁` (`Hᵢ` the rows of the
          homography, whose `9 × 8` Jacobian is one per problem): `(8, N)` per axis;
        - the sample and its validity are per pixel: `sample_with_gradient` gives the sample's
          derivatives from the taps of its value, a JVP per axis the validity's; a blur over
          `blur_grid` is linear, so it blurs the samples' 8 rows of derivatives as the samples;
          the validity's part is only formed where some template pixel lands in the image's
          border ramp (`inside_ramp` false: a `lax.cond`, which under a batched `jax.vmap`
          that steps in lockstep computes both branches);
        - the loss is per pixel given its few sums (`PixelLoss.statistics`), whose own
          derivatives are a reverse pass each.

        The 8 rows are then elementwise products and one small matmul: no per-column pass of the
        sampling or the loss. Formed in `y`'s 8 coordinates directly rather than through the
        homography's 9 entries, which cost an `(8 × 9) · (9 × M)` product more.
        """
        if not isinstance(self.loss, PixelLoss):
            return self._generic_linearisation(y, data)
        # the homography and its 8 tangents from one trace of the closed form (`jax.jacfwd`
        # would trace the primal a second time, and every op is a fixed cost per solver step)
        basis = jnp.eye(y.size, dtype=y.dtype).reshape(y.size, *y.shape)
        homography, d_h = jax.vmap(lambda t: jax.jvp(self.homography, (y,), (t,)),
                                   out_axes=(None, -1))(basis)
        # materialised: XLA:CPU would otherwise fuse the tail of its computation into every
        # element of the (8, N) rows that broadcast it
        d_h = materialised(d_h)  # (3, 3, 8)
        # level pixels per unit of H·g, `2⁻ˡ / w`, as the plain residual divides (by 1 where a
        # point has no image): its x's derivative w.r.t. H₀₂
        (positions, finite), (d_positions, _) = jax.jvp(
            lambda h: self.positions(h, data), (homography,),
            (jnp.zeros_like(homography).at[0, 2].set(1.0),))
        per_w = d_positions[:, 0]
        u, v = data.grid[:, 0], data.grid[:, 1]
        x0, y0 = (jnp.where(finite, p, 0.0) for p in from_level(positions, self.level).T)

        # the per-pixel geometry as one buffer: XLA:CPU otherwise recomputes it (the perspective
        # divide included) for each of the 8 rows of every consumer
        geometry = materialised(jnp.stack([u * per_w, v * per_w, per_w, x0, y0]))
        g_per_w, x0, y0 = geometry[:3], geometry[3], geometry[4]  # (3, N), (N,), (N,)

        def row_along_y(i):  # ∂(Hᵢ·g)/∂y / w, (8, N)
            return sum(d_h[i, j][:, None] * g_per_w[j] for j in range(3))

        x, y_pos = positions.T
        values, d_values_x, d_values_y = sample_with_gradient(data.image, x, y_pos,
                                                              mode=self.mode,
                                                              padding=self.padding)
        # (the sampler's derivatives of a non-finite value are 0 already)
        values, finite = self.finite_samples(values, finite, data.mask)
        valid = self.validity(x, y_pos, finite, data)
        # every per-pixel sample as one buffer too: else the sampling (its gathers included) is
        # recomputed inside each consumer
        c = values.shape[-1]
        state = materialised(jnp.concatenate([values.T, d_values_x.T, d_values_y.T,
                                              valid[None]]))
        values, d_values_x, d_values_y = state[:c].T, state[c:2 * c].T, state[2 * c:3 * c].T
        valid = state[3 * c]

        def along_y(d_x, d_y):  # derivatives w.r.t. x and y, (N, K) -> w.r.t. y, (8, N, K)
            # formed where used, inside `lax.cond`'s branches: computed outside, they would be
            # buffers passed in
            d_w = row_along_y(2)
            d_x_position, d_y_position = row_along_y(0) - x0 * d_w, row_along_y(1) - y0 * d_w
            return d_x * d_x_position[:, :, None] + d_y * d_y_position[:, :, None]

        def sums_along_y(s_x, s_y):  # Σ over the pixels of along_y, (P, N) each -> (P, 8)
            # through H's 9 entries: one (3P, N) · (N, 3) product
            d = jnp.matmul(jnp.concatenate([s_x, s_y, -(s_x * x0 + s_y * y0)]), g_per_w.T,
                           precision=jax.lax.Precision.HIGHEST)
            return d.reshape(3, -1, 3).transpose(1, 0, 2).reshape(-1, 9) @ d_h.reshape(9, -1)

        pixel = functools.partial(self.loss.pixel_residuals, template_stats=data.template_stats)
        # the sums of the (smoothed) values, and their gradients w.r.t. every smoothed value and
        # validity: (P, N, C), (P, N)
        smoothed_values = self.smoothed(values, data.mask)
        stats, vjp_stats = jax.vjp(
            lambda s, m: self.loss.statistics(data.template, s, data.mask, m),
            smoothed_values, valid)
        flat_stats, unravel = jax.flatten_util.ravel_pytree(stats)
        basis = jnp.eye(flat_stats.size, dtype=flat_stats.dtype)
        r, lin_pixel = jax.linearize(
            lambda v, m: pixel(data.template, v, data.mask, m, stats), smoothed_values, valid)

        def jacobian():
            g_values, g_valid = jax.vmap(lambda e: vjp_stats(unravel(e)))(basis)
            # residual (n, c) depends on value (n, c) and validity n only (besides the sums): its
            # derivatives w.r.t. them, (M,) each, with the sums held
            by_value = lin_pixel(jnp.ones_like(smoothed_values), jnp.zeros_like(valid))
            by_valid = lin_pixel(jnp.zeros_like(smoothed_values), jnp.ones_like(valid))
            # the residuals' derivatives w.r.t. the sums, (P, M)
            lin_stats = jax.linearize(
                lambda s: pixel(data.template, smoothed_values, data.mask, valid, s), stats)[1]
            through_stats = jax.vmap(lambda e: lin_stats(unravel(e)))(basis)
            # the per-residual coefficients as a buffer too: else XLA:CPU fuses their per-pixel
            # computation (the loss's derivative) into each of the 8 rows below
            coefficients = materialised(jnp.concatenate([by_value[None], by_valid[None],
                                                         through_stats]))
            by_value, by_valid, through_stats = (coefficients[0], coefficients[1],
                                                 coefficients[2:])
            return jax.lax.cond(self.inside_ramp(homography, data),
                                functools.partial(through_values, g_values, by_value,
                                                  through_stats),
                                functools.partial(with_validity, g_values, g_valid, by_value,
                                                  by_valid, through_stats))

        def through_values(g_values, by_value, through_stats):
            # ∂r/∂y through the values, (8, M): pixel-major residuals; the blur (if any) is
            # linear, so it applies to the values' derivatives as to the values
            rows = self.smoothed(along_y(d_values_x, d_values_y), data.mask)  # (8, N, C)
            jac = by_value * rows.reshape(8, -1)
            if not self.loss.uses_values:
                return jac
            # ... and through the sums' dependence on them (`g_values`: their gradients w.r.t.
            # the smoothed values)
            if self.blur_grid is None:
                d_stats = sums_along_y(*(jnp.sum(g_values * d, axis=-1)
                                         for d in (d_values_x, d_values_y)))
            else:
                # against the blurred rows: the blur's transpose of the P gradients, into which
                # XLA:CPU fused their per-pixel computation once for each of its taps, is not
                # formed
                d_stats = jnp.einsum("pnc,knc->pk", g_values, rows,
                                     precision=jax.lax.Precision.HIGHEST)
            return jac + jnp.matmul(d_stats.T, through_stats,
                                    precision=jax.lax.Precision.HIGHEST)

        def with_validity(g_values, g_valid, by_value, by_valid, through_stats):
            # ... plus through the validity, near the image's border: each pixel's validity
            # serves its C channels
            ones = jnp.ones_like(x)
            d_valid = materialised(jnp.stack([
                jax.jvp(lambda x: self.validity(x, y_pos, finite, data), (x,), (ones,))[1],
                jax.jvp(lambda y_pos: self.validity(x, y_pos, finite, data), (y_pos,),
                        (ones,))[1]]))
            d_valid_x, d_valid_y = d_valid[0], d_valid[1]
            by_position = along_y(d_valid_x[:, None], d_valid_y[:, None])[..., 0]
            d_stats = sums_along_y(g_valid * d_valid_x, g_valid * d_valid_y)
            return (through_values(g_values, by_value, through_stats)
                    + by_valid * jnp.repeat(by_position, c, axis=-1)
                    + jnp.matmul(d_stats.T, through_stats, precision=jax.lax.Precision.HIGHEST))

        # The validity is 1, and its derivative 0, wherever the warped template lies wholly
        # inside the image's ramp: that part is skipped then
        return r, jacobian

    def inside_ramp(self, homography: Array, data: LevelData) -> Array:
        """Whether every template pixel lands at least `_BORDER_RAMP` (plus a rounding margin)
        inside the image, where its validity is 1 with zero derivative: `()` bool.

        From the template's 4 corners: where `w` has one sign at all of them (it is affine in
        the template pixel, so then it keeps that sign over the template), the template's image
        is the convex quad of the corners' images."""
        corners = template_corners((self.height, self.width), homography.dtype)
        w = corners @ homography[2, :2] + homography[2, 2]
        points, finite = transform_points(homography, corners, return_valid=True)
        x, y = to_level(points, self.level).T
        height, width = data.image.shape[:2]
        margin = _BORDER_RAMP + _INSIDE_MARGIN
        return ((jnp.all(w > 0) | jnp.all(w < 0)) & jnp.all(finite)
                & jnp.all((x >= margin) & (x <= width - 1 - margin)
                          & (y >= margin) & (y <= height - 1 - margin)))

    def loss_and_coverage(self, y: Array, data: LevelData) -> tuple[Array, Array]:
        """The loss (`Σ r² / Σ mask²`) and the fraction of the template's weight inside the image,
        from one warp."""
        values, valid = self.warped(y, data)
        r = self.residuals(values, valid, data)
        mask2 = jnp.square(data.mask)
        total = jnp.sum(mask2)
        loss = jnp.sum(jnp.square(before_reduction(r))) / jnp.maximum(total, 1.0)
        inside = jnp.sum(before_reduction(mask2 * jnp.square(valid)))
        return loss, inside / jnp.maximum(total, 1e-12)


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _residual_with_jacobian(residual: LevelResidual, y: Array, data: LevelData) -> Array:
    return residual.plain(y, data)


def _residual_jvp(residual: LevelResidual, primals, tangents):
    y, data = primals
    t_y, t_data = tangents
    if _is_zero(t_y):
        r = residual.plain(y, data)
        t_out = jnp.zeros_like(r)
    else:
        r, jac = residual.value_and_jacobian(y, data)
        t_out = t_y.reshape(-1) @ jac
    if not all(_is_zero(t) for t in jax.tree.leaves(t_data, is_leaf=_is_zero)):
        # the plain JVP needs every data tangent; the zero ones are cheap to make here
        t_data = jax.tree.map(lambda t, p: jnp.zeros_like(p) if _is_zero(t) else t, t_data, data,
                              is_leaf=_is_zero)
        t_out = t_out + jax.jvp(lambda d: residual.plain(y, d), (data,), (t_data,))[1]
    return r, t_out


_residual_with_jacobian.defjvp(_residual_jvp, symbolic_zeros=True)
