"""synthesis: the paper's closed forms, their algebra, dtypes, transforms, gradients, degenerate
input and argument errors. Comparisons with kornia, OpenCV and a float64 solve of the paper's
system (13), and the float32 precision study, are in `test_synthesis_reference.py`."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

import persp_jax as pj
from persp_jax import synthesis

UNIT_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])

# Compiled once for the whole module: hypothesis calls them with the same shapes every time.
square_to_quad = jax.jit(pj.square_to_quad)
quad_to_square = jax.jit(pj.quad_to_square)
quad_to_quad = jax.jit(pj.quad_to_quad)
quad_to_quad_solve = jax.jit(functools.partial(pj.quad_to_quad, method="linear_solve"))
transform_points = jax.jit(pj.transform_points)
rectangle_to_quad = jax.jit(synthesis.rectangle_to_quad, static_argnums=0)

# derandomize: the same examples on every run, so that CI does not pass or fail by the draw
PROPERTY = settings(max_examples=15, deadline=None, derandomize=True)


def random_quads(rng, n, size=100.0, offset=0.0, jitter=0.25):
    """`n` quads in TL, TR, BR, BL order: a `size`-px square with each corner moved by up to
    `jitter·size`, placed `offset` px from the origin in a random direction of the first
    quadrant. Convex, with every triangle of corners at least ~0.25 size² (doubled)."""
    q = (UNIT_SQUARE + rng.uniform(-jitter, jitter, (n, 4, 2))) * size
    angle = rng.uniform(0, np.pi / 2, (n, 1))
    return q + offset * np.concatenate([np.cos(angle), np.sin(angle)], -1)[:, None, :]


def homogeneous(points):
    return np.concatenate([points, np.ones(points.shape[:-1] + (1,))], -1)


def assert_proportional(a, b, rtol):
    """`a = λ b` for a scalar λ per matrix (homographies are defined up to scale)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a = a / np.linalg.norm(a, axis=(-2, -1), keepdims=True)
    b = b / np.linalg.norm(b, axis=(-2, -1), keepdims=True)
    sign = np.sign(np.sum(a * b, axis=(-2, -1), keepdims=True))
    np.testing.assert_allclose(a, sign * b, atol=rtol)


quad_params = st.tuples(
    st.integers(0, 2**32 - 1),
    st.sampled_from([1.0, 7.0, 100.0, 640.0, 4000.0]),
    st.sampled_from([0.0, 50.0, 1000.0, 1e4]),
)


def quads_from(params, n=1):
    seed, size, offset = params
    rng = np.random.default_rng(seed)
    return random_quads(rng, n, size, offset), size


# ---------------------------------------------------------------------------------------------
# Known values and the paper's notation
# ---------------------------------------------------------------------------------------------


class TestKnownValues:
    def test_unit_square_is_identity(self):
        for f in (square_to_quad, quad_to_square):
            np.testing.assert_allclose(f(UNIT_SQUARE), np.eye(3), atol=1e-15)
        np.testing.assert_allclose(quad_to_quad(UNIT_SQUARE, UNIT_SQUARE), np.eye(3), atol=1e-15)

    def test_scaled_translated_square_is_affine(self):
        quad = UNIT_SQUARE * [40.0, 30.0] + [5.0, -7.0]
        expected = np.array([[40.0, 0.0, 5.0], [0.0, 30.0, -7.0], [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(square_to_quad(quad), expected, atol=1e-12)
        np.testing.assert_allclose(quad_to_square(quad), np.linalg.inv(expected), atol=1e-12)

    def test_parallelogram_gives_affine_map(self):
        quad = np.array([[10.0, 5.0], [50.0, 15.0], [60.0, 45.0], [20.0, 35.0]])
        h = np.asarray(square_to_quad(quad))
        np.testing.assert_allclose(h[2], [0.0, 0.0, 1.0], atol=1e-15)
        np.testing.assert_allclose(transform_points(h, UNIT_SQUARE), quad, atol=1e-12)

    def test_known_perspective_matrix(self):
        h_true = np.array([[1.2, 0.1, 30.0], [-0.05, 0.9, 12.0], [1e-3, 2e-3, 1.0]])
        src = np.array([[0.0, 0.0], [200.0, 0.0], [200.0, 150.0], [0.0, 150.0]])
        dst = np.asarray(transform_points(h_true, src))
        np.testing.assert_allclose(quad_to_quad(src, dst), h_true, rtol=1e-11, atol=1e-14)
        np.testing.assert_allclose(quad_to_quad_solve(src, dst), h_true, rtol=1e-11, atol=1e-14)

    def test_get_perspective_transform_is_quad_to_quad(self):
        rng = np.random.default_rng(1)
        src, dst = random_quads(rng, 3), random_quads(rng, 3)
        np.testing.assert_array_equal(pj.get_perspective_transform(src, dst),
                                      pj.quad_to_quad(src, dst))

    def test_adjugate_matches_inverse_times_determinant(self):
        m = np.random.default_rng(2).normal(size=(5, 3, 3))
        expected = np.linalg.inv(m) * np.linalg.det(m)[:, None, None]
        np.testing.assert_allclose(pj.adjugate(m), expected, rtol=1e-12, atol=1e-12)
        singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 1.0, 1.0]])
        np.testing.assert_allclose(pj.adjugate(singular) @ singular, np.zeros((3, 3)), atol=1e-12)


class TestPaperNotation:
    def test_paper_matrix_is_transpose(self):
        h = np.random.default_rng(3).normal(size=(2, 3, 3))
        np.testing.assert_array_equal(pj.paper_matrix(h), np.swapaxes(h, -1, -2))

    def test_coefficients_follow_section_4_1(self):
        """a_ij of `square_to_quad` against §4.1, written out as printed (a33 = 1)."""
        rng = np.random.default_rng(4)
        for quad in random_quads(rng, 20, 50.0, 300.0):
            (x0, y0), (x1, y1), (x2, y2), (x3, y3) = quad
            b1, b2, b3, b4, b5 = x1 - x0, x2 - x0, x3 - x0, x1 - x2, x3 - x2
            c1, c2, c3, c4, c5 = y1 - y0, y2 - y0, y3 - y0, y1 - y2, y3 - y2
            d1, d2 = b2 - b1 - b3, c2 - c1 - c3
            den = b4 * c5 - b5 * c4
            a13 = (c5 * d1 - b5 * d2) / den
            a23 = (b4 * d2 - c4 * d1) / den
            expected = {
                "a11": b1 + a13 * x1, "a12": c1 + a13 * y1, "a13": a13,
                "a21": b3 + a23 * x3, "a22": c3 + a23 * y3, "a23": a23,
                "a31": x0, "a32": y0, "a33": 1.0,
            }
            got = pj.paper_coefficients(square_to_quad(quad))
            assert sorted(got) == sorted(expected)
            for name, value in expected.items():
                np.testing.assert_allclose(got[name], value, rtol=1e-11, atol=1e-13, err_msg=name)

    def test_equations_6_7_with_corrected_denominator(self):
        """x = (a11 u + a21 v + a31) / (a13 u + a23 v + 1), y likewise: the paper prints the
        denominator without the `u`; with it, (6)-(7) are what `transform_points` computes."""
        rng = np.random.default_rng(5)
        quad = random_quads(rng, 1, 80.0, 20.0)[0]
        a = pj.paper_coefficients(square_to_quad(quad))
        u, v = rng.uniform(0, 1, (2, 50))
        w = a["a13"] * u + a["a23"] * v + 1.0
        x = (a["a11"] * u + a["a21"] * v + a["a31"]) / w
        y = (a["a12"] * u + a["a22"] * v + a["a32"]) / w
        got = transform_points(square_to_quad(quad), np.stack([u, v], -1))
        np.testing.assert_allclose(got, np.stack([x, y], -1), rtol=1e-12)
        # the printed denominator (no u) is wrong for a perspective quad
        w_typo = a["a13"] + a["a23"] * v + 1.0
        assert not np.allclose((a["a11"] * u + a["a21"] * v + a["a31"]) / w_typo, x, rtol=1e-3)

    def test_corners_map_in_order(self):
        quad = random_quads(np.random.default_rng(6), 1, 30.0, 5.0)[0]
        np.testing.assert_allclose(transform_points(square_to_quad(quad), UNIT_SQUARE), quad,
                                   rtol=1e-12)
        np.testing.assert_allclose(transform_points(quad_to_square(quad), quad), UNIT_SQUARE,
                                   atol=1e-12)


# ---------------------------------------------------------------------------------------------
# Algebra, as properties
# ---------------------------------------------------------------------------------------------


class TestProperties:
    @PROPERTY
    @given(quad_params, quad_params)
    def test_maps_src_corners_to_dst(self, a, b):
        (src, _), (dst, size) = quads_from(a), quads_from(b)
        for f in (quad_to_quad, quad_to_quad_solve):
            got = np.asarray(transform_points(f(src, dst), src))
            np.testing.assert_allclose(got, dst, atol=1e-7 * max(size, np.abs(dst).max()))

    @PROPERTY
    @given(quad_params)
    def test_quad_to_square_inverts_square_to_quad(self, a):
        quad, _ = quads_from(a)
        product = np.asarray(quad_to_square(quad)) @ np.asarray(square_to_quad(quad))
        assert_proportional(product, np.eye(3)[None], 1e-9)

    @PROPERTY
    @given(quad_params, quad_params, quad_params)
    def test_composition(self, a, b, c):
        (qa, _), (qb, _), (qc, _) = quads_from(a), quads_from(b), quads_from(c)
        composed = np.asarray(quad_to_quad(qb, qc)) @ np.asarray(quad_to_quad(qa, qb))
        assert_proportional(composed, quad_to_quad(qa, qc), 1e-7)

    @PROPERTY
    @given(quad_params, quad_params)
    def test_closed_form_and_linear_solve_agree(self, a, b):
        (src, _), (dst, _) = quads_from(a), quads_from(b)
        assert_proportional(quad_to_quad(src, dst), quad_to_quad_solve(src, dst), 1e-8)

    @PROPERTY
    @given(quad_params, quad_params)
    # found by a random draw: 1-px quads 10^4 px from the origin, where H is the identity and
    # the two evaluations' roundings leave its translation at -2.9e-9 and -1.7e-9
    @example((0, 1.0, 1e4), (0, 1.0, 1e4))
    def test_batch_equals_loop(self, a, b):
        (src, _), (dst, _) = quads_from(a, 4), quads_from(b, 4)
        batched = np.asarray(quad_to_quad(src, dst))
        # not bit-equal: XLA may contract multiply-adds differently for another shape, and the
        # rounding grows with the quads' distance from the origin in units of their size
        conditioning = max(1.0, 1e-2 * max(a[2] / a[1], b[2] / b[1]))
        for k in range(4):
            np.testing.assert_allclose(batched[k], quad_to_quad(src[k], dst[k]), rtol=1e-10,
                                       atol=1e-10 * conditioning * np.abs(batched[k]).max())


class TestBatching:
    def test_leading_dims(self):
        rng = np.random.default_rng(7)
        quads = random_quads(rng, 6).reshape(2, 3, 4, 2)
        for f in (pj.square_to_quad, pj.quad_to_square):
            out = f(quads)
            assert out.shape == (2, 3, 3, 3)
            np.testing.assert_allclose(out[1, 2], f(quads[1, 2]), rtol=1e-13)
        assert pj.is_degenerate(quads).shape == (2, 3)
        assert pj.is_convex(quads).shape == (2, 3)

    @pytest.mark.parametrize("method", ["closed_form", "linear_solve"])
    def test_src_dst_broadcast(self, method):
        rng = np.random.default_rng(8)
        src = random_quads(rng, 3).reshape(3, 1, 4, 2)
        dst = random_quads(rng, 2).reshape(1, 2, 4, 2)
        out = np.asarray(pj.quad_to_quad(src, dst, method=method))
        assert out.shape == (3, 2, 3, 3)
        for i in range(3):
            for j in range(2):
                np.testing.assert_allclose(out[i, j], pj.quad_to_quad(src[i, 0], dst[0, j]),
                                           rtol=1e-12, atol=1e-12 * np.abs(out[i, j]).max())
        single = pj.quad_to_quad(src[0, 0], dst, method=method)  # unbatched src
        assert single.shape == (1, 2, 3, 3)

    def test_transform_points_broadcast_and_valid(self):
        rng = np.random.default_rng(9)
        h = np.asarray(pj.quad_to_quad(random_quads(rng, 2), random_quads(rng, 2)))
        points = rng.uniform(0, 100, (5, 2))
        out, valid = pj.transform_points(h, points, return_valid=True)
        assert out.shape == (2, 5, 2) and valid.shape == (2, 5) and bool(valid.all())
        ph = homogeneous(points) @ np.swapaxes(h, -1, -2)
        np.testing.assert_allclose(out, ph[..., :2] / ph[..., 2:], rtol=1e-12)

    def test_point_on_line_at_infinity(self):
        h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, -2.0]])
        out, valid = pj.transform_points(h, np.array([[2.0, 3.0], [1.0, 1.0]]), return_valid=True)
        assert valid.tolist() == [False, True]
        np.testing.assert_allclose(out[0], [2.0, 3.0])  # undivided (x', y'), finite
        np.testing.assert_allclose(out[1], [-1.0, -1.0])


# ---------------------------------------------------------------------------------------------
# dtypes
# ---------------------------------------------------------------------------------------------


class TestDtypes:
    quad = random_quads(np.random.default_rng(10), 2, 50.0, 10.0)

    @pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
    def test_float_kept(self, dtype):
        q = jnp.asarray(self.quad, dtype)
        h = pj.square_to_quad(q)
        for out in (h, pj.quad_to_square(q), pj.quad_to_quad(q, q[::-1]),
                    pj.quad_to_quad(q, q[::-1], method="linear_solve"), pj.adjugate(h),
                    pj.transform_points(h, q), pj.paper_matrix(h)):
            assert out.dtype == dtype

    @pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16])
    def test_low_precision_computed_in_float32(self, dtype):
        q = jnp.asarray(self.quad / 10, dtype)
        reference = pj.quad_to_quad(q.astype(jnp.float32), q[::-1].astype(jnp.float32))
        out = pj.quad_to_quad(q, q[::-1])
        assert out.dtype == dtype
        np.testing.assert_array_equal(out, reference.astype(dtype))
        assert pj.square_to_quad(q).dtype == dtype
        assert pj.transform_points(out, q).dtype == dtype
        assert pj.adjugate(out).dtype == dtype

    def test_integer_promoted(self):
        q = np.array([[0, 0], [10, 0], [12, 9], [1, 11]], np.int32)
        out = pj.square_to_quad(q)
        assert out.dtype == jnp.result_type(float)
        np.testing.assert_allclose(out, pj.square_to_quad(q.astype(np.float64)))
        assert pj.quad_to_quad(q, q.astype(np.float32)).dtype == jnp.float32

    def test_mixed_float_promotes(self):
        q = self.quad[0]
        assert pj.quad_to_quad(q.astype(np.float32), q.astype(np.float64)).dtype == jnp.float64


# ---------------------------------------------------------------------------------------------
# JAX transformations and gradients
# ---------------------------------------------------------------------------------------------


class TestTransformations:
    src = random_quads(np.random.default_rng(11), 3, 60.0, 20.0)
    dst = random_quads(np.random.default_rng(12), 3, 80.0, 5.0)

    def test_vmap_equals_batch(self):
        np.testing.assert_allclose(jax.vmap(pj.quad_to_quad)(self.src, self.dst),
                                   pj.quad_to_quad(self.src, self.dst), rtol=1e-13, atol=1e-16)
        np.testing.assert_allclose(jax.vmap(pj.square_to_quad)(self.src),
                                   pj.square_to_quad(self.src), rtol=1e-13, atol=1e-16)

    def test_jacobians(self):
        s, d = self.src[0], self.dst[0]
        fwd = jax.jacfwd(pj.quad_to_quad, argnums=(0, 1))(s, d)
        rev = jax.jacrev(pj.quad_to_quad, argnums=(0, 1))(s, d)
        for a, b in zip(fwd, rev, strict=True):
            assert a.shape == (3, 3, 4, 2)
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14)
        # H[2,2] = 1 always, so it has no derivative
        np.testing.assert_allclose(fwd[0][2, 2], 0.0, atol=1e-15)

    def test_grad_under_jit_and_vmap(self):
        weights = np.random.default_rng(13).normal(size=(3, 3))

        def loss(s, d):
            return jnp.sum(pj.quad_to_quad(s, d) * weights)

        grad = jax.grad(loss, argnums=(0, 1))
        g = jax.jit(jax.vmap(grad))(self.src, self.dst)
        assert g[0].shape == (3, 4, 2) and bool(jnp.all(jnp.isfinite(g[0])))
        np.testing.assert_allclose(g[1][0], grad(self.src[0], self.dst[0])[1], rtol=1e-12)

    def test_float32_gradients_with_x64_off_under_scan_and_forward_jacobians(self):
        # float32 is synthesised in float64 inside a local x64 context; the transpose of a scan
        # body and optimistix's replayed linearisation run after that context has closed
        s = jnp.asarray(self.src, jnp.float32)
        d = jnp.asarray(self.dst, jnp.float32)
        with jax.enable_x64(False):
            def scanned(d):
                return jax.lax.scan(lambda c, q: (c + pj.quad_to_quad(s[0], q)[0, 2], None),
                                    0.0, d)[0]

            g_scan = jax.jit(jax.grad(scanned))(d)
            g_map = jax.grad(lambda d: jax.lax.map(lambda q: pj.quad_to_quad(s[0], q), d)
                             [:, 0, 2].sum())(d)
            assert g_scan.dtype == jnp.float32
            np.testing.assert_allclose(g_scan, g_map, rtol=1e-5, atol=1e-7)
            # a corner fit whose Jacobian optimistix builds in forward mode
            pts = jnp.concatenate([s[0], 0.5 * (s[0, :2] + s[0, 2:])])
            target = pj.transform_points(pj.quad_to_quad(s[0], d[0]), pts)

            def residual(corners, _):
                return pj.transform_points(pj.quad_to_quad(s[0], corners), pts) - target

            sol = optx.least_squares(residual, optx.LevenbergMarquardt(1e-6, 1e-6),
                                     d[0] + 1.0, max_steps=100, throw=False)
            assert sol.result == optx.RESULTS.successful
            np.testing.assert_allclose(sol.value, d[0], atol=1e-3)

    @pytest.mark.parametrize(
        "name", ["square_to_quad", "quad_to_square", "closed_form", "linear_solve"]
    )
    def test_check_grads_order_2(self, name):
        s, d = self.src[0], self.dst[0] / 40.0
        # eager, not jitted: compiling every second-order jvp/vjp graph takes far longer here
        if name in ("square_to_quad", "quad_to_square"):
            check_grads(getattr(pj, name), (d,), order=2, modes=("fwd", "rev"))
        else:
            f = functools.partial(pj.quad_to_quad, method=name)
            check_grads(f, (s / 40.0, d), order=2, modes=("fwd", "rev"))

    def test_check_grads_transform_points_and_adjugate(self):
        h = np.asarray(pj.quad_to_quad(self.src[0] / 40.0, self.dst[0] / 40.0))
        points = np.random.default_rng(14).uniform(0, 2, (3, 2))
        check_grads(pj.transform_points, (h, points), order=2, modes=("fwd", "rev"))
        check_grads(pj.adjugate, (h,), order=2, modes=("fwd", "rev"))


# ---------------------------------------------------------------------------------------------
# Precision in float64 (float32 against its floor and kornia: test_synthesis_reference.py)
# ---------------------------------------------------------------------------------------------


class TestRectangleToQuad:
    """`rectangle_to_quad(shape, quad)` is `quad_to_quad(template_corners(shape), quad)`."""

    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    @pytest.mark.parametrize("shape", [(64, 64), (96, 128), (33, 200)])
    def test_equals_quad_to_quad(self, dtype, shape):
        quads = random_quads(np.random.default_rng(21), 20, size=150.0, offset=40.0).astype(dtype)
        got = rectangle_to_quad(shape, quads)
        expected = quad_to_quad(pj.template_corners(shape, dtype), quads)
        assert got.dtype == dtype and got.shape == (20, 3, 3)
        rtol = 1e-6 if dtype == np.float32 else 1e-13
        np.testing.assert_allclose(got, expected, rtol=rtol, atol=rtol * float(
            jnp.max(jnp.abs(expected))))

    def test_degenerate_quad_or_template_gives_the_zero_matrix(self):
        collinear = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.0, 5.0]])
        square = random_quads(np.random.default_rng(22), 1)[0]
        np.testing.assert_array_equal(rectangle_to_quad((8, 8), collinear), 0.0)
        np.testing.assert_array_equal(rectangle_to_quad((1, 8), square), 0.0)
        np.testing.assert_array_equal(quad_to_quad(pj.template_corners((1, 8)), square), 0.0)

    def test_bad_input_names_the_argument(self):
        with pytest.raises(ValueError, match="quad"):
            synthesis.rectangle_to_quad((8, 8), np.zeros((3, 2)))
        with pytest.raises(ValueError, match="`shape`"):
            synthesis.rectangle_to_quad((8, -1), np.zeros((4, 2)))

    def test_check_grads(self):
        quad = random_quads(np.random.default_rng(23), 1)[0] / 40.0
        check_grads(functools.partial(synthesis.rectangle_to_quad, (5, 7)), (quad,), order=2,
                    modes=("fwd", "rev"))


def test_float64_far_from_origin():
    """Reprojection error under 1e-9 of the quad's size, 3e5 px from the origin: a template at the
    origin to a quad 3e5 px away and back, and a far quad to a similar one beside it. (Between two
    unrelated tiny perspective quads that far out, even the exact matrix rounded to float64 is off
    by ~1e-6 px: that problem is ill-posed, not the method.)"""
    rng = np.random.default_rng(15)
    for size in (1.0, 30.0, 1000.0):
        template = np.broadcast_to(UNIT_SQUARE * size, (20, 4, 2))
        far = random_quads(rng, 20, size, 3e5)
        beside = far * 1.01 + rng.uniform(-size, size, (20, 1, 2))
        for src, dst in ((template, far), (far, template), (far, beside)):
            for f in (quad_to_quad, quad_to_quad_solve):
                h = np.asarray(f(src, dst))
                ph = homogeneous(src) @ np.swapaxes(h, -1, -2)
                error = np.abs(ph[..., :2] / ph[..., 2:] - dst).max()
                assert error < 1e-9 * size, (f, size, error)


# powers of ten a quad can be scaled by, per dtype: `square_to_quad`'s matrix has entries of the
# quad's scale s, `quad_to_quad`'s entries from 1/s to s and derivatives to 1/s² — kept in range
_SCALES = {np.float32: ((1e-28, 1e-20, 1e-6, 1.0, 1e6, 1e20, 1e28), (1e-18, 1e-9, 1e9, 1e18)),
           np.float64: ((1e-28, 1e-10, 1.0, 1e10, 1e28), (1e-28, 1e28))}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_any_coordinate_scale_gives_the_matrix_and_its_gradient(dtype):
    """Quads scaled by powers of ten far beyond the square root of their dtype's range: the mapped
    points and their Jacobian w.r.t. the corners (through `square_to_quad` or `quad_to_quad`, then
    `transform_points`) are the float64 reference's."""
    rng = np.random.default_rng(16)
    quad, other = random_quads(rng, 2, size=1.0, offset=0.3)
    point = np.array([[0.4, 0.7]])

    def through_square(q, other, x):  # x in the unit square
        return pj.transform_points(pj.square_to_quad(q), x)

    def through_quads(q, other, x):  # x in q's frame
        return pj.transform_points(pj.quad_to_quad(q, other), x)

    for f, scales, in_frame in zip((through_square, through_quads), _SCALES[dtype], (False, True),
                                   strict=True):
        value, jacobian = jax.jit(f), jax.jit(jax.jacobian(f))
        for scale in scales:
            arguments = [a.astype(dtype) for a in (quad * scale, other * scale,
                                                   point * scale if in_frame else point)]
            got, jac = value(*arguments), jacobian(*arguments)
            want = np.asarray(value(*(a.astype(np.float64) for a in arguments)))
            want_jac = np.asarray(jacobian(*(a.astype(np.float64) for a in arguments)))
            rtol = 1e-5 if dtype == np.float32 else 1e-12
            assert np.all(np.isfinite(got)) and np.all(np.isfinite(jac)), (f, scale)
            np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * np.abs(want).max())
            np.testing.assert_allclose(jac, want_jac, rtol=rtol,
                                       atol=rtol * np.abs(want_jac).max())


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_sizes_beyond_the_window_are_degenerate(dtype):
    """Beyond 1e±30 px the closed form's products leave float64's range: such quads are flagged
    and give the zero matrix, with a zero gradient."""
    quad = random_quads(np.random.default_rng(18), 1, size=1.0)[0]
    for scale in (1e-33, 1e33):
        q = (quad * scale).astype(dtype)
        assert bool(pj.is_degenerate(q))
        np.testing.assert_array_equal(pj.square_to_quad(q), 0.0)
        g = jax.grad(lambda q: jnp.sum(pj.quad_to_quad(q, quad.astype(dtype))))(q)
        np.testing.assert_array_equal(g, 0.0)


@pytest.mark.parametrize("offset", [1e5, 1e6, 3e7])
def test_float32_far_translations_keep_h22_one_as_opencv(offset):
    """A quad `offset` px from the origin mapped to one beside it: `H[2, 2] = 1`, as
    `cv2.getPerspectiveTransform` gives, and H = cv2's within float32 rounding."""
    import cv2

    src = random_quads(np.random.default_rng(17), 1, size=100.0)[0]
    dst = src + offset
    h = np.asarray(pj.quad_to_quad(src.astype(np.float32), dst.astype(np.float32)))
    assert h[2, 2] == 1.0
    expected = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    np.testing.assert_allclose(h, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())

# ---------------------------------------------------------------------------------------------
# Degenerate and hostile input
# ---------------------------------------------------------------------------------------------

GOOD = np.array([[10.0, 10.0], [110.0, 20.0], [100.0, 90.0], [5.0, 80.0]])
DEGENERATE = {
    "three collinear (0,1,2)": [[0.0, 0.0], [50.0, 0.0], [100.0, 0.0], [0.0, 80.0]],
    "three collinear (1,2,3)": [[0.0, 0.0], [100.0, 0.0], [50.0, 50.0], [0.0, 100.0]],
    "nearly collinear": [[0.0, 0.0], [50.0, 1e-13], [100.0, 0.0], [0.0, 80.0]],
    "duplicate corner": [[0.0, 0.0], [0.0, 0.0], [100.0, 90.0], [0.0, 80.0]],
    "all corners equal": [[3.0, 4.0]] * 4,
    "all collinear": [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]],
    "NaN corner": [[0.0, 0.0], [np.nan, 0.0], [100.0, 90.0], [0.0, 80.0]],
    "Inf corner": [[0.0, 0.0], [100.0, 0.0], [100.0, np.inf], [0.0, 80.0]],
    "-Inf first corner": [[-np.inf, 0.0], [100.0, 0.0], [100.0, 90.0], [0.0, 80.0]],
}
NOT_CONVEX = {
    "bow-tie": [[0.0, 0.0], [100.0, 0.0], [0.0, 100.0], [100.0, 100.0]],
    "non-convex": [[0.0, 0.0], [100.0, 0.0], [30.0, 30.0], [0.0, 100.0]],
}


def _grads(src, dst):
    weights = np.arange(9.0).reshape(3, 3) - 4.0
    return jax.grad(lambda s, d: jnp.sum(pj.quad_to_quad(s, d) * weights), argnums=(0, 1))(
        src, dst
    )


class TestDegenerate:
    @pytest.mark.parametrize("name", list(DEGENERATE))
    def test_zero_matrix_flag_and_finite_gradient(self, name):
        bad = np.array(DEGENERATE[name])
        assert bool(pj.is_degenerate(bad))
        assert not bool(pj.is_convex(bad))
        for h in (pj.square_to_quad(bad), pj.quad_to_square(bad), pj.quad_to_quad(bad, GOOD),
                  pj.quad_to_quad(GOOD, bad), pj.quad_to_quad(GOOD, bad, method="linear_solve")):
            np.testing.assert_array_equal(h, np.zeros((3, 3)))
        for g in _grads(bad, GOOD) + _grads(GOOD, bad):
            assert bool(jnp.all(jnp.isfinite(g))), name
        g = jax.grad(lambda q: jnp.sum(pj.square_to_quad(q)))(bad)
        assert bool(jnp.all(g == 0))

    def test_degenerate_in_a_batch_leaves_others_alone(self):
        batch = np.stack([GOOD, np.array(DEGENERATE["NaN corner"]), GOOD + 1.0])
        out = np.asarray(pj.quad_to_quad(batch, GOOD[None]))
        assert pj.is_degenerate(batch).tolist() == [False, True, False]
        np.testing.assert_array_equal(out[1], 0.0)
        np.testing.assert_allclose(out[0], np.eye(3), atol=1e-12)
        np.testing.assert_allclose(out[2], pj.quad_to_quad(GOOD + 1.0, GOOD), rtol=1e-13)

    def test_float32_threshold(self):
        # collinear within ~1e-6 relative: degenerate in float32, a valid (steep) quad in float64
        q = np.array([[0.0, 0.0], [50.0, 1e-3], [100.0, 0.0], [0.0, 80.0]])
        assert bool(pj.is_degenerate(q.astype(np.float32)))
        assert not bool(pj.is_degenerate(q))

    @pytest.mark.parametrize("name", list(NOT_CONVEX))
    def test_bow_tie_and_non_convex_have_valid_homographies(self, name):
        quad = np.array(NOT_CONVEX[name])
        assert not bool(pj.is_degenerate(quad))
        assert not bool(pj.is_convex(quad))
        for h in (pj.square_to_quad(quad), pj.quad_to_quad(UNIT_SQUARE, quad),
                  pj.quad_to_quad(UNIT_SQUARE, quad, method="linear_solve")):
            np.testing.assert_allclose(pj.transform_points(h, UNIT_SQUARE), quad, atol=1e-10)
        np.testing.assert_allclose(pj.transform_points(pj.quad_to_square(quad), quad),
                                   UNIT_SQUARE, atol=1e-12)
        for g in _grads(quad, GOOD) + _grads(GOOD, quad):
            assert bool(jnp.all(jnp.isfinite(g)))

    def test_convex_quads_are_convex(self):
        quads = random_quads(np.random.default_rng(16), 20, 10.0, 100.0)
        assert bool(pj.is_convex(quads).all())
        assert bool(pj.is_convex(quads[:, ::-1]).all())  # either orientation

    @pytest.mark.parametrize("dtype", [np.float32, np.float64])
    @pytest.mark.parametrize("method", ["closed_form", "linear_solve"])
    def test_opencv_26916_zero_h22(self, dtype, method):
        """The true H[2,2] is 0 (the line at infinity of the image passes through the origin of
        the source): finite, scaled so the largest entry is 1, and it maps the points."""
        src = np.array([(0, 0), (1280, 0), (0, 1024), (1280, 1024)], dtype)
        dst = np.array([(320, 512), (960, 512), (0, 1024), (1280, 1024)], dtype)
        h = np.asarray(pj.quad_to_quad(dst, src, method=method))  # the inverse direction
        assert np.all(np.isfinite(h))
        assert np.abs(h[2, 2]) <= 1e-6 * np.abs(h).max()
        np.testing.assert_allclose(np.abs(h).max(), 1.0, rtol=1e-6)
        mapped = pj.transform_points(h.astype(np.float64), dst.astype(np.float64))
        np.testing.assert_allclose(mapped, src, atol=2e-3 if dtype == np.float32 else 1e-9)
        # the forward direction is ordinary
        np.testing.assert_allclose(
            pj.transform_points(pj.quad_to_quad(src, dst, method=method), src), dst,
            atol=2e-3 if dtype == np.float32 else 1e-9)
        for g in _grads(dst.astype(np.float64), src.astype(np.float64)):
            assert bool(jnp.all(jnp.isfinite(g)))

    def test_gradient_finite_near_degenerate(self):
        # just above the threshold: finite values and gradients
        q = np.array([[0.0, 0.0], [50.0, 1e-2], [100.0, 0.0], [0.0, 80.0]])
        assert not bool(pj.is_degenerate(q))
        for g in _grads(q, GOOD) + _grads(GOOD, q):
            assert bool(jnp.all(jnp.isfinite(g)))

    def test_under_jit_nothing_raises(self):
        out = jax.jit(pj.quad_to_quad)(np.array(DEGENERATE["NaN corner"]), GOOD)
        np.testing.assert_array_equal(out, 0.0)


class TestCheckQuad:
    def test_good_quads_pass(self):
        pj.check_quad(GOOD)
        pj.check_quad(random_quads(np.random.default_rng(17), 5))
        pj.check_quad(np.array(NOT_CONVEX["bow-tie"]))

    def test_collinear_message(self):
        with pytest.raises(ValueError, match=r"`quad` has three \(nearly\) collinear"):
            pj.check_quad(np.array(DEGENERATE["three collinear (0,1,2)"]))

    def test_nan_message_names_argument_and_index(self):
        batch = np.stack([GOOD, GOOD, np.array(DEGENERATE["NaN corner"])])
        with pytest.raises(ValueError, match=r"`corners` at batch index \(2,\) has a NaN or Inf"):
            pj.check_quad(batch, name="corners")

    def test_shape_checked(self):
        with pytest.raises(ValueError, match="`quad` must have shape"):
            pj.check_quad(np.zeros((3, 2)))


# ---------------------------------------------------------------------------------------------
# Argument errors (at trace time)
# ---------------------------------------------------------------------------------------------


class TestErrors:
    @pytest.mark.parametrize("shape", [(4,), (4, 3), (3, 2), (5, 2), (2, 4), ()])
    def test_bad_quad_shape(self, shape):
        bad = np.zeros(shape)
        for f, name in ((pj.square_to_quad, "quad"), (pj.quad_to_square, "quad"),
                        (pj.is_degenerate, "quad"), (pj.is_convex, "quad")):
            with pytest.raises(ValueError, match=f"`{name}` must have shape \\(\\.\\.\\., 4, 2\\)"):
                f(bad)
        with pytest.raises(ValueError, match="`src` must have shape"):
            pj.quad_to_quad(bad, GOOD)
        with pytest.raises(ValueError, match="`dst` must have shape"):
            pj.quad_to_quad(GOOD, bad)

    def test_bad_matrix_and_points_shapes(self):
        with pytest.raises(ValueError, match=r"`homography` must have shape \(\.\.\., 3, 3\)"):
            pj.transform_points(np.zeros((2, 3)), GOOD)
        with pytest.raises(ValueError, match=r"`points` must have shape \(\.\.\., N, 2\)"):
            pj.transform_points(np.eye(3), np.zeros((4, 3)))
        with pytest.raises(ValueError, match="`matrix` must have shape"):
            pj.adjugate(np.zeros((3, 4)))
        with pytest.raises(ValueError, match="`homography` must have shape"):
            pj.paper_matrix(np.zeros(9))

    def test_batch_dims_must_broadcast(self):
        with pytest.raises(ValueError, match=r"batch dims of `src` \(2,\) and `dst` \(3,\)"):
            pj.quad_to_quad(np.zeros((2, 4, 2)), np.zeros((3, 4, 2)))
        with pytest.raises(ValueError, match="batch dims of `homography`"):
            pj.transform_points(np.zeros((2, 3, 3)), np.zeros((3, 5, 2)))

    def test_complex_and_other_dtypes(self):
        z = GOOD.astype(np.complex64)
        with pytest.raises(TypeError, match="`quad` must be a real floating or integer array"):
            pj.square_to_quad(z)
        with pytest.raises(TypeError, match="`dst`"):
            pj.quad_to_quad(GOOD, z)
        with pytest.raises(TypeError, match="`homography`"):
            pj.transform_points(np.eye(3, dtype=np.complex128), GOOD)
        with pytest.raises(TypeError, match="`quad`"):
            pj.square_to_quad(np.array([["a", "b"]] * 4))

    def test_bad_method(self):
        with pytest.raises(ValueError, match=r"`method` must be one of \('closed_form', "):
            pj.quad_to_quad(GOOD, GOOD, method="svd")

    def test_errors_at_trace_time_under_jit(self):
        with pytest.raises(ValueError, match="`src` must have shape"):
            jax.jit(pj.quad_to_quad)(np.zeros((4, 3)), GOOD)


def test_transform_points_ignores_the_matrix_scale_and_flags_what_has_no_finite_image():
    # a homography is defined up to scale: one near float32's limits maps points as the unit one
    h = np.array([[1.1, 0.1, 3.0], [0.02, 0.9, -2.0], [1e-3, 2e-4, 1.0]], np.float32)
    points = np.array([[10.0, 20.0], [1e10, 2.0], [1e-10, 3.0]], np.float32)
    reference, _ = pj.transform_points(h, points, return_valid=True)
    for scale in (1e30, 1e35, 1e-30, 1e-33):  # no entry subnormal
        got, valid = pj.transform_points(h * np.float32(scale), points, return_valid=True)
        np.testing.assert_allclose(got, reference, rtol=1e-6)
        assert np.all(np.asarray(valid))
    # a NaN point, and an image beyond float32's range, are flagged
    stretch = np.diag([1e30, 1.0, 1.0]).astype(np.float32)
    _, valid = pj.transform_points(stretch, np.array([[np.nan, 1.0], [1e10, 1.0], [1.0, 1.0]],
                                                     np.float32), return_valid=True)
    assert np.asarray(valid).tolist() == [False, False, True]


def test_check_quad_under_jit_is_a_type_error():
    with pytest.raises(TypeError, match="`quad` is traced.*is_degenerate"):
        jax.jit(pj.check_quad)(jnp.zeros((4, 2)))


def test_template_corners_in_a_too_narrow_integer_dtype():
    with pytest.raises(ValueError, match="`dtype` int8 cannot hold"):
        pj.template_corners((300, 300), dtype=np.int8)
    np.testing.assert_array_equal(pj.template_corners((300, 200), dtype=np.int16)[2], [199, 299])
