"""Photometric corner refinement: the 4-point homography that best aligns a template with an image.

`refine_corners(template, image, corners)` finds the 8 corner coordinates (where the template's
corners land in `image`) minimising a photometric loss (`losses.py`) between the template and the
image sampled through the homography of those corners, coarse to fine over a Gaussian pyramid
(`pyramid.py`), with an optimistix solver at each level (Levenberg–Marquardt by default). The job
of OpenCV's `findTransformECC(MOTION_HOMOGRAPHY)` and kornia's `ImageRegistrator`.

Compilation. The whole refinement — pyramids, every level's solve, the final checks — is one
module-level `equinox.filter_jit` function whose static key is the shapes, dtypes and options;
the arrays are its arguments, never closed over, so repeated calls with new data of the same
shapes reuse one compiled program. The default solvers are cached per (dtype, rtol, atol), so they
hash equal from call to call; pass a user solver as the same object each time for the same
reason.
"""

from __future__ import annotations

import functools
import typing
from collections.abc import Callable, Sequence
from typing import Literal, SupportsIndex

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax import Array
from jaxtyping import ArrayLike, Bool, Float, Int, Real, Shaped

from ._checks import (
    as_array,
    as_image,
    check_bool,
    check_int,
    check_levels,
    check_real,
    check_trailing,
    compute_dtype,
)
from ._residuals import LevelResidual, level_data
from ._shading import shaded_template
from ._xla import before_reduction
from .levenberg_marquardt import NormalEquationsLevenbergMarquardt
from .losses import AbstractLoss, AbstractRobust, LossName, RobustName, as_loss, unit_weights
from .pyramid import (
    MIN_LEVEL_SIZE,
    blur,
    default_levels,
    from_level,
    gaussian_pyramid,
    normalised,
    prefiltered_levels,
    pyr_down,
    to_level,
)
from .synthesis import is_convex, rectangle_to_quad

__all__ = ["RefineResult", "default_solver", "refine_corners"]

# Default (rtol, atol) per dtype: optimistix's Cauchy test asks both the corner update (pixels,
# relative to the corner coordinates) and every residual's change to fall under them. float32
# cannot resolve much below ~1e-6 of a few-hundred-pixel coordinate, so asking for less would
# never terminate.
_DEFAULT_TOLERANCES = {
    jnp.dtype(jnp.float32): (1e-5, 1e-3),
    jnp.dtype(jnp.float64): (1e-8, 1e-6),
}
_DEFAULT_MAX_STEPS = 40
# With the default solver, every solve but the last (the coarser pyramid levels') uses
# tolerances this much looser: they only need to bring the corners well inside the next level's
# basin, and a solve's last few steps gain little (the same convergence, in less time).
_COARSE_TOLERANCE_FACTOR = 100.0
# ... and the maximum norm in their Cauchy test: with the root mean square (as the last solve)
# they took more steps at any looser factor, and the batched refinement (then stepped in
# lockstep, waiting for its slowest item) took longer.
_COARSE_NORM = optx.max_norm
# The corners count as determined by the data when the smallest eigenvalue of the finest level's
# Gauss–Newton matrix `JᵀJ` at (or one converged step from) the result exceeds this fraction of
# its largest (`_determined`).
# Rounding leaves a direction the data do not see at ~1e-7 of the largest eigenvalue in float32
# (~1e-15 in float64); textured photographs give 1e-4 and more.
_DETERMINED_RATIO = {jnp.dtype(jnp.float32): 1e-6, jnp.dtype(jnp.float64): 1e-12}
# The fitted shading is taken into the template where it lowers the finest level's loss at its
# start to this fraction or less, and not where the loss stays above the second (`_shaded`).
_SHADING_TAKEN = 0.4
_SHADING_KEPT = 0.7


class RefineResult(eqx.Module):
    """What `refine_corners` returns (a pytree: `jax.vmap` gives every field a batch axis).

    - `corners`: `(4, 2)`, refined corners in image pixels (TL, TR, BR, BL) — the initial corners
      whenever `success` is False.
    - `homography`: `(3, 3)`, template pixels -> image pixels, for `corners`.
    - `loss`: the loss of the finest level's solve (level 0; with `polish=False` on the images
      blurred after the warp; with `shading`, against the shaded template) at `corners`;
      `initial_loss`: at the initial corners. Never `loss > initial_loss`.
    - `success`: the finest level's solve converged, the result is finite, not worse than the
      start, at least `min_coverage` of the template lies inside the image, and the refined quad
      is convex with the start's orientation (a quad that is not convex puts part of the
      template behind the camera; the other orientation mirrors it), and the data determine the
      corners there (the finest level's Gauss–Newton matrix has full rank: not so on a flat
      image, or for a template of stripes or of one straight edge, which some moves of the
      corners leave unchanged). False means `corners` are exactly the initial corners.
    - `num_steps`: solver steps per level, coarsest first: `(levels,)` (with `wide_basin`,
      those of the path kept).
    - `level_success`: whether each of those solves reported success, same shape.
    - `coverage`: the fraction of the (masked) template inside the image at `corners`.
    """

    corners: Float[Array, "4 2"]
    homography: Float[Array, "3 3"]
    loss: Float[Array, ""]
    initial_loss: Float[Array, ""]
    success: Bool[Array, ""]
    num_steps: Int[Array, " levels"]
    level_success: Bool[Array, " levels"]
    coverage: Float[Array, ""]


def _loops_over_batches() -> bool:
    """Whether a batched solve loops over its items (`_solve_per_item`): on a single CPU device.
    With several devices the batch may be sharded across them, and a loop over it would gather
    it onto one (`tests/test_sharding.py`)."""
    return jax.default_backend() == "cpu" and jax.device_count() == 1


# optimistix needs a global function without a closure: no run-time type-checking wrapper
@typing.no_type_check
def _solve_per_item(inputs):
    """optimistix's primal solve (`inputs`: its inputs, then the level's normal equations, its
    function, the rewrite function of `_through_determined` and its while loop).

    Under `jax.vmap` on one CPU device it loops over the batch (`lax.map`), where a batched
    solve would step every item until the slowest one converges (several times the average
    number of steps), and each batched step costs more per item than an unbatched one.
    On a GPU (whose parallelism is across the batch) or several devices it stays batched.
    """
    # (then the normal equations and the rewrite function that `_through_determined` reads)
    *inputs, _, primal_fn, _, while_loop = inputs
    dynamic, static = eqx.partition((*inputs, while_loop), eqx.is_array)
    out_static = []  # the solution's non-array leaves, the same at every trace

    def solve(dynamic):
        out_dynamic, out_static_now = eqx.partition(primal_fn(eqx.combine(dynamic, static)),
                                                    eqx.is_array)
        out_static.append(out_static_now)
        return out_dynamic

    per_item = jax.custom_batching.custom_vmap(solve)

    @per_item.def_vmap
    def _(axis_size, in_batched, dynamic):
        (batched,) = in_batched

        def one_by_one(dynamic):
            shared = eqx.filter(dynamic, batched, inverse=True)
            return jax.lax.map(lambda item: per_item(eqx.combine(item, shared)),
                               eqx.filter(dynamic, batched))

        def lockstep(dynamic):
            in_axes = jax.tree.map(lambda b: 0 if b else None, batched)
            return jax.vmap(solve, in_axes=(in_axes,), axis_size=axis_size)(dynamic)

        # chosen when tracing (`lax.platform_dependent` would compile both)
        out = (one_by_one if _loops_over_batches() else lockstep)(dynamic)
        return out, jax.tree.map(lambda _: True, out)

    return eqx.combine(per_item(dynamic), out_static[0])


class _PerItemImplicitAdjoint(optx.ImplicitAdjoint):
    """`optimistix.ImplicitAdjoint` (gradients by the implicit function theorem) whose solve
    runs item by item under `jax.vmap` on one CPU device (`_solve_per_item`), and whose
    derivatives pass through a determined optimum only (`_through_determined`).

    `normal_equations`: the level residual's (`LevelResidual.normal_equations`), which forms the
    normal matrix at the optimum for a solver whose state holds none (optimistix's solvers, whose
    `fn` is their own wrapper of the residual)."""

    normal_equations: Callable[..., tuple[Array, Array, Array]] | None = None

    def apply(self, primal_fn, rewrite_fn, inputs, tags):
        # optimistix wants global functions: the solver's own go in with the inputs, after
        # those that `rewrite_fn` reads
        return super().apply(_solve_per_item, _through_determined,
                             inputs + (self.normal_equations, primal_fn, rewrite_fn), tags)


@typing.no_type_check  # (a global function for optimistix, as `_solve_per_item`)
def _through_determined(root, residual, inputs):
    """optimistix's optimality condition `F(y, θ) = 0` (`rewrite_fn`, what the implicit function
    theorem differentiates) where the solve converged to a finite optimum that the data
    determine (`_determined` of its normal matrix, the test `refine_corners`' success makes);
    elsewhere `y - y*`, with the data and the residual's arrays `θ` constants to it: no
    derivative passes through such an optimum. There it is no differentiable function of the
    data (the theorem needs `∂F/∂y` invertible), and on a flat image `F`'s derivatives overflow:
    0 · inf would make every gradient NaN, even where the refinement fails and keeps its start,
    whose result does not depend on the optimum.

    `residual`: the solve's other outputs (its step count, result, final state, ...); the
    default solver's state holds the normal matrix, which another solver's is formed for by the
    level's normal equations (the adjoint's)."""
    _, result, state, *_ = residual
    args = inputs[3]
    normal_equations, _, rewrite_fn = inputs[-4:-1]  # (then optimistix's while loop)
    jtj = getattr(state, "jtj", None)
    if jtj is None:
        jtj = normal_equations(*jax.lax.stop_gradient((root, args)))[1]
    through = jax.lax.stop_gradient(jnp.all(jnp.isfinite(root))
                                    & (result == optx.RESULTS.successful) & _determined(jtj))

    def held(a):  # a constant to the derivatives where they do not pass (double where)
        return jnp.where(through, a, jax.lax.stop_gradient(a)) if eqx.is_inexact_array(a) else a

    condition = rewrite_fn(root, residual, jax.tree.map(held, inputs))
    return jax.tree.map(lambda f, y: jnp.where(through, f, y - jax.lax.stop_gradient(y)),
                        condition, root)


class _FiniteSVD(lx.SVD):
    """`lineax.SVD` of the operator with its non-finite entries taken as 0: the implicit
    adjoint's linear solve at a finest iterate whose homography overflowed (corners near 1e30;
    the refinement then fails and keeps its start) would otherwise return NaN, which the adjoint
    raises on inside `jit`. At any other iterate the operator is finite and the solve the same."""

    def init(self, operator, options):
        finite = jax.tree.map(
            lambda a: jnp.where(jnp.isfinite(a), a, 0.0) if eqx.is_inexact_array(a) else a,
            lx.materialise(operator))
        return super().init(finite, options)


@functools.lru_cache(maxsize=32)
def default_solver(dtype=jnp.float32, rtol: float | None = None, atol: float | None = None,
                   norm=optx.rms_norm, stop_at_start: bool = False
                   ) -> NormalEquationsLevenbergMarquardt:
    """The default solver: Levenberg–Marquardt with per-dtype tolerances —
    `NormalEquationsLevenbergMarquardt`, optimistix's `LevenbergMarquardt` iteration stepping
    from the 8×8 normal equations, which the refinement's residual forms itself.

    float32: `rtol=1e-5, atol=1e-3`; float64: `rtol=1e-8, atol=1e-6` (either can be overridden).
    `norm`: the norm of optimistix's Cauchy test, which stops when both the corners' and the
    residuals' changes are under the tolerances. The root mean square (the default) asks that
    of the residuals as a whole; optimistix's own default, the maximum over them, waited for
    every pixel of the template (each one moves with its own image gradient), taking a few more
    steps for no better corners, and much longer on noisy images.
    `stop_at_start=False` (the default): the solve takes at least one step. At the first
    evaluation the test compares the residuals with zero, and would keep any start that fits to
    an RMS residual under `atol` as it is: on a clean image a start that a coarser level left
    ~0.01 px from the optimum. (The coarser levels' solvers, whose only job is to bring the
    corners into the next level's basin, keep optimistix's test there.)
    The test also ends the solve at a rejected step already under the tolerances
    (`stop_at_rejection=True`; optimistix tests accepted steps only): near the optimum of a noisy
    image the loss cannot tell such steps apart from the kinks of the bilinear interpolant, and
    the solver took 2-4 more ever smaller steps (each rejected but the last) before it stopped
    within the same tolerances.
    Cached, so that the same arguments give the same object and no recompilation.
    """
    dtype = jnp.dtype(dtype)
    default_rtol, default_atol = _DEFAULT_TOLERANCES.get(dtype, _DEFAULT_TOLERANCES[
        jnp.dtype(jnp.float32)])
    return NormalEquationsLevenbergMarquardt(
        rtol=default_rtol if rtol is None else float(rtol),
        atol=default_atol if atol is None else float(atol),
        norm=norm,
        stop_at_start=bool(stop_at_start),
        stop_at_rejection=True,
    )


class _Options(eqx.Module):
    dtype: np.dtype = eqx.field(static=True)
    levels: int = eqx.field(static=True)
    loss: AbstractLoss  # its array fields (a loss of the user's) are traced, the rest static
    max_steps: int = eqx.field(static=True)
    min_coverage: float = eqx.field(static=True)
    prefilter: bool = eqx.field(static=True)
    polish: bool = eqx.field(static=True)
    wide_basin: bool = eqx.field(static=True)
    shading: bool = eqx.field(static=True)


def _level_grid(height: int, width: int, level: int, dtype) -> Array:
    """Level-`level` template pixel centres in level-0 template pixels, `(h_l * w_l, 2)`."""
    step = 2.0 ** level
    ys, xs = np.meshgrid(np.arange(height) * step, np.arange(width) * step, indexing="ij")
    return jnp.asarray(np.stack([xs.ravel(), ys.ravel()], axis=-1), dtype)


def _border_weight(shape: tuple[int, int]) -> np.ndarray:
    """`(h, w)` weights 0 on the two outermost rings of pixels (which the 5-tap blur mixes with
    the reflected border), 1 inside."""
    def inner(n):
        d = np.minimum(np.arange(n), np.arange(n)[::-1])
        return (d >= 2).astype(np.float64)
    return inner(shape[0])[:, None] * inner(shape[1])[None, :]


def _normalised(filtered, template: Array, mask: Array) -> list[Array]:
    """`filtered(mask · template) / filtered(mask)` level by level (`filtered`: `(h, w, C)` or
    `(h, w)` -> a list of levels): the normalised convolution, in which pixels of weight 0 take
    no part; 0 where a level's filter weighs nothing."""
    weighted = filtered(template * mask[..., None])
    totals = filtered(mask)
    return [normalised(w, t[..., None]) for w, t in zip(weighted, totals, strict=True)]


def _keeps_the_view(quad: Array, start: Array) -> Array:
    """Whether `quad` `(4, 2)` is convex (`is_convex`) with the orientation of `start` (the
    sign of its shoelace area): `()` bool.

    A homography sends the template's rectangle to a convex quad exactly when the whole template
    stays on one side of the line it sends to infinity (the four corners' `w` share a sign): a
    quad that is not convex puts part of the template behind the camera, and the other
    orientation mirrors it. Neither is a view of the template, whatever its loss.
    """
    def area(q):
        return jnp.sum(q[:, 0] * jnp.roll(q[:, 1], -1) - q[:, 1] * jnp.roll(q[:, 0], -1))
    return is_convex(quad) & (area(quad) * area(start) > 0)


def _fits(residual: LevelResidual, data, quads: Array) -> tuple[Array, Array]:
    """How well level-0 `quads` `(n, 4, 2)` fit at `residual`'s level: the loss per covered
    template weight `(n,)` (a quad cannot fit better by leaving the image) and the coverage
    `(n,)`, from one warp each."""
    losses, coverages = jax.vmap(residual.loss_and_coverage, in_axes=(0, None))(
        to_level(quads, residual.level), data)
    return losses / jnp.maximum(coverages, 1e-12), coverages


def _shaded(residual: LevelResidual, data, corners: Array):
    """`data` of the finest level with the shading of the image at level-0 `corners` (where the
    finest solve starts) taken into its template (`_shading.shaded_template`), and the share
    taken `()` in `[0, 1]`. It is taken where it explains the errors there: in full where the
    loss at `corners` falls to `_SHADING_TAKEN` of its value or less, not at all where it stays
    above `_SHADING_KEPT`, in part between (smoothly). An occluder, or corners a little off on
    a clean image, make the fit find slopes that explain little; a shading's fall several
    times over."""
    # the corners a coarser level found, held fixed in the derivatives: the fit is the data's
    # function there (and the refined corners still do not depend on the initial ones)
    corners = jax.lax.stop_gradient(corners)
    warped, valid = residual.warped(corners, data)
    template = shaded_template(data.template, warped, data.mask, valid, residual.grid_shape)
    shaded = level_data(template=template, mask=data.mask, grid=data.grid, image=data.image)
    # the two losses from the one warp (their common normalisation cancels)
    before, after = (jnp.sum(jnp.square(before_reduction(residual.residuals(warped, valid, d))))
                     for d in (data, shaded))
    ratio = jnp.where(before > 0, after / jnp.where(before > 0, before, 1.0), 1.0)
    # (how much of the correction is taken: a choice, held fixed in the derivatives, as the
    # robust kernels' weights)
    s = jax.lax.stop_gradient(jnp.clip((_SHADING_KEPT - ratio)
                                       / (_SHADING_KEPT - _SHADING_TAKEN), 0.0, 1.0))
    share = s * s * (3.0 - 2.0 * s)
    return level_data(template=data.template + share * (template - data.template),
                      mask=data.mask, grid=data.grid, image=data.image), share


def _constants(tree):
    """`tree` with its inexact arrays constants to the derivatives (`lax.stop_gradient`)."""
    return jax.tree.map(lambda a: jax.lax.stop_gradient(a) if eqx.is_inexact_array(a) else a,
                        tree)


def _solved_with_shading(residual: LevelResidual, data, corners: Array, solve):
    """Where the finest solve starts, and its data: `corners` and `_shaded` data there, or, where
    that fit takes in any shading, where a first solve with it ends and the shading fitted
    again there. The coarser levels' losses have no term for a shading, so their corners are
    off by a fraction of a pixel under one, and the fit made there takes in only part of it
    (the optimum staying as far off); fitted again near the optimum it takes it in. The first
    solve is a constant to the derivatives (as the corners of every fit). `solve(residual,
    data, y)`: the first solve; its step count is returned `()`."""
    shaded, share = _shaded(residual, data, corners)

    def again(corners):
        first, steps, *_ = solve(*_constants((residual, shaded)), corners)
        return first, _shaded(residual, data, first)[0], steps

    def kept(corners):
        return corners, shaded, jnp.zeros((), int)  # (the default integer, as the step count)

    return jax.lax.cond(share > 0, again, kept, corners)


def _determined(jtj: Array) -> Array:
    """Whether the Gauss–Newton matrix `JᵀJ` `(8, 8)` of the residuals w.r.t. the corners has
    full rank to working precision: `()` bool. Its eigenvectors are the directions in which the
    corners can move, its eigenvalues how much the residuals change along them; one near zero
    relative to the largest is a move the data do not see (a flat image, a template of a
    straight edge or of stripes, the aperture problem), and the corners are not determined."""
    eigenvalues = jnp.linalg.eigvalsh(jtj)
    ratio = _DETERMINED_RATIO[jtj.dtype]  # the refinement computes in float32 or float64
    return jnp.all(jnp.isfinite(eigenvalues)) & (eigenvalues[0] > ratio * eigenvalues[-1])


def _refine(template, image, corners, mask, solver, coarse_solver, options: _Options
            ) -> RefineResult:
    # the conversions happen here, compiled, rather than as eager operations in
    # `refine_corners`, whose op-by-op dispatch costs more than the rest of a small refinement
    dtype = options.dtype
    template, image = _as_hwc(template).astype(dtype), _as_hwc(image).astype(dtype)
    corners = jnp.asarray(corners, dtype)
    height, width, channels = template.shape
    mask = jnp.ones((height, width), dtype) if mask is None else jnp.asarray(mask, dtype)
    # a non-finite template pixel (or weight) is a masked-out one: it would make every residual
    # of the ZNCC's sums, and the blurred levels around it, NaN
    usable = jnp.all(jnp.isfinite(template), axis=-1)
    template = jnp.where(usable[..., None], template, 0.0)
    mask = jnp.where(usable, unit_weights(mask), 0.0)
    # `wide_basin`: a second path from the start, through one level coarser (when the template
    # allows it); the better of the two, by the loss per covered pixel, goes on. Far starts
    # that the coarsest level alone takes to a wrong minimum are found that way.
    extra = options.wide_basin  # where it applies (`refine_corners`)
    built = options.levels + extra

    # The coarser levels: with `prefilter`, as ECC's gaussFiltSize, of the images lightly blurred,
    # which smooths the kinks that the bilinear interpolant of a noisy image puts into the loss.
    def coarser(x):
        return (prefiltered_levels(x, built) if options.prefilter
                else gaussian_pyramid(x, built)[1:])

    # the template's levels as normalised convolutions with its mask: a masked-out pixel's
    # value (an occluder, a NaN set to 0) would otherwise bleed into its neighbours' blurs
    templates = [template] + _normalised(coarser, template, mask)
    images = [image] + coarser(image)
    masks = [mask]
    for _ in range(built - 1):
        masks.append(pyr_down(masks[-1]))
    # A coarse template level is blurred with its border reflected, the image level with the
    # image's real neighbours: the two differ in the outer pixels of the template, which would
    # bias the optimum. Those pixels get no weight.
    masks = masks[:1] + [m * jnp.asarray(_border_weight(m.shape), m.dtype) for m in masks[1:]]
    stages = [(level, templates[level], images[level], masks[level], None)
              for level in reversed(range(built))]
    if options.prefilter and not options.polish:
        # The finest level never sees the image blurred before the warp: that blur does not
        # commute with a warp other than a translation, and the optimum would sit 0.05-0.6 px off
        # the true one. It is solved on the unfiltered images (`polish`), or with the blur after
        # the warp, in the template's frame, as the template's (exact for any warp).
        stages[-1] = (0, _normalised(lambda x: [blur(x)], template, mask)[0], image, mask,
                      (height, width))

    def problem(stage):
        """The residual and data of one level's solve."""
        level, t, img, m, blur_grid = stage
        loss = options.loss if level == 0 else options.loss.coarse_loss()
        residual = LevelResidual(level, height, width, loss, blur_grid)
        data = level_data(
            template=t.reshape(-1, channels),
            mask=m.reshape(-1),
            grid=_level_grid(t.shape[0], t.shape[1], level, dtype),
            image=img,
        )
        return residual, data

    def solve(residual, data, y, level_solver):
        """One level's solve from level-0 corners `y`: the new corners (level 0), its step
        count, success and, with the default solver, its last normal matrix (else None)."""
        # Constants to the derivatives: the start (the optimum does not depend on it), and a
        # coarser level's data, whose optimum is only the finest level's start. So no
        # derivative of a coarser solve is traced: a gradient compiles in far less time.
        y = jax.lax.stop_gradient(y)
        if residual.level > 0:
            residual, data = _constants((residual, data))
        # the residual's own normal equations, for the solver that steps from them
        solver_options = ({"normal_equations": residual.normal_equations}
                          if isinstance(level_solver, NormalEquationsLevenbergMarquardt) else None)
        adjoint = _PerItemImplicitAdjoint(linear_solver=_FiniteSVD(),
                                          normal_equations=residual.normal_equations)
        sol = optx.least_squares(residual, level_solver, to_level(y, residual.level), args=data,
                                 options=solver_options, max_steps=options.max_steps,
                                 throw=False, adjoint=adjoint)
        finite = jnp.all(jnp.isfinite(sol.value))
        # double where: a non-finite iterate never reaches the next level (nor its gradient)
        y = jnp.where(finite, from_level(jnp.where(finite, sol.value, 0.0), residual.level), y)
        jtj = (sol.state.jtj if isinstance(level_solver, NormalEquationsLevenbergMarquardt)
               else None)
        return y, sol.stats["num_steps"], (sol.result == optx.RESULTS.successful) & finite, jtj

    # both `wide_basin` paths' solves of a level at once: one solve to compile
    solve_paths = jax.vmap(solve, in_axes=(None, None, 0, None))

    y = corners
    num_steps, level_success = [], []
    if extra:
        through = solve(*problem(stages[0]), corners,
                        solver if coarse_solver is None else coarse_solver)
        stages = stages[1:]
        # both paths go through the coarsest level and, when it is not the last, the next one,
        # where the better is chosen: there the template has 4x the pixels to tell them apart
        choose_at = min(1, len(stages) - 2)  # `extra` needs levels >= 2
        paths = jnp.stack([corners, through[0]])
        path_ok = jnp.stack([jnp.bool_(True), through[2]])
    for k, stage in enumerate(stages):
        level_solver = (solver if k == len(stages) - 1 or coarse_solver is None
                        else coarse_solver)
        residual, data = problem(stage)
        if extra and k < choose_at:
            paths, steps_two, ok_two, _ = solve_paths(residual, data, paths, level_solver)
            path_ok = path_ok & ok_two
            y, steps, ok = paths[0], steps_two[0], ok_two[0]
        elif extra and k == choose_at:
            def both(paths, path_ok, residual=residual, data=data, level_solver=level_solver):
                paths, steps_two, ok_two, _ = solve_paths(residual, data, paths, level_solver)
                fits, coverages = _fits(residual, data, paths)
                take = (path_ok[1] & ok_two[1] & (coverages[1] >= options.min_coverage)
                        & _keeps_the_view(paths[1], corners)
                        & jnp.isfinite(fits[1]) & ~(fits[0] <= fits[1]))
                pick = take.astype(jnp.int32)
                return paths[pick], steps_two[pick], ok_two[pick]

            def direct(paths, path_ok, residual=residual, data=data, level_solver=level_solver):
                return solve(residual, data, paths[0], level_solver)[:3]

            # paths that met (within a pixel of the level before) are one: solved once, so
            # a start near its optimum pays little for the second path
            met = jnp.max(jnp.abs(paths[1] - paths[0])) < 2.0 ** stages[max(k - 1, 0)][0]
            y, steps, ok = jax.lax.cond(met, direct, both, paths, path_ok)
        else:
            if k > (choose_at if extra else 0):
                # a coarser level may have led away (an occluder or a repeated pattern, larger
                # at its scale than the template's detail): this level starts from the initial
                # corners instead when it fits them better
                fits, _ = _fits(residual, data, jnp.stack([y, corners]))
                y = jnp.where(jnp.isfinite(fits[1]) & ~(fits[0] <= fits[1]), corners, y)
            pre_steps = 0
            if options.shading and k == len(stages) - 1:
                # (the first solve only brings the corners near the optimum: as a coarser one)
                first_solver = solver if coarse_solver is None else coarse_solver
                y, data, pre_steps = _solved_with_shading(
                    residual, data, y, functools.partial(solve, level_solver=first_solver))
            y, steps, ok, jtj = solve(residual, data, y, level_solver)
            steps = steps + pre_steps
        num_steps.append(steps)
        level_success.append(ok)

    # residual and data of the last solve (the finest level) are the last ones built; both
    # corner sets in one warp
    losses, coverages = jax.vmap(residual.loss_and_coverage, in_axes=(0, None))(
        jnp.stack([corners, y]), data)
    initial_loss, loss = losses[0], losses[1]
    # whether the data determine the result: the finest level's normal matrix there (the flag
    # carries no derivative); the default solver's last one, else formed at the result
    jtj = (residual.normal_equations(*jax.lax.stop_gradient((y, data)))[1] if jtj is None
           else jax.lax.stop_gradient(jtj))
    # one test decides both the flag and the corners: a refinement that is not a success keeps
    # its start exactly (a finest solve that did not converge may have wandered to a collapsed
    # quad whose loss is still below the start's)
    success = (level_success[-1] & jnp.isfinite(loss) & (loss <= initial_loss)
               & (coverages[1] >= options.min_coverage) & _keeps_the_view(y, corners)
               & _determined(jtj))
    refined = jnp.where(success, y, corners)
    return RefineResult(
        corners=refined,
        homography=rectangle_to_quad((height, width), refined),
        loss=jnp.where(success, loss, initial_loss),
        initial_loss=initial_loss,
        success=success,
        num_steps=jnp.stack(num_steps),
        level_success=jnp.stack(level_success),
        coverage=jnp.where(success, coverages[1], coverages[0]),
    )


_refine_jit = eqx.filter_jit(_refine)


def _as_hwc(x) -> Array:
    return x if x.ndim == 3 else x[..., None]


def _as_image(x, name: str):
    """`x` as an array (a NumPy one unless it already is a JAX array or tracer), checked to be an
    `(H, W)` or `(H, W, C)` real image; its `(H, W, C)` shape."""
    a = as_image(x, name)
    return a, tuple(a.shape) if a.ndim == 3 else tuple(a.shape) + (1,)


def refine_corners(
    template: Real[ArrayLike, "h w *C"] | Sequence,
    image: Real[ArrayLike, "H W *C"] | Sequence,
    corners: Real[ArrayLike, "4 2"] | Sequence,
    *,
    mask: Shaped[ArrayLike, "h w"] | Sequence | None = None,
    loss: LossName | AbstractLoss = "quadratic_zncc",
    robust: RobustName | Literal["auto"] | AbstractRobust | None = "auto",
    robust_scale: float | Real[ArrayLike, ""] | None = None,
    levels: SupportsIndex | None = None,
    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser | None = None,
    rtol: float | Real[ArrayLike, ""] | None = None,
    atol: float | Real[ArrayLike, ""] | None = None,
    max_steps: SupportsIndex = _DEFAULT_MAX_STEPS,
    min_coverage: float | Real[ArrayLike, ""] = 0.25,
    prefilter: bool | np.bool_ = True,
    polish: bool | np.bool_ = False,
    wide_basin: bool | np.bool_ = True,
    shading: bool | np.bool_ = True,
) -> RefineResult:
    """Refine where a template's corners lie in an image, against a photometric loss.

    Minimises `losses.photometric_residuals` between `template` and `image` sampled (bilinearly)
    at `H · (u, v)` for every template pixel `(u, v)`, over the 8 coordinates of `corners`, where
    `H = quad_to_quad(template corners, corners)` and the template corners are the pixel centres
    `(0, 0), (w-1, 0), (w-1, h-1), (0, h-1)`. Coarse to fine: `levels` Gaussian pyramid levels,
    solved coarsest first, each starting from the previous level's corners (coordinates always in
    level-0 pixels). Samples outside the image are excluded smoothly (their weight ramps to 0 over
    the last pixel before the border), never counted as black.

    **Arguments:**
    - `template`: `(h, w)` or `(h, w, C)`; `image`: `(H, W)` or `(H, W, C)`, the same number of
      channels. No batch dims: `jax.vmap` over `(template, image, corners)` for batches.
    - `corners`: `(4, 2)` initial corners in image pixels, TL, TR, BR, BL, as `(x, y)`.
    - `mask`: optional `(h, w)` template weights in `[0, 1]` (0 = ignore the pixel); values
      outside are clipped to it (a 0/255 mask reads as 0/1), NaN counts as 0.
    - `loss`: `"quadratic_zncc"` (the default: the ZNCC against a quadratic intensity map of the
      image, which ignores a gain and bias and absorbs a curved tone change), `"zncc"`
      (zero-mean normalised, which ignores a gain and bias of the image, as OpenCV's ECC) or
      `"ssd"` (plain differences: only for images of the very same exposure), aliases of
      `QuadraticZNCC()`, `ZNCC()` and `SSD()`, or any `AbstractLoss` (a loss of your own is
      differentiated by forward-mode autodiff; the built-in ones have a closed-form Jacobian).
      `QuadraticZNCC` is the default because real photographs of the same scene differ in
      exposure, tone curve (gamma) and compression: under a gain and bias ZNCC's optimum does
      not move (SSD's does, or it fails), but under a gamma of the image it moves by a fraction
      of a pixel and some starts fail, where the quadratic map's stays close; on images that
      differ by a gain and bias alone both find the same corners, and where the image takes
      two intensity levels (a printed marker) it is the ZNCC. It costs a few more sums per
      evaluation than `"zncc"`. The levels before the finest are solved with
      `loss.coarse_loss()`: for the built-in losses, without a robust kernel that is not convex
      (which would narrow their basin), and for `QuadraticZNCC` its ZNCC (a map that bends fits
      some wrong alignments of a coarse level: the ZNCC keeps its basin). Each level after the
      first starts from the coarser level's corners, or from the initial ones where its own loss
      (per covered template pixel) is lower there: a coarse level that an occluder or a
      repeated pattern led away is then not followed.
    - `robust`: the robust kernel of a built-in loss (see `losses.py`). `"auto"` (the default):
      `"geman_mcclure"` for a loss named by a string; a loss object is used as it is.
      `"geman_mcclure"` (`GemanMcClure(robust_scale)`, scale 0.5 by default): a bounded
      penalty, under which template pixels far off the image (an occluder, a glare, an object
      in front) stop pulling the corners; where template and image agree it is the plain
      square. Not convex, it applies at the finest level only. `"charbonnier"`, `"huber"`:
      convex, at every level, growing linearly (such pixels still pull); `None`: plain least
      squares; or an `AbstractRobust`. `robust_scale`: the scale of a
      kernel named by a string, in units of the template's standard deviation (`None`: the
      kernel's default).
    - `levels`: pyramid levels; default `pyramid.default_levels(h, w)` (64 px: 3, 128 px: 4,
      256 px: 5: a coarsest level of 16-31 px, where a start 16 px off is 1-2 px off).
      The template's coarsest level must keep a side of at least `MIN_LEVEL_SIZE` (8) pixels.
    - `solver`: any optimistix least-squares solver or minimiser; default
      `default_solver(dtype, rtol, atol)`: Levenberg–Marquardt, optimistix's iteration stepping
      from the normal equations that the residual forms itself
      (`NormalEquationsLevenbergMarquardt`; `optimistix.LevenbergMarquardt` with the same
      tolerances and `norm=optimistix.rms_norm` runs the same iteration, in float64 step for
      step, in more time: it linearises the residual for every step). Reuse the same object
      across calls to avoid recompiling. `rtol`, `atol` only apply to the default solver.
    - `prefilter`: blur template and image before building the pyramids (the pyramid's 5-tap
      binomial kernel, as ECC's `gaussFiltSize=5`), which keeps noisy images from stalling the
      solver; the outer template pixels of every blurred level are down-weighted. The finest
      level never sees the image blurred before the warp: that blur does not commute with a
      perspective warp, and its optimum would be biased by a fraction of a pixel; `polish` says how
      the finest level is solved instead.
    - `polish`: the final solve (with `prefilter`; without it, the value changes nothing).
      `False` (the default) blurs the warped image in the template's frame (and the template
      alike) at the finest level: the optimum stays exact for any warp (the blur comes after
      it), and it is not drawn by noise. `True` solves the finest level on the unfiltered
      images: exact and a little faster on clean images, but on noisy ones the solve fits the
      noise, drawn towards half-pixel shifts where bilinear interpolation averages it (a
      template cut at an integer position from a noisy image ends several times further off
      than with the blur). The default is the one that is right on noisy, compressed
      photographs, and as exact on clean ones. `True` is the better choice for images that
      differ by a non-linear tone curve (a gamma) and carry little noise: there the optimum of
      the blurred comparison moves several times further from the true corners than that of
      the unblurred one.
    - `wide_basin`: a second path from the start, through one level coarser than `levels`
      (when the template keeps a side of `MIN_LEVEL_SIZE` there). Both paths are solved through
      the coarsest level and the next one (only the coarsest when that next one is the finest),
      and the one that fits better there goes on: the lower loss per covered template pixel,
      with at least `min_coverage` inside the image. A start 16 px off a 128-px template is
      1 px off at the extra level: starts that the coarsest level alone takes to a wrong
      minimum are found this way, for three more solves on the three smallest levels. `False`
      solves each level once. Ignored with `levels=1`.
    - `shading`: fit the image's illumination change across the template and take it into the
      template before the finest level's solve. Real views of a plane are lit unevenly (a lamp
      to one side, vignetting, a screen's falloff): the image then differs from the template by
      a gain and a bias that vary across it, which neither the ZNCC nor the quadratic map
      absorbs, and the errors at the true corners are smooth and large where the template is
      bright. A robust kernel reads them as outliers and its weights follow the shading: the
      optimum moves, by a fraction of a pixel or more.
      `True` (the default) fits `v ≈ (g₀ + g₁x + g₂y)·t + (b₀ + b₁x + b₂y) + c·t²` per channel
      (`x`, `y` the template position, -1 to 1 across it) to the image warped where the coarser
      levels left the corners, by reweighted least squares (the global gain and bias first, so
      that an occluder is singled out before the slopes and the curve are fitted), and solves
      against the template times the fitted relative gain slope plus the bias slope: the
      shading's variation, the global gain, bias and curve staying the loss's. It is taken in
      where it explains the errors there: in full where the finest loss at those corners falls
      to 0.4 of its value or less, not at all above 0.7, in part between (an occluder, or
      corners a little off on an image that is not shaded, make the fit find slopes that
      explain little; a shading's loss falls several times over). A channel whose fitted gain
      `g₀` is under 0.3 (the corners far from a match, or a negative image) is left as it is.
      The coarser levels' losses have no term for a shading, so under one their corners are
      off by a fraction of a pixel, where the fit takes in only part of it: where it takes in
      any, the finest level is solved once with it (to the coarser levels' tolerances, with the
      default solver), the shading fitted again where that solve ends, and the finest level
      solved from there (its `num_steps` counts both solves, each of at most `max_steps`). The
      corners of the fits, the share taken and the first solve are held fixed in the
      derivatives. `False`: the template as it is. Ignored with `levels=1` (no coarser level to
      fit at).
    - `max_steps`: per level. `min_coverage`: the fraction of the template that must lie inside
      the image at the result for it to count as a success.

    **Returns:** a `RefineResult`. A failed refinement keeps its start: `success` is False
    exactly when the finest level's solve did not converge (within `max_steps`), or ended
    non-finite, with a higher loss than the start's, with the template (mostly) outside the
    image, at a quad that is not convex with the start's orientation (part of the template
    behind the camera, or mirrored), or where the data do not determine the corners (a move of
    them that changes no residual: a flat image, a template of stripes or of a straight edge);
    then `corners` are the initial ones, exactly (alone and under `jax.vmap`), and
    `loss` is `initial_loss`. An iterate the solver left unconverged is never returned, however
    low its loss (it may be a collapsed quad). Every field is finite for finite inputs, including a
    template wholly outside the image.

    **Non-finite pixels:** a NaN or Inf image pixel takes out of the loss only the samples that
    weigh it (as if they lay outside the image; at the blurred finest level, also the template
    pixels whose blur takes such a sample in); a NaN or Inf template pixel or mask weight counts
    as masked out. The result and its gradients stay finite.

    **Dtypes:** computed in the promoted dtype of the inputs (integer images: the default float
    dtype; float16/bfloat16: float32), which is also the result's. The built-in losses do not
    change with a common scale of template and image: in float32 the same corners are found
    for values up to float32's largest (3.4e38) and down to about 1e-30 (below, values near
    float32's smallest normal number, 1.2e-38, lose their precision, and are flushed to 0).

    **Batches:** under `jax.vmap`, when JAX runs on a single CPU device, every level's solve
    loops over the batch, each item taking its own number of steps; on a GPU or several
    devices (where a batch may be sharded) the batch is solved at once, every item stepping
    until the slowest one has converged. The results are the same.

    **Derivatives:** `jax.grad`/`jax.jacrev` of functions of the result w.r.t. `template`,
    `image`, `corners` and `mask` go through optimistix's `ImplicitAdjoint` (the implicit
    function theorem at the finest level's optimum): no backpropagation through the iterations.
    The refined corners do not depend on the initial ones locally (zero gradient), except where
    the initial corners are returned. No derivative passes through an optimum that the solve did
    not reach, or that the data do not determine (the test of `success`; a flat image, a
    template of one straight edge): there the implicit function theorem does not apply, and the
    refinement keeps its start, so the derivatives are those of the start and of
    `initial_loss`, finite.
    """
    t, t_shape = _as_image(template, "template")
    img, img_shape = _as_image(image, "image")
    if t.ndim != img.ndim or t_shape[-1] != img_shape[-1]:
        raise ValueError(
            f"`template` {tuple(t.shape)} and `image` {tuple(img.shape)} must have the same "
            "number of channels"
        )
    c = check_trailing(corners, "corners", (4, 2), "(4, 2)")
    if c.ndim != 2:
        raise ValueError(f"`corners` must have shape (4, 2), got shape {c.shape}; use jax.vmap "
                         "for batches")
    height, width = t_shape[:2]
    if min(img_shape[:2]) < 2:
        raise ValueError(f"`image` must be at least 2x2 pixels, got shape {img_shape[:2]}")
    loss = as_loss(loss, robust, robust_scale)
    if levels is None:
        levels = default_levels(height, width)
    levels = check_levels(levels)
    coarsest = min(height, width) / 2 ** (levels - 1)
    if coarsest < MIN_LEVEL_SIZE:
        most = max(0, int(np.floor(np.log2(min(height, width) / MIN_LEVEL_SIZE)))) + 1
        hint = (f"use levels <= {most}" if min(height, width) >= MIN_LEVEL_SIZE
                else f"the template must be at least {MIN_LEVEL_SIZE}x{MIN_LEVEL_SIZE} pixels")
        raise ValueError(
            f"`template` of size {(height, width)} is too small for {levels} pyramid levels: its "
            f"coarsest level would have a side of {coarsest:g} px, under {MIN_LEVEL_SIZE}; {hint}"
        )
    max_steps = check_int(max_steps, "max_steps")
    dtype, _ = compute_dtype(t.dtype, img.dtype, c.dtype)
    m = None
    if mask is not None:
        m = as_array(mask, "mask", allow_bool=True)
        if tuple(m.shape) != (height, width):
            raise ValueError(f"`mask` must have the template's shape {(height, width)}, got "
                             f"{tuple(m.shape)}")
    rtol = None if rtol is None else check_real(rtol, "rtol", low=0, low_open=True)
    atol = None if atol is None else check_real(atol, "atol", low=0, low_open=True)
    coarse_solver = None
    if solver is None:
        solver = default_solver(dtype, rtol, atol)
        # the solves before the last only need to bring the corners into the next one's basin
        coarse_solver = default_solver(dtype, solver.rtol * _COARSE_TOLERANCE_FACTOR,
                                       solver.atol * _COARSE_TOLERANCE_FACTOR, _COARSE_NORM,
                                       stop_at_start=True)
    elif not isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        raise TypeError("`solver` must be an optimistix least-squares solver or minimiser, got "
                        f"{type(solver).__name__}")
    elif rtol is not None or atol is not None:
        raise ValueError("`rtol`/`atol` configure the default solver; set the tolerances of "
                         "your own `solver` when constructing it")
    prefilter = bool(check_bool(prefilter, "prefilter"))
    # an option that changes nothing is normalised away, so that its values share one compiled
    # program: `polish` only chooses among prefiltered solves, `wide_basin` needs a level
    # coarser than `levels` that keeps a side of `MIN_LEVEL_SIZE`, and `shading` a level
    # coarser than the finest
    polish = bool(check_bool(polish, "polish") and prefilter)
    wide_basin = bool(check_bool(wide_basin, "wide_basin") and levels >= 2
                      and min(height, width) / 2 ** levels >= MIN_LEVEL_SIZE)
    shading = bool(check_bool(shading, "shading") and levels >= 2)
    options = _Options(dtype, levels, loss, max_steps,
                       check_real(min_coverage, "min_coverage", low=0, high=1),
                       prefilter, polish, wide_basin, shading)
    return _refine_jit(t, img, c, m, solver, coarse_solver, options)
