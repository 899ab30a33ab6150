"""Photometric residuals: known values, invariances, robustness, weights, finiteness; the loss
objects, their string aliases, a loss of one's own (through the refinement too), bad choices."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import skimage.data

import persp_jax as pj
from persp_jax.losses import LOSSES, ROBUST, Charbonnier, Huber, as_loss, photometric_residuals

rng = np.random.default_rng(0)
T = jnp.asarray(rng.random((200, 2)))
V = jnp.asarray(rng.random((200, 2)))
ONES = jnp.ones(200)


def loss(t, v, mask=ONES, valid=ONES, **kw):
    return float(jnp.sum(jnp.square(photometric_residuals(t, v, mask, valid, **kw))) /
                 jnp.sum(jnp.square(mask)))


def loss_array(t, v, mask, kind, robust):
    """`loss` as a traceable function of `v` (the robust kernel's scale 0.5)."""
    return jnp.sum(jnp.square(photometric_residuals(t, v, mask, jnp.ones(len(mask)), loss=kind,
                                                    robust=robust, robust_scale=0.5))
                   ) / jnp.sum(jnp.square(mask))


@pytest.mark.parametrize("robust", ROBUST)
@pytest.mark.parametrize("kind", LOSSES)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_losses_compute_in_their_inputs_dtype(kind, robust, dtype):
    # with JAX's 64-bit mode on (these tests run with it): a NumPy float64 constant would promote
    # float32 statistics, residuals and every solve that uses them to float64
    assert jax.config.jax_enable_x64
    t, v, ones = T.astype(dtype), V.astype(dtype), ONES.astype(dtype)
    loss_object = as_loss(kind, robust)
    assert all(s.dtype == dtype for s in loss_object.statistics(t, v, ones, ones))
    assert photometric_residuals(t, v, ones, ones, loss=kind, robust=robust).dtype == dtype


def test_ssd_known_value():
    # loss = mean over pixels and channels of ((v - t) / std_t)²
    expected = np.mean(((np.asarray(V) - np.asarray(T)) / np.asarray(T).std(0)) ** 2)
    assert loss(T, V) == pytest.approx(expected, rel=1e-9)
    assert loss(T, T) == 0.0


def test_ssd_is_scale_free():
    assert loss(255 * T, 255 * V) == pytest.approx(loss(T, V), rel=1e-9)


def test_zncc_ignores_gain_and_bias():
    assert loss(T, 1.3 * T + 0.1, loss="zncc") == pytest.approx(0.0, abs=1e-12)
    assert loss(T, 1.3 * V + 0.1, loss="zncc") == pytest.approx(loss(T, V, loss="zncc"),
                                                               rel=1e-9)
    # 2 (1 - ZNCC), per channel
    t, v = np.asarray(T), np.asarray(V)
    zncc = np.mean([np.corrcoef(t[:, c], v[:, c])[0, 1] for c in range(2)])
    assert loss(T, V, loss="zncc") == pytest.approx(2 * (1 - zncc), rel=1e-9)


def reference_errors(kind, t, v, p, ridge=0.1):
    """float64 NumPy, from the definitions: the errors `(N, C)` of ZNCC (`u - t'`) or
    QuadraticZNCC (`f(u) - t'`, `f(u)` the standardised `u + c·q`, `q` the part of `u²` that `1`
    and `u` do not explain, `c` its ridge-regularised least-squares coefficient in the
    standardised template `t'`), under the pixel probabilities `p` `(N,)`."""
    def standard(a):
        a = a - p @ a
        return a / np.sqrt(p @ a ** 2)

    out = []
    for ch in range(t.shape[1]):
        tp, u = standard(t[:, ch]), standard(v[:, ch])
        if kind == "zncc":
            out.append(u - tp)
        else:
            q = u ** 2 - 1 - (p @ u ** 3) * u
            c = (p @ (tp * q)) / (p @ q ** 2 + ridge)
            out.append(standard(u + c * q) - tp)
    return np.stack(out, -1)


def quadratic_zncc_reference(t, v, w2, ridge=0.1):
    """float64 NumPy: QuadraticZNCC's loss, the mean over the channels of `E[(f(u) - t')²]`."""
    t, v, w2 = (np.asarray(a, np.float64) for a in (t, v, w2))
    p = w2 / w2.sum()
    return float(np.mean(p @ reference_errors("quadratic_zncc", t, v, p, ridge) ** 2))


def reweighted_reference(kind, t, v, w2, robust, weights=None):
    """float64 NumPy: the loss of ZNCC or QuadraticZNCC (`kind`) with the robust kernel `robust`
    (a callable `e -> ψ(e)`), its statistics re-estimated with each pixel's `w2` times its
    weight, the mean over its channels of `(ψ(e)/e)²` under the estimate before, until no
    pixel's root weight changes by more than 0.02 or 8 estimates; or, given `weights` (N,), with
    those weights (frozen). Returns the loss and the weights of the last estimate."""
    t, v, w2 = (np.asarray(a, np.float64) for a in (t, v, w2))

    def errors(p):
        return reference_errors(kind, t, v, p)

    def factor(e):
        safe = np.where(e == 0, 1.0, e)
        return np.where(e == 0, 1.0, robust(safe) / safe)

    if weights is None:
        weights = np.mean(factor(errors(w2 / w2.sum())) ** 2, axis=-1)
        passes, change = 0, np.inf
        while passes < 7 and change > 0.02:
            new = np.mean(factor(errors(w2 * weights / (w2 * weights).sum())) ** 2, axis=-1)
            change = np.max(np.abs(np.sqrt(new) - np.sqrt(weights)))
            weights, passes = new, passes + 1
    e = errors(w2 * weights / (w2 * weights).sum())
    return float(np.mean(w2[:, None] * robust(e) ** 2) / w2.mean()), weights


def numpy_kernel(name):
    scale = 0.5
    return {"geman_mcclure": lambda e: e / np.sqrt(1 + (e / scale) ** 2),
            "charbonnier": lambda e: e * np.sqrt(2 / (1 + np.sqrt(1 + (e / scale) ** 2)))}[name]


OCCLUDED = V.at[:40].set(jnp.asarray(rng.random((40, 2))) * 3.0)  # 20 % outliers


@pytest.mark.parametrize("robust", ["geman_mcclure", "charbonnier"])
@pytest.mark.parametrize("kind", ["zncc", "quadratic_zncc"])
def test_reweighted_statistics_known_value(kind, robust):
    w2 = np.linspace(0.1, 1.0, 200)
    got = loss(T, OCCLUDED, mask=jnp.sqrt(jnp.asarray(w2)), loss=kind, robust=robust,
               robust_scale=0.5)
    expected, _ = reweighted_reference(kind, T, OCCLUDED, w2, numpy_kernel(robust))
    assert got == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("robust", ["geman_mcclure", "charbonnier"])
@pytest.mark.parametrize("kind", ["zncc", "quadratic_zncc"])
def test_reweighted_statistics_gradients(kind, robust):
    # the derivative holds the reweighting's weights constant: it is the derivative of the
    # float64 reference with the weights frozen at the point, by central differences
    w2 = np.linspace(0.1, 1.0, 200)
    v0 = np.asarray(OCCLUDED, np.float64)
    _, frozen = reweighted_reference(kind, T, v0, w2, numpy_kernel(robust))
    grad = np.asarray(jax.grad(lambda v: loss_array(T, v, jnp.sqrt(jnp.asarray(w2)), kind,
                                                    robust))(jnp.asarray(v0)))
    step = 1e-6
    for i, c in [(0, 0), (5, 1), (60, 0), (150, 1), (199, 0)]:  # outliers and inliers
        up, down = v0.copy(), v0.copy()
        up[i, c] += step
        down[i, c] -= step
        fd = (reweighted_reference(kind, T, up, w2, numpy_kernel(robust), frozen)[0]
              - reweighted_reference(kind, T, down, w2, numpy_kernel(robust), frozen)[0]) / (
                  2 * step)
        assert grad[i, c] == pytest.approx(fd, rel=1e-5, abs=1e-9)


@pytest.mark.parametrize("kind", ["zncc", "quadratic_zncc"])
def test_reweighted_statistics_leave_out_an_occluder(kind):
    # the image is the template under a gain and bias but for 20 % outliers (values 2-3 where
    # the rest is 0.1-1.4): the plain statistics are shifted and widened by them, and leave
    # every other pixel misfit; reweighted by the bounded kernel, they come mostly from the
    # rest (the rest's median residual 0.025 against 0.35 for the ZNCC, 0.056 against 0.18 for
    # the quadratic map)
    image = (1.3 * T + 0.1).at[:40].set(
        2.0 + jnp.asarray(np.random.default_rng(7).random((40, 2))))

    def inlier_residual(robust):
        r = photometric_residuals(T, image, ONES, ONES, loss=kind, robust=robust)
        return float(jnp.median(jnp.abs(r.reshape(200, 2)[40:])))

    assert inlier_residual("geman_mcclure") < 0.5 * inlier_residual(None)


def test_quadratic_zncc_known_value():
    w2 = np.linspace(0.1, 1.0, 200)
    got = loss(T, V, mask=jnp.sqrt(jnp.asarray(w2)), loss="quadratic_zncc")
    assert got == pytest.approx(quadratic_zncc_reference(T, V, w2), rel=1e-9)
    # a ridge of its own
    got = float(jnp.sum(jnp.square(photometric_residuals(
        T, V, ONES, ONES, loss=pj.QuadraticZNCC(ridge=2.0)))) / 200)
    assert got == pytest.approx(quadratic_zncc_reference(T, V, np.ones(200), 2.0), rel=1e-9)


def test_quadratic_zncc_absorbs_a_tone_curve_and_ignores_gain_and_bias():
    # a gamma of the image: most of what ZNCC counts as error is explained by the quadratic
    gamma = T ** 0.5
    assert loss(T, gamma, loss="quadratic_zncc") < 0.05 * loss(T, gamma, loss="zncc")
    for t, v in [(T, 1.3 * V + 0.1), (2.0 * T - 0.5, V)]:
        assert loss(t, v, loss="quadratic_zncc") == pytest.approx(
            loss(T, V, loss="quadratic_zncc"), rel=1e-9)
    assert loss(T, 1.3 * T + 0.1, loss="quadratic_zncc") == pytest.approx(0.0, abs=1e-12)


def test_coarse_levels_are_solved_with_the_zncc_and_convex_kernels_only():
    assert pj.QuadraticZNCC().coarse_loss() == pj.ZNCC()
    assert (pj.QuadraticZNCC(robust=pj.Huber(0.5)).coarse_loss()
            == pj.ZNCC(robust=pj.Huber(0.5)))
    for own in (pj.SSD(), pj.ZNCC(robust=pj.Charbonnier(0.1)), Orientation()):
        assert own.coarse_loss() is own
    # a bounded kernel would flatten the coarse levels' basin: the finest level only
    assert not pj.GemanMcClure.convex and pj.Charbonnier.convex and pj.Huber.convex
    assert pj.SSD(robust=pj.GemanMcClure()).coarse_loss() == pj.SSD()
    assert pj.QuadraticZNCC(robust=pj.GemanMcClure(0.3)).coarse_loss() == pj.ZNCC()


def test_quadratic_zncc_is_zncc_where_there_is_no_curve_to_fit():
    # where the image takes two values, u² is a function of u: no quadratic part to fit, and the
    # ridge keeps the fit finite; the loss is the ZNCC's. A negative of the template stays the
    # worst match (a free quadratic fit would count it as a perfect one)
    v = jnp.asarray((rng.random((200, 2)) > 0.5).astype(np.float64))
    assert loss(T, v, loss="quadratic_zncc") == pytest.approx(loss(T, v, loss="zncc"), rel=1e-9)
    g = jax.grad(lambda v: jnp.sum(jnp.square(photometric_residuals(
        T, v, ONES, ONES, loss="quadratic_zncc"))))(v)
    assert np.all(np.isfinite(np.asarray(g)))
    assert loss(T, 0.9 - 0.5 * T, loss="quadratic_zncc") == pytest.approx(4.0, rel=1e-9)


@pytest.mark.parametrize("offset", [0.0, 1e3, 1e4])
@pytest.mark.parametrize("scale", [1e-8, 1e-5, 1.0, 255.0, 1e19, 1e20])
def test_float32_statistics_keep_their_precision_at_any_offset_and_scale(offset, scale):
    # the moments are taken about the values' own mean and scaled by a power of two: neither an
    # offset (cancellation) nor the values' magnitude (overflow, underflow) costs the loss its
    # precision
    t32, v32 = np.asarray(T, np.float32), np.asarray(V, np.float32)
    image = t32 * np.float32(scale) + np.float32(offset * scale)
    for kind in ("zncc", "quadratic_zncc"):
        assert loss(t32, image, loss=kind) < 1e-4
        assert loss(t32, v32 * np.float32(scale) + np.float32(offset * scale),
                    loss=kind) == pytest.approx(loss(t32, v32, loss=kind), rel=1e-3)
    if offset == 0.0:
        assert loss(t32 * np.float32(scale), v32 * np.float32(scale)) == pytest.approx(
            loss(t32, v32), rel=1e-4)


@pytest.mark.parametrize("spread", [1e-5, 1e-3])
@pytest.mark.parametrize("kind", ["zncc", "quadratic_zncc"])
def test_float32_statistics_of_a_weighted_part_far_from_the_rest(kind, spread):
    # half the samples invalid (0, as outside the image) and the valid half nearly flat about
    # 0.5: moments about the mean of all the values would cancel the valid half's variance away
    # in float32 (ZNCC's loss was then up to ~3400 times too large; the quadratic map's inf)
    t = np.asarray(T[:, :1], np.float32)
    v = np.zeros((200, 1), np.float32)
    v[100:] = 0.5 + spread * np.random.default_rng(3).random((100, 1))
    valid = np.repeat(np.float32([0.0, 1.0]), 100)

    def f(v, valid):
        return jnp.sum(jnp.square(photometric_residuals(t, v, jnp.ones(200, v.dtype), valid,
                                                        loss=kind))) / 200

    expected = float(f(v.astype(np.float64), valid.astype(np.float64)))
    assert float(f(v, valid)) == pytest.approx(expected, rel=2e-3)
    assert 0.0 < expected <= 4.0  # 2 (1 - ρ), ρ >= -1
    for g in jax.grad(f, argnums=(0, 1))(v, valid):
        assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("kind", [Charbonnier, Huber])
def test_robust_residual(kind):
    e = jnp.array([-50.0, -1.0, -1e-3, 0.0, 1e-3, 1.0, 50.0])
    psi = kind(0.1)(e)
    np.testing.assert_allclose(psi[2:5], e[2:5], rtol=1e-4)  # quadratic near 0
    assert np.all(np.sign(psi) == np.sign(e))
    # far out the penalty psi² = 2ρ grows linearly: psi ≈ sqrt(2 ε |e|)
    np.testing.assert_allclose(np.abs(np.asarray(psi)[[0, 6]]), np.sqrt(2 * 0.1 * 50), rtol=1e-2)
    grad = jax.vmap(jax.grad(kind(0.1)))(e)
    assert np.all(np.isfinite(grad))


def test_geman_mcclure_known_values_and_bound():
    e = jnp.array([-50.0, -1.0, -1e-3, 0.0, 1e-3, 1.0, 50.0], jnp.float64)
    scale = 0.5
    psi = pj.GemanMcClure(scale)(e)
    # ρ = (e²/2) / (1 + (e/ε)²) = ψ²/2, computed in float64 NumPy
    e64 = np.asarray(e)
    np.testing.assert_allclose(np.asarray(psi) ** 2 / 2, e64**2 / 2 / (1 + (e64 / scale) ** 2),
                               rtol=1e-12)
    np.testing.assert_allclose(psi[2:5], e[2:5], rtol=1e-5)  # quadratic near 0
    assert np.all(np.sign(psi) == np.sign(e))
    # bounded: ρ <= ε²/2, and the pull ψψ' = ρ' falls beyond the scale
    assert np.all(np.abs(np.asarray(psi)) < scale)
    pull = jax.grad(lambda x: pj.GemanMcClure(scale)(x) ** 2 / 2)
    assert float(pull(jnp.float64(50.0))) < 0.01 * float(pull(jnp.float64(scale)))
    assert np.all(np.isfinite(np.asarray(jax.vmap(jax.grad(pj.GemanMcClure(scale)))(e))))


def _kernel_reference(kind, e, scale):
    """ψ(e) and ψ'(e) in float64 NumPy, in forms that neither cancel nor overflow there."""
    a = e / scale
    h = np.hypot(1.0, a)
    if kind is pj.GemanMcClure:
        return scale * a / h, h ** -3.0
    if kind is pj.Charbonnier:
        return scale * a * np.sqrt(2.0 / (1.0 + h)), np.sqrt((1.0 + h) / 2.0) / h
    far = np.abs(e) > scale
    psi = np.where(far, np.sign(e) * np.sqrt(2.0 * scale * np.maximum(np.abs(e) - scale / 2, 0)),
                   e)
    return psi, np.where(far, np.sqrt(scale / (2.0 * np.maximum(np.abs(e) - scale / 2, 1e-300))),
                         1.0)


@pytest.mark.parametrize("scale", [1e-6, 0.02, 0.5, 1e6])
@pytest.mark.parametrize("kind", [pj.GemanMcClure, pj.Charbonnier, pj.Huber])
def test_robust_kernels_and_their_derivatives_at_any_error_in_float32(kind, scale):
    # from 0 to float32's largest: the kernels once squared the error, which overflows beyond
    # 1.8e19 (ψ read 0, its derivative NaN), and Geman–McClure's derivative cancelled to half
    # its value at 2000 scales
    e = np.array([0.0, 1e-30, 1e-8, 0.3, 1.0, 2.0, 40.0, 2e3, 1e5, 1e10]) * scale
    e = np.concatenate([e, [1e15, 1e20, 1e30, 3e38]])
    e = np.concatenate([e, -e]).astype(np.float32).astype(np.float64)
    kernel = kind(scale)
    with jax.enable_x64(False):
        x = jnp.asarray(e, jnp.float32)
        psi = np.asarray(kernel(x), np.float64)
        slope = np.asarray(jax.vmap(jax.grad(kernel))(x), np.float64)
        factor = np.asarray(kernel.factor(x), np.float64)
        factor_slope = np.asarray(jax.vmap(jax.grad(kernel.factor))(x))
    psi_ref, slope_ref = _kernel_reference(kind, e, scale)
    np.testing.assert_allclose(psi, psi_ref, rtol=2e-6, atol=1e-37)
    np.testing.assert_allclose(slope, slope_ref, rtol=1e-4, atol=1e-30)
    nonzero = e != 0
    np.testing.assert_allclose(factor[nonzero], psi_ref[nonzero] / e[nonzero], rtol=2e-6,
                               atol=1e-37)
    assert np.all(np.isfinite(factor_slope))
    # an infinite error (an SSD whose values overflowed): the bounded kernel's limit, the others
    # infinite, and finite derivatives
    with jax.enable_x64(False):
        inf = jnp.float32(np.inf)
        limit = float(kernel(inf))
        assert limit == (np.float32(scale) if kind is pj.GemanMcClure else np.inf)
        assert float(kernel(-inf)) == -limit
        assert float(kernel.factor(inf)) == 0.0
        for f in (kernel, kernel.factor):
            assert np.isfinite(float(jax.grad(f)(inf)))


def test_a_kernel_of_your_own_gets_its_factor_from_psi():
    # `factor` = ψ(e)/e, 1 at 0 with a finite derivative there, for a kernel that only gives ψ
    class Cauchy(pj.AbstractRobust):
        scale: float = 0.5

        def __call__(self, e):
            return self.scale * jnp.sign(e) * jnp.sqrt(jnp.log1p(jnp.square(e / self.scale)))

    e = jnp.array([-3.0, -0.2, 0.0, 0.2, 3.0], jnp.float64)
    off = np.array([0, 1, 3, 4])
    np.testing.assert_allclose(Cauchy().factor(e)[off], Cauchy()(e)[off] / e[off], rtol=1e-12)
    assert float(Cauchy().factor(e)[2]) == 1.0
    assert np.isfinite(float(jax.grad(lambda x: Cauchy().factor(x))(jnp.float64(0.0))))
    for kernel in (pj.GemanMcClure(), pj.Charbonnier(0.5), pj.Huber(0.5)):  # closed forms
        np.testing.assert_allclose(kernel.factor(e), kernel(e) / jnp.where(e == 0, 1.0, e)
                                   + (e == 0) * (1.0 - kernel(e)), rtol=1e-12)


@pytest.mark.parametrize("robust", ["charbonnier", "geman_mcclure"])
def test_robust_loss_discounts_outliers(robust):
    v = T.at[:40].set(10.0)  # 20 % wild pixels
    assert loss(T, v, robust=robust) < 0.05 * loss(T, v)


def test_a_bounded_kernel_lets_outliers_stop_pulling():
    # the SSD's gradient w.r.t. a wild pixel's value: it shrinks the further off the pixel is
    # under Geman–McClure, and stays (Charbonnier) or grows (none) otherwise
    def pull(robust, value):
        v = V.at[0, 0].set(value)
        g = jax.grad(lambda v: jnp.sum(jnp.square(photometric_residuals(
            T, v, ONES, ONES, loss="ssd", robust=robust,
            robust_scale=0.5 if robust else None))))(v)
        return abs(float(g[0, 0]))

    assert pull("geman_mcclure", 100.0) < 0.1 * pull("geman_mcclure", 5.0)
    assert pull("charbonnier", 100.0) == pytest.approx(pull("charbonnier", 5.0), rel=0.2)
    assert pull(None, 100.0) > 10 * pull(None, 5.0)


def test_weights_exclude_pixels_and_normalise():
    valid = ONES.at[:100].set(0.0)
    v = V.at[:100].set(1e6)  # garbage where invalid
    # only the valid half counts, as a mean over it (not a sum that shrinks when pixels leave)
    assert loss(T, v, valid=valid) == pytest.approx(
        np.mean(((np.asarray(V)[100:] - np.asarray(T)[100:]) / np.asarray(T).std(0)) ** 2))


@pytest.mark.parametrize("kind", ["ssd", "zncc", "quadratic_zncc"])
def test_nothing_inside_is_finite(kind):
    zero = jnp.zeros(200)

    def f(v, valid):
        return jnp.sum(jnp.square(photometric_residuals(T, v, ONES, valid, loss=kind)))

    assert float(f(V, zero)) == 0.0
    for g in jax.grad(f, argnums=(0, 1))(V, zero):
        assert np.all(np.isfinite(np.asarray(g)))
    flat = jnp.full((200, 2), 0.5)
    assert np.all(np.isfinite(np.asarray(photometric_residuals(flat, flat, ONES, ONES,
                                                               loss=kind))))


_T32 = np.asarray(T, np.float32)
_DEGENERATE_PATCHES = {  # template, warped, mask, valid: float32, where underflow happens
    "black warped": (_T32, np.zeros_like(_T32), np.ones(200), np.ones(200)),
    "subnormal warped": (_T32, _T32 * np.float32(1e-38), np.ones(200), np.ones(200)),
    "both black": (np.zeros_like(_T32), np.zeros_like(_T32), np.ones(200), np.ones(200)),
    "both flat": (np.full_like(_T32, 0.5), np.full_like(_T32, 0.5), np.ones(200), np.ones(200)),
    "all masked": (_T32, _T32 * 0.5, np.zeros(200), np.ones(200)),
    "all masked, black": (np.zeros_like(_T32), np.zeros_like(_T32), np.zeros(200), np.ones(200)),
    "nothing inside": (_T32, _T32 * 0.5, np.ones(200), np.zeros(200)),
    "one pixel": (_T32[:1], _T32[:1] * 0.3, np.ones(1), np.ones(1)),
}


@pytest.mark.parametrize("robust", [None, "geman_mcclure", "charbonnier"])
@pytest.mark.parametrize("kind", ["ssd", "zncc", "quadratic_zncc"])
def test_degenerate_patches_have_finite_values_and_gradients_in_float32(kind, robust):
    # flat, black, subnormal, empty or single-pixel patches: the variances sit at their floor,
    # whose powers (the quadratic map's moments) and their derivatives must not underflow
    @jax.jit
    def value_and_grads(*a):
        return jax.value_and_grad(lambda *a: jnp.sum(jnp.square(photometric_residuals(
            *a, loss=kind, robust=robust))), argnums=(0, 1, 2, 3))(*a)

    with jax.enable_x64(False):
        for case, arrays in _DEGENERATE_PATCHES.items():
            value, grads = value_and_grads(*(jnp.asarray(a, jnp.float32) for a in arrays))
            assert np.isfinite(float(value)), case
            for g in grads:
                assert np.all(np.isfinite(np.asarray(g))), case


@pytest.mark.parametrize("robust", [None, "geman_mcclure"])
@pytest.mark.parametrize("kind", ["zncc", "quadratic_zncc"])
def test_normalised_losses_derivatives_at_any_scale_in_float32(kind, robust):
    # the normalised losses do not change with a scale s of both patches, so their derivatives
    # w.r.t. the values scale as 1/s; they were inf or NaN for values near 1e-20 (the quotient's
    # derivative squared a standard deviation under 1e-19, which underflowed), and for flat
    # patches there and near 1e30
    t64, v64 = np.asarray(T[:, :1]), np.asarray(V[:, :1]) * 0.5 + 0.5 * np.asarray(T[:, :1])
    weights = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, T.shape[0]), jnp.float32)

    @jax.jit
    def value_and_grads(t, v):
        return jax.value_and_grad(lambda t, v: jnp.sum(weights * photometric_residuals(
            t, v, ONES.astype(jnp.float32), ONES.astype(jnp.float32), loss=kind,
            robust=robust)), argnums=(0, 1))(t, v)

    with jax.enable_x64(False):
        reference, (t_ref, v_ref) = value_and_grads(*(jnp.asarray(a, jnp.float32)
                                                       for a in (t64, v64)))
        for s in (1e-30, 1e-20, 1e-10, 1e10, 1e20, 1e30, 3e38):
            value, (t_grad, v_grad) = value_and_grads(jnp.asarray(t64 * s, jnp.float32),
                                                      jnp.asarray(v64 * s, jnp.float32))
            np.testing.assert_allclose(value, reference, rtol=1e-4, err_msg=s)
            assert np.all(np.isfinite(np.asarray(t_grad))) and np.all(np.isfinite(v_grad))
            if s > 1e30:
                continue  # (derivatives of order 1/s, under float32's smallest normal number)
            np.testing.assert_allclose(np.asarray(t_grad, np.float64) * s, t_ref, rtol=2e-3,
                                       atol=2e-3 * float(jnp.max(jnp.abs(t_ref))), err_msg=s)
            np.testing.assert_allclose(np.asarray(v_grad, np.float64) * s, v_ref, rtol=2e-3,
                                       atol=2e-3 * float(jnp.max(jnp.abs(v_ref))), err_msg=s)
        for s in (1e-30, 1e-20, 1e-10, 1e10, 1e20, 1e30, 3e38):
            for level in (0.0, s):  # a flat image patch
                value, grads = value_and_grads(jnp.asarray(t64 * s, jnp.float32),
                                               jnp.full(v64.shape, level, jnp.float32))
                assert np.isfinite(float(value)), (s, level)
                for g in grads:
                    assert np.all(np.isfinite(np.asarray(g))), (s, level)


@pytest.mark.parametrize("kind", ["ssd", "zncc", "quadratic_zncc"])
def test_non_finite_values_count_as_masked_or_invalid(kind):
    # a NaN or Inf value (warped or template) takes no part, as an invalid or masked pixel does:
    # the same residuals as with that pixel's weight 0, and 0 there
    bad_v, bad_t = V.at[3, 0].set(jnp.inf), T.at[7, 1].set(jnp.nan)
    got = photometric_residuals(bad_t, bad_v, ONES, ONES, loss=kind, robust="geman_mcclure")
    expected = photometric_residuals(T, V, ONES.at[7].set(0.0), ONES.at[3].set(0.0), loss=kind,
                                     robust="geman_mcclure")
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-15)


def test_no_pixels_is_an_error():
    with pytest.raises(ValueError, match="`template`.*at least one pixel"):
        photometric_residuals(np.zeros((0, 1)), np.zeros((0, 1)), np.zeros(0), np.zeros(0))


def test_bad_choice():
    # a ValueError naming the argument; under runtime type checking the Literal annotation's
    # TypeError, naming it too
    with pytest.raises((ValueError, TypeError), match="loss"):
        photometric_residuals(T, V, ONES, ONES, loss="l1")
    with pytest.raises((ValueError, TypeError), match="robust"):
        photometric_residuals(T, V, ONES, ONES, robust="tukey")


# (the normalised losses with a kernel: `test_reweighted_statistics_gradients`)
@pytest.mark.parametrize("kind,robust", [("ssd", None), ("zncc", None), ("ssd", "charbonnier"),
                                         ("ssd", "huber"), ("ssd", "geman_mcclure"),
                                         ("quadratic_zncc", None)])
def test_gradients_check_grads(kind, robust):
    from jax.test_util import check_grads

    n = 40
    t, v = np.asarray(T[:n], np.float64), np.asarray(V[:n], np.float64)
    valid = np.linspace(0.2, 1.0, n)

    def f(v, valid):
        return photometric_residuals(t, v, jnp.ones(n), valid, loss=kind, robust=robust,
                                     robust_scale=0.5 if robust else None)

    # a small step: the robust kernels bend sharply at the scale, which a 1e-4 step straddles
    check_grads(f, (v, valid), order=1, modes=("fwd", "rev"), eps=1e-6)


@pytest.mark.parametrize("kind", ["ssd", "zncc", "quadratic_zncc"])
def test_gradients_wrt_template_and_mask(kind):
    # through `template_statistics` (the SSD's unit, the template's own weight) as well
    from jax.test_util import check_grads

    n = 40
    t, v = np.asarray(T[:n], np.float64), np.asarray(V[:n], np.float64)
    mask = np.linspace(0.3, 1.0, n)

    def f(t, mask):
        return photometric_residuals(t, v, mask, jnp.ones(n), loss=kind)

    check_grads(f, (t, mask), order=1, modes=("fwd", "rev"), eps=1e-6)


# ---------------------------------------------------------------------------------------------
# The loss objects: aliases, a loss of one's own, bad choices
# ---------------------------------------------------------------------------------------------


class Orientation(pj.AbstractLoss):
    """`AbstractLoss`'s docstring example: a gradient-orientation loss."""

    eps: float = 1e-3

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


def test_strings_are_aliases_of_the_loss_objects():
    assert as_loss("ssd") == pj.SSD() and as_loss("zncc") == pj.ZNCC()
    assert as_loss("quadratic_zncc") == pj.QuadraticZNCC()
    assert as_loss("ssd", "charbonnier") == pj.SSD(robust=pj.Charbonnier(0.02))
    assert as_loss("zncc", "huber", 0.5) == pj.ZNCC(robust=pj.Huber(0.5))
    assert as_loss(pj.ZNCC(), pj.Huber(0.3)) == pj.ZNCC(robust=pj.Huber(0.3))
    assert as_loss("zncc", "geman_mcclure") == pj.ZNCC(robust=pj.GemanMcClure(0.5))
    # "auto", the refinement's default: Geman–McClure for a name, a loss object as it is
    assert as_loss("quadratic_zncc", "auto") == pj.QuadraticZNCC(robust=pj.GemanMcClure())
    assert as_loss("ssd", "auto", 0.3) == pj.SSD(robust=pj.GemanMcClure(0.3))
    for obj in (pj.ZNCC(), pj.SSD(robust=pj.Huber(0.1))):
        assert as_loss(obj, "auto") == obj
    custom = Orientation()
    assert as_loss(custom) is custom
    assert as_loss(custom, "auto") is custom
    for name, obj, robust in [("ssd", pj.SSD(), None), ("zncc", pj.ZNCC(), None),
                              ("ssd", pj.SSD(robust=pj.Huber(0.5)), "huber")]:
        scale = 0.5 if robust else None
        np.testing.assert_array_equal(
            photometric_residuals(T, V, ONES, ONES, loss=name, robust=robust, robust_scale=scale),
            photometric_residuals(T, V, ONES, ONES, loss=obj))


@pytest.mark.parametrize("loss", [pj.SSD(), pj.ZNCC(robust=pj.Charbonnier(0.1)),
                                  pj.QuadraticZNCC()])
def test_builtin_losses_ignore_the_pixel_layout(loss):
    mask, valid = jnp.linspace(0.2, 1.0, 200), jnp.linspace(1.0, 0.5, 200)
    flat = photometric_residuals(T, V, mask, valid, loss=loss)
    grid = photometric_residuals(T.reshape(10, 20, 2), V.reshape(10, 20, 2), mask.reshape(10, 20),
                                 valid.reshape(10, 20), loss=loss)
    np.testing.assert_array_equal(flat, grid)


def test_custom_loss_through_photometric_residuals():
    t, v = T.reshape(10, 20, 2), V.reshape(10, 20, 2)
    ones = jnp.ones((10, 20))
    r = photometric_residuals(t, v, ones, ones, loss=Orientation())
    assert r.shape == (9 * 19 * 2,)
    assert float(jnp.max(jnp.abs(photometric_residuals(t, t, ones, ones,
                                                       loss=Orientation())))) == 0.0
    # blind to the contrast and its sign, as the orientation of the gradients is
    np.testing.assert_allclose(photometric_residuals(t, 0.5 - 3 * t, ones, ones,
                                                     loss=Orientation(1e-9)), 0.0, atol=1e-9)


def test_bad_loss_objects():
    with pytest.raises(ValueError,
                       match=r"`loss` must be one of \('ssd', 'zncc', 'quadratic_zncc'\)"):
        as_loss("l1")
    # (TypeErrors: under runtime type checking the annotation's, naming the argument)
    with pytest.raises(TypeError, match="loss"):
        as_loss(3)
    with pytest.raises(TypeError, match="loss"):
        as_loss(pj.SSD)
    with pytest.raises(TypeError, match="robust"):
        as_loss("ssd", 0.5)
    with pytest.raises(ValueError, match="robust_scale"):
        as_loss("ssd", "huber", 0.0)
    with pytest.raises(ValueError, match="`robust` applies to the built-in losses"):
        as_loss(Orientation(), "huber")
    with pytest.raises(ValueError, match="`robust` given twice"):
        as_loss(pj.SSD(robust=pj.Huber()), "charbonnier")
    with pytest.raises(ValueError, match="`scale` of Charbonnier"):
        pj.Charbonnier(-1.0)
    # beyond [1e-6, 1e6] a kernel is a constant or the square in float32, its derivative NaN
    for scale in (0.0, float("inf"), "0.5", True, 1e-30, 1e9, jnp.ones(2)):
        with pytest.raises(ValueError, match="`scale` of GemanMcClure"):
            pj.GemanMcClure(scale)
    # NumPy and JAX scalars are numbers (kept as Python floats: the field is static)
    for scale in (np.float32(0.25), np.int64(2), jnp.asarray(0.5)):
        assert pj.Huber(scale).scale == float(scale)
    for scale in (1e-30, 1e9):
        with pytest.raises(ValueError, match="robust_scale"):
            as_loss("ssd", "charbonnier", scale)
    # a scale that no kernel named by a string would use
    for loss_arg, robust in [("ssd", None), ("zncc", pj.Huber()), (pj.ZNCC(), "auto")]:
        with pytest.raises(ValueError, match="`robust_scale`.*ignored"):
            as_loss(loss_arg, robust, 0.3)
    for ridge in (0.0, -1.0, float("nan"), "0.1", True):
        with pytest.raises(ValueError, match="`ridge` of QuadraticZNCC"):
            pj.QuadraticZNCC(ridge=ridge)
    with pytest.raises(TypeError, match="robust"):
        pj.SSD(robust="huber")
    with pytest.raises(TypeError, match="abstract"):
        pj.AbstractLoss()


def test_refine_with_a_custom_loss_converges_on_a_photograph():
    image = skimage.data.camera().astype(np.float32) / 255.0
    x0, y0, s = 200, 120, 48
    true = np.array([[x0, y0], [x0 + s - 1, y0], [x0 + s - 1, y0 + s - 1], [x0, y0 + s - 1]],
                    np.float32)
    starts = true + np.random.default_rng(1).normal(0, 2.0, (2, 4, 2)).astype(np.float32)
    refine = jax.jit(jax.vmap(lambda c: pj.refine_corners(
        image[y0:y0 + s, x0:x0 + s], image, c, loss=Orientation())))
    result = refine(jnp.asarray(starts))
    assert np.all(np.asarray(result.success))
    assert np.max(np.abs(np.asarray(result.corners) - true)) < 0.05
    assert np.all(np.abs(starts - true).max(axis=(1, 2)) > 1.0)


def test_weights_outside_the_unit_interval_are_clipped_and_non_finite_ones_are_zero():
    rng = np.random.default_rng(31)
    template, warped = rng.random((50, 2)), rng.random((50, 2))
    mask, valid = rng.random(50), rng.random(50)
    wild = mask.copy()
    wild[:10], wild[10:20], wild[20:25] = 255.0, 1e30, -3.0
    wild[25:30] = np.nan
    clipped = mask.copy()
    clipped[:20], clipped[20:30] = 1.0, 0.0
    for loss in ("ssd", "zncc"):
        got = pj.photometric_residuals(template, warped, wild, valid * 7.0, loss=loss)
        want = pj.photometric_residuals(template, warped, clipped, np.minimum(valid * 7.0, 1.0),
                                        loss=loss)
        assert np.all(np.isfinite(got))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("shape", [(5, 0), (3, 4, 0)])
def test_no_channels_is_an_error_naming_the_template(shape):
    with pytest.raises(ValueError, match="`template`.*C >= 1"):
        pj.photometric_residuals(np.zeros(shape), np.zeros(shape), np.ones(shape[:-1]),
                                 np.ones(shape[:-1]))
