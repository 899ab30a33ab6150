"""Levenberg–Marquardt stepping from the normal equations: optimistix's iteration, whose residual
function may form `JᵀJ` and `Jᵀr` itself.

`optimistix.LevenbergMarquardt` linearises the residuals at every step and keeps that
linearisation in its state: the step's descent materialises the `M × n` Jacobian from it (`n`
JVPs), and its trust region applies it once more to predict the step's reduction. For a
residual that forms its Jacobian in closed form, as the refinement's does (`_residuals.py`),
that means carrying an `n × M` matrix through the solver's loop (XLA:CPU copies it at every
step) and a matrix product more per step. `NormalEquationsLevenbergMarquardt` runs the same
iteration on the `n × n` normal equations alone, from the residual function's own
`normal_equations` when it is given one (`options`), else from its Jacobian.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import optimistix as optx
from jax import Array
from jaxtyping import PyTree

from ._checks import check_real

__all__ = ["NormalEquationsLevenbergMarquardt"]


class _State(eqx.Module):
    first_step: Array  # () bool: no point accepted yet
    y_eval: PyTree  # the point the next step evaluates
    step_size: Array  # (), the trust region's; the damping is its inverse
    residual: PyTree  # the residuals at the last accepted point ...
    loss: Array  # ... half their sum of squares,
    jtj: Array  # (n, n), JᵀJ there
    jtr: Array  # (n,), Jᵀr there
    aux: Any  # the residual function's aux there
    terminate: Array  # () bool


def _cauchy_converged(rtol, atol, norm, y, y_diff, f, f_diff) -> Array:
    """optimistix's Cauchy test: both `|y_diff| < atol + rtol·|y|` and
    `|f_diff| < atol + rtol·|f|`, each in `norm`."""
    def small(diff, x):
        return norm(jax.tree.map(lambda d, a: jnp.abs(d) / (atol + rtol * jnp.abs(a)),
                                 diff, x)) < 1
    return small(y_diff, y) & small(f_diff, f)


def _jacobian_normal_equations(fn, y, args) -> tuple[PyTree, Array, Array]:
    """The residuals of `fn` at `y` and their normal equations, from the Jacobian (forward mode,
    one JVP per coordinate of `y`)."""
    flat_y, unravel = jax.flatten_util.ravel_pytree(y)
    residual, linear = jax.linearize(lambda y: fn(y, args)[0], y)

    def column(t):  # one column of J, as a flat (M,) row
        return jax.flatten_util.ravel_pytree(linear(unravel(t)))[0]

    jac = jax.vmap(column)(jnp.eye(flat_y.size, dtype=flat_y.dtype))  # (n, M): J transposed
    r = jax.flatten_util.ravel_pytree(residual)[0]
    return residual, jac @ jac.T, jac @ r


class NormalEquationsLevenbergMarquardt(optx.AbstractLeastSquaresSolver):
    """Levenberg–Marquardt: `optimistix.LevenbergMarquardt`'s iteration, stepping from the
    `n × n` normal equations.

    Each step solves `(JᵀJ + λ I) δ = -Jᵀr` (Cholesky), with the damping `λ` the inverse of the
    step size of `search`, optimistix's classical trust region: a step is accepted when the
    loss `½‖r‖²` falls by at least `low_cutoff` of the reduction the linear model predicts
    (`δᵀJᵀr + ½ δᵀJᵀJ δ`), the step size grows by `high_constant` after a step that falls by
    `high_cutoff` of it and shrinks by `low_constant` after a rejected one. The first step is
    always accepted. The solve stops when an accepted step moved `y` by less than
    `atol + rtol·|y|` and the residuals by less than `atol + rtol·|r|`, both in `norm`
    (optimistix's Cauchy test). So the iterates are those of `optimistix.LevenbergMarquardt`
    with the same `rtol`, `atol` and `norm` (to rounding: `tests/test_levenberg_marquardt.py`).

    `stop_at_start`: whether the test applies at the first evaluation, as in optimistix. There
    it compares the residuals with zero (no step has been taken), so a start whose residuals are
    already under `atol` is returned as it is, however far from the optimum its small residuals
    still leave it. With False the solve takes at least one step.

    `stop_at_rejection`: whether the test also applies to a rejected step (then the solve ends
    at the last accepted point). optimistix applies it to accepted steps only (False). A
    rejected step that is already under the tolerances says that the loss cannot tell so small a
    step from rounding or from the kinks of a noisy image's interpolant; every step after it
    would be smaller still (a rejection only raises the damping) until one is accepted, so
    those steps cannot move the result beyond the tolerances either, and True skips them.

    The normal equations: from `options["normal_equations"]`, when given, a function
    `(y, args, needed) -> (residuals, JᵀJ, Jᵀr)` of the same residuals as `fn` (the same
    pytree) with `J` their Jacobian w.r.t. the flattened `y`, where `needed(residuals)` (a `()`
    bool) says whether the step will use them: it will not after a rejected step or the last
    one, and they may then be anything finite (zeros), left unformed. Otherwise they come from
    `fn`'s Jacobian, one JVP per coordinate of `y`. Only `fn` itself is differentiated, by the
    adjoint of `optimistix.least_squares`.

    When the solve ends, the state's `jtj` is `JᵀJ` at the last point where it was formed (at
    most one converged step from the result): what `refine_corners` reads to tell whether the
    data determine the result.

    Everything is computed in the residuals' dtype.
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Array] = optx.rms_norm
    search: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion()
    stop_at_start: bool = eqx.field(default=True, static=True)
    stop_at_rejection: bool = eqx.field(default=False, static=True)

    def __check_init__(self):
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if not isinstance(value, jax.core.Tracer):  # traced tolerances cannot be read
                check_real(value, name, low=0)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> _State:
        del fn, args, options, tags
        dtype = jnp.result_type(*jax.tree.leaves(f_struct))
        n = jax.flatten_util.ravel_pytree(y)[0].size
        return _State(
            first_step=jnp.array(True),
            y_eval=y,
            step_size=jnp.array(1.0, dtype),
            residual=jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), f_struct),
            loss=jnp.array(0.0, dtype),
            jtj=jnp.zeros((n, n), dtype),
            jtr=jnp.zeros(n, dtype),
            aux=jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct),
            terminate=jnp.array(False),
        )

    def step(self, fn, y, args, options, state: _State, tags):
        del tags
        search = self.search
        y_diff = jax.tree.map(jnp.subtract, state.y_eval, y)
        flat_diff = jax.flatten_util.ravel_pytree(y_diff)[0]
        # the reduction that the last accepted point's normal equations predict for this step
        predicted = flat_diff @ state.jtr + 0.5 * flat_diff @ (state.jtj @ flat_diff)

        def verdict(residual):  # the trust region's and the Cauchy test's, from the residuals
            loss = 0.5 * sum(jnp.sum(jnp.square(r)) for r in jax.tree.leaves(residual))
            actual = loss - state.loss
            accept = (actual <= search.low_cutoff * predicted) | state.first_step
            good = ((actual < search.high_cutoff * predicted) & (predicted < 0)
                    & ~state.first_step)
            residual_diff = jax.tree.map(jnp.subtract, residual, state.residual)
            testable = ~state.first_step if not self.stop_at_start else True
            small = _cauchy_converged(self.rtol, self.atol, self.norm, state.y_eval, y_diff,
                                      residual, residual_diff)
            tested = True if self.stop_at_rejection else accept
            return loss, accept, good, tested & testable & small

        normal_equations = (options or {}).get("normal_equations")
        if normal_equations is None:
            residual, jtj, jtr = _jacobian_normal_equations(fn, state.y_eval, args)
        else:
            # only a step that goes on from this point uses its normal equations
            def needed(residual):
                _, accept, _, terminate = verdict(residual)
                return accept & ~terminate

            residual, jtj, jtr = normal_equations(state.y_eval, args, needed)
            n = state.jtr.size
            if jnp.shape(jtj) != (n, n) or jnp.shape(jtr) != (n,):
                raise ValueError(
                    f"`options['normal_equations']` must return (residuals, JᵀJ, Jᵀr) with JᵀJ "
                    f"of shape ({n}, {n}) and Jᵀr of shape ({n},) for the {n} coordinates of "
                    f"`y`, got shapes {jnp.shape(jtj)} and {jnp.shape(jtr)}")
        # its residuals unused (XLA drops them); without an aux (the refinement's residual),
        # not traced at all: a whole residual more to trace and lower at every solve site
        aux = fn(state.y_eval, args)[1] if jax.tree.leaves(state.aux) else state.aux
        dtype = state.jtr.dtype
        loss, accept, good, terminate = verdict(residual)
        factor = jnp.where(accept, jnp.where(good, search.high_constant, 1.0),
                           search.low_constant)
        step_size = (factor * state.step_size).astype(dtype)
        kept = jax.tree.map(lambda new, old: jnp.where(accept, new, old),
                            (state.y_eval, residual, loss, aux),
                            (y, state.residual, state.loss, state.aux))
        y, residual, loss, aux = kept
        # given normal equations are not formed at the point the solve stops at: the state
        # keeps the last formed ones, whose `jtj` `refine_corners` reads at the end
        formed = accept if normal_equations is None else accept & ~terminate
        jtj, jtr = (jnp.where(formed, new, old) for new, old in
                    ((jtj, state.jtj), (jtr, state.jtr)))

        # as optimistix: a vanishing step size means infinite damping (a zero step)
        positive = step_size > jnp.finfo(dtype).eps
        damping = jnp.where(positive, 1 / jnp.where(positive, step_size, 1), jnp.finfo(dtype).max)
        cholesky = jax.scipy.linalg.cho_factor(jtj + damping * jnp.eye(jtr.size, dtype=dtype))
        flat_y, unravel = jax.flatten_util.ravel_pytree(y)
        delta = jax.scipy.linalg.cho_solve(cholesky, jtr).astype(flat_y.dtype)
        y_eval = unravel(flat_y - delta)
        new_state = _State(first_step=jnp.array(False), y_eval=y_eval, step_size=step_size,
                           residual=residual, loss=loss, jtj=jtj, jtr=jtr, aux=aux,
                           terminate=terminate)
        return y, new_state, aux

    def terminate(self, fn, y, args, options, state: _State, tags):
        return state.terminate, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}
