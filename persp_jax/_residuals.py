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
(8 forward-mode columns sharing one primal pass, kept as `8 × N`), and answers every tangent with
a matrix-vector product. optimistix linearises the residual at every step and then applies the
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
import jax.numpy as jnp
from jax import Array
from jax.custom_derivatives import SymbolicZero

from .losses import photometric_residuals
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

    def warped(self, y: Array, data: LevelData) -> tuple[Array, Array]:
        """The image values where the template pixels land `(N, C)`, and their validity `(N,)`.

        `y` are the corners in this level's pixels (`pyramid.to_level` of the level-0 corners):
        so the Jacobian's scale, and the solver's tolerances on `y`, are those of the level.
        """
        corners = from_level(y, self.level)
        homography = quad_to_quad(template_corners((self.height, self.width), corners.dtype),
                                  corners)
        points, finite = transform_points(homography, data.grid, return_valid=True)
        points = to_level(points, self.level)
        x, y = points[:, 0], points[:, 1]
        height, width = data.image.shape[:2]
        inside = (_ramp(x) * _ramp(width - 1 - x) * _ramp(y) * _ramp(height - 1 - y))
        values, _ = sample(data.image, x, y, padding="border")
        return values, jnp.where(finite, inside, 0.0)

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
        (the layout the forward-mode columns come out in; `(M, 8)` cost XLA:CPU a transpose)."""
        r, lin = jax.linearize(lambda y: self.plain(y, data), y)
        basis = jnp.eye(y.size, dtype=y.dtype).reshape((y.size,) + y.shape)
        return r, jax.vmap(lin)(basis)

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
