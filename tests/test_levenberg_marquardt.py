"""`NormalEquationsLevenbergMarquardt` takes optimistix's `LevenbergMarquardt` iterates: on a
generic problem (its normal equations from the Jacobian, or given), on pytrees, on the
refinement's residual; it keeps float32 problems float32; and only `fn` is differentiated.
`stop_at_rejection` skips only rejected steps under the tolerances.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from persp_jax import NormalEquationsLevenbergMarquardt, refine_corners
from persp_jax.refine import default_solver

# Fit y = a·exp(-b·t) + c·sin(d·t) to noisy samples: non-linear, non-zero residual at the optimum
T = jnp.linspace(0.0, 4.0, 40)
TRUE = jnp.asarray([2.0, 1.3, 0.5, 2.2])
DATA = TRUE[0] * jnp.exp(-TRUE[1] * T) + TRUE[2] * jnp.sin(TRUE[3] * T) + 0.01 * jnp.asarray(
    np.random.default_rng(0).normal(size=T.shape))
START = jnp.asarray([1.0, 0.5, 1.0, 1.8])


def curve_residuals(p, data):
    return p[0] * jnp.exp(-p[1] * T) + p[2] * jnp.sin(p[3] * T) - data


def curve_normal_equations(p, data, needed):
    r = curve_residuals(p, data)
    jac = jax.jacfwd(curve_residuals)(p, data).T  # (4, M)
    return r, jac @ jac.T, jac @ r


def solve(solver, fn=curve_residuals, y0=START, options=None, max_steps=100):
    return optx.least_squares(fn, solver, y0, args=DATA, options=options, max_steps=max_steps,
                              throw=False)


@pytest.mark.parametrize("norm", [optx.rms_norm, optx.max_norm])
def test_iterates_are_optimistix_levenberg_marquardt(norm):
    ours = NormalEquationsLevenbergMarquardt(rtol=1e-10, atol=1e-12, norm=norm)
    theirs = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12, norm=norm)
    for max_steps in (1, 2, 3, 5, 8, 100):  # step by step, then to convergence
        a, b = solve(ours, max_steps=max_steps), solve(theirs, max_steps=max_steps)
        np.testing.assert_allclose(a.value, b.value, rtol=1e-10, atol=1e-12)
        assert int(a.stats["num_steps"]) == int(b.stats["num_steps"])
    assert a.result == optx.RESULTS.successful
    np.testing.assert_allclose(a.value, TRUE, atol=0.05)


def test_given_normal_equations_give_the_same_iterates():
    solver = NormalEquationsLevenbergMarquardt(rtol=1e-10, atol=1e-12)
    given = solve(solver, options={"normal_equations": curve_normal_equations})
    formed = solve(solver)
    np.testing.assert_allclose(given.value, formed.value, rtol=1e-12)
    assert int(given.stats["num_steps"]) == int(formed.stats["num_steps"])


def test_unneeded_normal_equations_are_not_used():
    # garbage where `needed` is False must not change the iterates
    def lazy(p, data, needed):
        r, jtj, jtr = curve_normal_equations(p, data, needed)
        use = needed(r)
        return r, jnp.where(use, jtj, 1e6), jnp.where(use, jtr, -1e6)

    solver = NormalEquationsLevenbergMarquardt(rtol=1e-10, atol=1e-12)
    lazy_sol = solve(solver, options={"normal_equations": lazy})
    np.testing.assert_allclose(lazy_sol.value, solve(solver).value, rtol=1e-12)


def test_normal_equations_of_the_wrong_shape_are_refused():
    def transposed(p, data, needed):
        r, jtj, jtr = curve_normal_equations(p, data, needed)
        return r, jtj, jtr[:, None]

    solver = NormalEquationsLevenbergMarquardt(rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match=r"normal_equations.*\(4,\).*\(4, 1\)"):
        solve(solver, options={"normal_equations": transposed})


def test_pytree_unknowns_and_residuals():
    def fn(p, data):
        r = curve_residuals(jnp.concatenate([p["decay"], p["wave"]]), data)
        return {"head": r[:10], "tail": r[10:]}

    y0 = {"decay": START[:2], "wave": START[2:]}
    ours = solve(NormalEquationsLevenbergMarquardt(rtol=1e-10, atol=1e-12), fn, y0)
    theirs = solve(optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12, norm=optx.rms_norm), fn, y0)
    for key in y0:
        np.testing.assert_allclose(ours.value[key], theirs.value[key], rtol=1e-10)
    assert int(ours.stats["num_steps"]) == int(theirs.stats["num_steps"])


def test_float32_stays_float32_with_x64_enabled():
    t32 = T.astype(jnp.float32)

    def residuals32(p, data):
        return p[0] * jnp.exp(-p[1] * t32) + p[2] * jnp.sin(p[3] * t32) - data

    sol = optx.least_squares(residuals32, NormalEquationsLevenbergMarquardt(1e-5, 1e-6),
                             START.astype(jnp.float32), args=DATA.astype(jnp.float32),
                             throw=False)
    assert sol.value.dtype == jnp.float32
    floating = [x.dtype for x in jax.tree.leaves(sol.state)
                if jnp.issubdtype(x.dtype, jnp.floating)]
    assert floating and all(d == jnp.float32 for d in floating)
    np.testing.assert_allclose(sol.value, TRUE, atol=0.05)


def test_gradients_go_through_the_implicit_adjoint():
    solver = NormalEquationsLevenbergMarquardt(rtol=1e-12, atol=1e-14)

    def fitted(data, options):
        return optx.least_squares(curve_residuals, solver, START, args=data, options=options,
                                  max_steps=200).value

    grad = jax.jacrev(lambda d: fitted(d, {"normal_equations": curve_normal_equations}))(DATA)
    expected = jax.jacrev(lambda d: fitted(d, None))(DATA)
    np.testing.assert_allclose(grad, expected, rtol=1e-8, atol=1e-10)
    # and against central differences along a random direction
    direction = jnp.asarray(np.random.default_rng(1).normal(size=DATA.shape))
    eps = 1e-6
    fd = (fitted(DATA + eps * direction, None) - fitted(DATA - eps * direction, None)) / (2 * eps)
    np.testing.assert_allclose(grad @ direction, fd, rtol=1e-5, atol=1e-7)


def test_refinement_matches_optimistix_levenberg_marquardt():
    # float64, one level: the default solver and optimistix's own, with the same tolerances and
    # norm, end at the same corners after the same steps
    rng = np.random.default_rng(3)
    image = jnp.asarray(rng.random((48, 48)))
    image = jax.scipy.signal.convolve2d(image, jnp.ones((5, 5)) / 25, mode="same")
    true = np.array([[12.0, 11.0], [35.0, 12.0], [34.0, 36.0], [11.0, 35.0]])
    ys, xs = np.mgrid[0:24, 0:24].astype(np.float64)
    from persp_jax.sampling import sample
    from persp_jax.synthesis import quad_to_quad, template_corners, transform_points
    h = quad_to_quad(template_corners((24, 24), jnp.float64), jnp.asarray(true))
    points = transform_points(h, jnp.stack([xs.ravel(), ys.ravel()], -1))
    template = sample(image, points[:, 0], points[:, 1])[0].reshape(24, 24)
    start = true + rng.normal(scale=0.7, size=(4, 2))
    ours_solver = default_solver(jnp.float64)
    theirs_solver = optx.LevenbergMarquardt(ours_solver.rtol, ours_solver.atol,
                                            norm=optx.rms_norm)
    ours = refine_corners(template, image, start, levels=1, solver=ours_solver)
    theirs = refine_corners(template, image, start, levels=1, solver=theirs_solver)
    np.testing.assert_allclose(ours.corners, theirs.corners, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(ours.num_steps, theirs.num_steps)
    assert bool(ours.success) and float(np.max(np.abs(ours.corners - true))) < 1e-4


def rippled_residuals(p, data):
    # a ripple that the derivatives do not see, as the kinks of a noisy image's interpolant:
    # near the optimum, steps under the tolerances are rejected
    ripple = 1e-4 * jnp.sin(1e4 * jax.lax.stop_gradient(p).sum())
    return curve_residuals(p, data) + ripple


@pytest.mark.parametrize("tol", [1e-4, 1e-6])
def test_stop_at_rejection_ends_a_rejected_step_under_the_tolerances(tol):
    tested = solve(NormalEquationsLevenbergMarquardt(tol, tol), rippled_residuals, max_steps=200)
    stopped = solve(NormalEquationsLevenbergMarquardt(tol, tol, stop_at_rejection=True),
                    rippled_residuals, max_steps=200)
    assert tested.result == optx.RESULTS.successful == stopped.result
    # the steps it skips were all rejected: the same point, within the tolerances
    np.testing.assert_allclose(stopped.value, tested.value, rtol=tol, atol=tol)
    assert int(stopped.stats["num_steps"]) < int(tested.stats["num_steps"]) - 5


@pytest.mark.parametrize("tol", [1e-4, 1e-8, 1e-10])
def test_stop_at_rejection_changes_nothing_but_the_rejected_steps(tol):
    # a smooth problem: the same iterates where no step under the tolerances is rejected; at
    # 1e-10 the last steps are at float64's rounding and 12 of them are rejected ones
    tested = solve(NormalEquationsLevenbergMarquardt(tol, tol))
    stopped = solve(NormalEquationsLevenbergMarquardt(tol, tol, stop_at_rejection=True))
    np.testing.assert_allclose(stopped.value, tested.value, rtol=0, atol=tol * 1e-4)
    steps = int(stopped.stats["num_steps"]), int(tested.stats["num_steps"])
    assert steps[0] == steps[1] if tol > 1e-10 else steps[0] < steps[1]


def test_a_start_under_atol_is_kept_unless_stop_at_start_is_false():
    # optimistix's first Cauchy test compares the residuals with zero: a start whose residuals
    # are already under `atol`, yet off the optimum, ends the solve at once
    optimum = solve(NormalEquationsLevenbergMarquardt(rtol=1e-12, atol=1e-14)).value
    start = optimum + jnp.asarray([3e-3, -2e-3, 2e-3, 1e-3])
    fits = dict(rtol=1e-5, atol=0.1)
    theirs = solve(optx.LevenbergMarquardt(**fits, norm=optx.rms_norm), y0=start)
    kept = solve(NormalEquationsLevenbergMarquardt(**fits), y0=start)
    stepped = solve(NormalEquationsLevenbergMarquardt(**fits, stop_at_start=False), y0=start)
    assert int(theirs.stats["num_steps"]) == int(kept.stats["num_steps"]) == 1
    np.testing.assert_array_equal(kept.value, start)
    assert int(stepped.stats["num_steps"]) >= 2
    assert stepped.result == optx.RESULTS.successful
    before = float(jnp.max(jnp.abs(start - optimum)))
    assert float(jnp.max(jnp.abs(stepped.value - optimum))) < 0.5 * before


@pytest.mark.parametrize("rtol, atol", [(float("nan"), 1e-3), (1e-5, -1.0), ("a", 1e-3),
                                        (1e-5, float("inf"))])
def test_bad_tolerances(rtol, atol):
    with pytest.raises(ValueError, match="`rtol`|`atol`"):
        NormalEquationsLevenbergMarquardt(rtol=rtol, atol=atol)
