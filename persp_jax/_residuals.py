"""The photometric residual of one pyramid level as a function of the 8 corner coordinates.

The residual of template pixel `(u, v)` (level-0 template pixels) is the loss of `losses.py`
between its template value and the image sampled at `H(corners) · (u, v)`, divided by `2**l` to
get level-`l` image pixels (`pyramid.to_level`).

Coordinates: the solver's unknowns `y` are the corners in level-`l` pixels (`to_level` of the
level-0 corners), so at every level the Jacobian has the scale of that level's pixels, and the
damping and tolerances of the solver mean the same thing at every level.

Jacobian. A Gauss–Newton solver needs `∂r/∂y`, `N × 8`: by the chain rule the image gradient at
the warped positions times `∂(warped position)/∂y`. `sampling.sample`'s custom JVP gives the first
factor from the very taps the value was computed from (one gather serves value and derivative: the
exact derivative of the bilinear interpolant), and the second is elementwise arithmetic on the 3×3
homography. Being the exact derivative of the residual, it keeps the Levenberg–Marquardt model,
its step acceptance and the implicit adjoint consistent with the loss (a smoothed image gradient,
as in Lucas–Kanade, converged to a point that is not the loss minimum where residuals stay
non-zero, and the solver then stalled rejecting steps).

`LevelResidual.__call__` carries a custom JVP that forms that Jacobian once, as a dense matrix
(kept as `8 × N`; `value_and_jacobian` applies the chain rule in closed form: per-pixel image and
loss derivatives from 2 tangents, the loss's global sums by reverse mode, and the homography's
`9 × 8` Jacobian, joined by matmuls), and answers every tangent with a matrix-vector product.
optimistix linearises the residual at every step and then applies the
linearisation many times (8 columns to materialise it for the normal equations, the predicted
reduction of the trust region, ...): with JAX's own linearisation each application re-ran the
per-pixel tangent arithmetic of the warp, the sampling and the loss, and it closed over a dozen
per-pixel intermediates carried through the solver's loop; the dense matrix makes each application
a small matmul (20 steps at the finest level of a 128-px template: 290 -> 40 ms). Tangents of the
data (template, image, mask: the implicit adjoint's) go through the plain residual's JVP, only when
they are non-zero.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
from jax import Array
from jax.custom_derivatives import SymbolicZero

from .losses import photometric_residuals, pixel_residuals, residual_statistics
from .pyramid import from_level, to_level
from .sampling import sample
from .synthesis import quad_to_quad, transform_points
from .warp import template_corners

# Width, in level pixels, of the ramp over which a sample's weight falls from 1 to 0 as it
# approaches the border of the image (the line through the outermost pixel centres).
_BORDER_RAMP = 1.0


def _ramp(distance: Array) -> Array:
    """Smoothstep from 0 (at or beyond the border) to 1 (`_BORDER_RAMP` inside): C¹."""
    s = jnp.clip(distance / _BORDER_RAMP, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


class LevelData(eqx.Module):
    """The arrays one level's residual needs (passed to the solver as `args`, never closed over).

    - `template`: template values at this level, `(N, C)`; `mask`: their mask, `(N,)`.
    - `grid`: where those pixels are, in level-0 template pixels, `(N, 2)`.
    - `image`: this level's image, `(H_l, W_l, C)`.
    """

    template: Array
    mask: Array
    grid: Array
    image: Array


class LevelResidual(eqx.Module):
    """`fn(y, data) -> residuals` for `optimistix.least_squares`, with the static options; `y`
    are the corners in level-`level` pixels.

    `warped` also gives the per-pixel validity (for the coverage of the template in the image).
    """

    level: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    width: int = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    robust: str | None = eqx.field(static=True)
    robust_scale: float = eqx.field(static=True)

    def homography(self, y: Array) -> Array:
        """The `3 × 3` homography from the level-0 template frame to level-0 image pixels."""
        corners = from_level(y, self.level)
        return quad_to_quad(template_corners((self.height, self.width), corners.dtype), corners)

    def positions(self, y: Array, data: LevelData) -> tuple[Array, Array, Array, Array, Array]:
        """Where the template pixels land, in this level's pixels: `x`, `y` `(N,)`; whether
        they have a finite image `(N,)`; the derivative of `(x, y)` w.r.t. the homography's 9
        entries, `(2, 9, N)`; and the homography's `9 × 8` Jacobian w.r.t. the flattened `y`
        (one per problem: their product is the `2 × 8` derivative of each position)."""
        homography = self.homography(y)
        points, finite = transform_points(homography, data.grid, return_valid=True)
        d_h = jax.jacfwd(self.homography)(y).reshape(9, y.size)
        # d(H·g) = dH·g, and the perspective divide of `transform_points` (by `w` where finite,
        # by 1 elsewhere): d(p/w) = (d p - (p/w) d w) / w
        u, v = data.grid[:, 0], data.grid[:, 1]
        w = jnp.where(finite, homography[2, 0] * u + homography[2, 1] * v + homography[2, 2], 1.0)
        g = jnp.stack([u, v, jnp.ones_like(u)]) * (0.5 ** self.level / w)  # (3, N)
        zero = jnp.zeros_like(g)
        x0, y0 = (jnp.where(finite, p, 0.0) for p in points.T)
        d_points = jnp.stack([jnp.concatenate([g, zero, -x0 * g]),
                              jnp.concatenate([zero, g, -y0 * g])])
        points = to_level(points, self.level)
        return points[:, 0], points[:, 1], finite, d_points, d_h

    def sampled(self, x: Array, y: Array, finite: Array, data: LevelData) -> tuple[Array, Array]:
        """The image values at the level positions `x`, `y` `(N, C)`, and their validity `(N,)`."""
        height, width = data.image.shape[:2]
        inside = (_ramp(x) * _ramp(width - 1 - x) * _ramp(y) * _ramp(height - 1 - y))
        values, _ = sample(data.image, x, y, padding="border")
        return values, jnp.where(finite, inside, 0.0)

    def warped(self, y: Array, data: LevelData) -> tuple[Array, Array]:
        """The image values where the template pixels land `(N, C)`, and their validity `(N,)`.

        `y` are the corners in this level's pixels (`pyramid.to_level` of the level-0 corners):
        so the Jacobian's scale, and the solver's tolerances on `y`, are those of the level.
        """
        points, finite = transform_points(self.homography(y), data.grid, return_valid=True)
        points = to_level(points, self.level)
        return self.sampled(points[:, 0], points[:, 1], finite, data)

    def __call__(self, y: Array, data: LevelData) -> Array:
        """The residuals `(N·C,)`, differentiable w.r.t. `y` through the dense Jacobian."""
        return _residual_with_jacobian(self, y, data)

    def plain(self, y: Array, data: LevelData) -> Array:
        """The residuals `(N·C,)`, differentiated by JAX's own rules."""
        values, valid = self.warped(y, data)
        return photometric_residuals(data.template, values, data.mask, valid, loss=self.loss,
                                     robust=self.robust, robust_scale=self.robust_scale)

    def value_and_jacobian(self, y: Array, data: LevelData) -> tuple[Array, Array]:
        """The residuals `(M,)` and their Jacobian w.r.t. the flattened `y`, transposed: `(8, M)`
        (the layout the columns are assembled in; `(M, 8)` cost XLA:CPU a transpose).

        The chain rule in closed form, split at the warped positions and at the loss's sums:
        `positions` gives the `2 × 8` derivative of each pixel's position (from the homography's
        `9 × 8` Jacobian); the sampling and the ramp are per pixel, so 2 tangents (`x`, `y`)
        give their derivatives; the loss is per pixel given its few sums (`residual_statistics`),
        whose own derivatives are a reverse pass each. The 8 columns are then a matmul and
        elementwise products, with no per-column pass of the sampling or the loss."""
        x, y_pos, finite, d_points, d_h = self.positions(y, data)
        options = {"loss": self.loss}
        pixel = functools.partial(pixel_residuals, loss=self.loss, robust=self.robust,
                                  robust_scale=self.robust_scale)
        (values, valid), lin_sampled = jax.linearize(
            lambda x, y: self.sampled(x, y, finite, data), x, y_pos)
        ones, zeros = jnp.ones_like(x), jnp.zeros_like(x)
        # per-pixel derivatives of (values, valid) w.r.t. x and y: stacked (2, N, C), (2, N)
        d_values, d_valid = jax.vmap(lin_sampled)(jnp.stack([ones, zeros]),
                                                  jnp.stack([zeros, ones]))
        stats, vjp_stats = jax.vjp(
            lambda v, m: residual_statistics(data.template, v, data.mask, m, **options),
            values, valid)
        r, lin_pixel = jax.linearize(
            lambda v, m: pixel(data.template, v, data.mask, m, stats), values, valid)
        # ∂r/∂(x, y) with the sums held: (2, M)
        direct = jax.vmap(lin_pixel)(d_values, d_valid)
        # the sums' derivatives w.r.t. every pixel's x and y: (P, 2, N)
        flat_stats, unravel = jax.flatten_util.ravel_pytree(stats)
        basis = jnp.eye(flat_stats.size, dtype=flat_stats.dtype)
        g_values, g_valid = jax.vmap(lambda e: vjp_stats(unravel(e)))(basis)
        d_stats_d_points = (jnp.sum(g_values[:, None] * d_values[None], axis=-1)
                            + g_valid[:, None] * d_valid[None])
        # the sums' derivatives w.r.t. H, (P, 9), and the residuals' w.r.t. the sums, (P, M)
        d_stats = jnp.sum(d_stats_d_points[:, 0, None] * d_points[0]
                          + d_stats_d_points[:, 1, None] * d_points[1], axis=-1)
        lin_stats = jax.linearize(
            lambda s: pixel(data.template, values, data.mask, valid, s), stats)[1]
        through_stats = jax.vmap(lambda e: lin_stats(unravel(e)))(basis)
        # the per-residual coefficients through an identity matmul: a dot's result is a buffer,
        # where XLA:CPU otherwise fuses their whole per-pixel computation (sampling taps, the
        # loss's derivative) into each of the 9 rows below and recomputes it row by row
        # (2-5x slower; `lax.optimization_barrier` did not prevent it)
        coefficients = jnp.concatenate([direct, through_stats])
        coefficients = jnp.matmul(jnp.eye(coefficients.shape[0], dtype=coefficients.dtype),
                                  coefficients, precision=jax.lax.Precision.HIGHEST)
        direct, through_stats = coefficients[:2], coefficients[2:]
        # ∂r/∂H, (9, M): pixel-major residuals, each pixel's position derivative serves its C
        # channels; then one (8 × 9) · (9 × M) matmul
        d_x, d_y = (jnp.repeat(d, values.shape[-1], axis=1) for d in d_points)
        highest = jax.lax.Precision.HIGHEST
        jac_h = (direct[0] * d_x + direct[1] * d_y
                 + jnp.matmul(d_stats.T, through_stats, precision=highest))
        return r, jnp.matmul(d_h.T, jac_h, precision=highest)

    def loss_and_coverage(self, y: Array, data: LevelData) -> tuple[Array, Array]:
        """The loss (`Σ r² / Σ mask²`) and the fraction of the template's weight inside the image,
        from one warp."""
        values, valid = self.warped(y, data)
        r = photometric_residuals(data.template, values, data.mask, valid, loss=self.loss,
                                  robust=self.robust, robust_scale=self.robust_scale)
        mask2 = jnp.square(data.mask)
        total = jnp.sum(mask2)
        loss = jnp.sum(jnp.square(r)) / jnp.maximum(total, 1.0)
        return loss, jnp.sum(mask2 * jnp.square(valid)) / jnp.maximum(total, 1e-12)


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
        r, jac_t = residual.value_and_jacobian(y, data)
        t_out = t_y.reshape(-1) @ jac_t
    if not all(_is_zero(t) for t in jax.tree.leaves(t_data, is_leaf=_is_zero)):
        # the plain JVP needs every data tangent; the zero ones are cheap to make here
        t_data = jax.tree.map(lambda t, p: jnp.zeros_like(p) if _is_zero(t) else t, t_data, data,
                              is_leaf=_is_zero)
        t_out = t_out + jax.jvp(lambda d: residual.plain(y, d), (data,), (t_data,))[1]
    return r, t_out


_residual_with_jacobian.defjvp(_residual_jvp, symbolic_zeros=True)
