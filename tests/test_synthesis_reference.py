"""synthesis against references: a float64 numpy solve of the paper's system (13), kornia's
`get_perspective_transform`, OpenCV's `getPerspectiveTransform`, torch autograd through kornia,
and the float32 precision study (our matrix against the float32 floor and against kornia)."""

import cv2
import jax
import jax.numpy as jnp
import kornia
import numpy as np
import pytest
import torch
from test_synthesis import homogeneous, random_quads

import persp_jax as pj
from bench.synthesis import exact_homography as solve_system_13

quad_to_quad = jax.jit(pj.quad_to_quad)

# (size, offset) in px: small and large quads, at the origin and far from it
SHAPES = [(1.0, 0.0), (1.0, 1e3), (20.0, 0.0), (20.0, 1e4), (300.0, 50.0), (300.0, 5e3),
          (4000.0, 0.0), (4000.0, 1e4)]


def reprojection_error(h, src, dst):
    """Largest corner error of `h` applied to `src`, evaluated in float64."""
    ph = homogeneous(np.asarray(src, np.float64)) @ np.swapaxes(np.asarray(h, np.float64), -1, -2)
    return np.abs(ph[..., :2] / ph[..., 2:] - dst).max()


def kornia_h(src, dst, dtype=torch.float64):
    return kornia.geometry.transform.get_perspective_transform(
        torch.as_tensor(src, dtype=dtype), torch.as_tensor(dst, dtype=dtype)).numpy()


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(20)
    return [(size, offset, random_quads(rng, 40, size, offset), random_quads(rng, 40, size, offset))
            for size, offset in SHAPES]


class TestFloat64References:
    def test_against_system_13(self, pairs):
        for size, offset, src, dst in pairs:
            ours, ref = np.asarray(quad_to_quad(src, dst)), solve_system_13(src, dst)
            scale = np.abs(ref).max((-2, -1), keepdims=True)
            np.testing.assert_allclose(ours / scale, ref / scale, atol=1e-8, err_msg=(size, offset))

    def test_linear_solve_against_system_13(self, pairs):
        size, offset, src, dst = pairs[5]
        ours = np.asarray(pj.quad_to_quad(src, dst, method="linear_solve"))
        ref = solve_system_13(src, dst)
        scale = np.abs(ref).max((-2, -1), keepdims=True)
        np.testing.assert_allclose(ours / scale, ref / scale, atol=1e-8)

    def test_against_kornia(self, pairs):
        for size, offset, src, dst in pairs:
            ours, ref = np.asarray(quad_to_quad(src, dst)), kornia_h(src, dst)
            # kornia works in the raw frame: compare what the matrices do, relative to the size
            assert reprojection_error(ref, src, dst) < 1e-6 * max(size, offset), (size, offset)
            assert reprojection_error(ours, src, dst) < 1e-9 * max(size, offset), (size, offset)
            if offset <= 10 * size:  # where kornia's own rounding is small, entries agree too
                scale = np.abs(ref).max((-2, -1), keepdims=True)
                np.testing.assert_allclose(ours / scale, ref / scale, atol=1e-9)

    def test_against_opencv(self, pairs):
        for size, offset, src, dst in pairs:
            for k in range(0, 40, 8):
                s32, d32 = src[k].astype(np.float32), dst[k].astype(np.float32)
                ref = cv2.getPerspectiveTransform(s32, d32)
                ours = np.asarray(quad_to_quad(s32.astype(np.float64), d32.astype(np.float64)))
                tol = 1e-9 * max(size, offset)
                assert reprojection_error(ours, s32, d32) < tol
                # OpenCV solves the raw 8x8 system with LU: good near the origin, not far out
                if offset <= size:
                    np.testing.assert_allclose(ours / np.abs(ours).max(), ref / np.abs(ref).max(),
                                               atol=1e-7, err_msg=(size, offset))

    def test_opencv_single_known_case(self):
        src = np.array([[0, 0], [639, 0], [639, 479], [0, 479]], np.float32)
        dst = np.array([[12, 30], [600, 4], [630, 470], [25, 440]], np.float32)
        np.testing.assert_allclose(quad_to_quad(src, dst), cv2.getPerspectiveTransform(src, dst),
                                   rtol=2e-5, atol=1e-9)


class TestGradientsAgainstTorch:
    def test_grad_of_scalar_of_h(self, pairs):
        """d/d(corners) of sum(W ⊙ H) against torch autograd through kornia, float64."""
        weights = np.random.default_rng(21).normal(size=(3, 3))
        grad = jax.jit(jax.grad(lambda s, d: jnp.sum(pj.quad_to_quad(s, d) * weights),
                                argnums=(0, 1)))
        for _, _, src, dst in (pairs[2], pairs[4]):
            s = torch.tensor(src[:1], dtype=torch.float64, requires_grad=True)
            d = torch.tensor(dst[:1], dtype=torch.float64, requires_grad=True)
            h = kornia.geometry.transform.get_perspective_transform(s, d)
            (h[0] * torch.as_tensor(weights)).sum().backward()
            gs, gd = grad(src[0], dst[0])
            np.testing.assert_allclose(gs, s.grad[0].numpy(), rtol=1e-7,
                                       atol=1e-9 * np.abs(s.grad.numpy()).max())
            np.testing.assert_allclose(gd, d.grad[0].numpy(), rtol=1e-7,
                                       atol=1e-9 * np.abs(d.grad.numpy()).max())


# ---------------------------------------------------------------------------------------------
# float32 precision: our float32 H against the floor (the exact H rounded to float32)
# ---------------------------------------------------------------------------------------------

FAMILIES = [(size, offset) for size in (1.0, 30.0, 1000.0, 4000.0) for offset in (0.0, 1e3, 1e4)]


def test_float32_at_the_floor_and_better_than_kornia():
    """Per family of 100 quad pairs of one size (1..4000 px) at one offset (0..1e4 px): the max
    reprojection error of our float32 H, evaluated in float64, is at most 1.5x the floor's, and
    closer to it than kornia's float32 result."""
    rng = np.random.default_rng(22)
    table = []
    for size, offset in FAMILIES:
        src = random_quads(rng, 100, size, offset).astype(np.float32)
        dst = random_quads(rng, 100, size, offset).astype(np.float32)
        exact = solve_system_13(src.astype(np.float64), dst.astype(np.float64))
        floor = reprojection_error(exact.astype(np.float32), src, dst)
        ours = np.asarray(quad_to_quad(jnp.asarray(src), jnp.asarray(dst)))
        assert ours.dtype == np.float32
        theirs = kornia_h(src, dst, torch.float32)
        table.append((size, offset, reprojection_error(ours, src, dst) / floor,
                      reprojection_error(theirs, src, dst) / floor))
    for _, _, ours, theirs in table:
        assert ours <= 1.5, table
        # the floor is not a bound for every other float32 matrix on a given set of quads (kornia
        # lands just under it on some families by luck): "closer to the floor" is the test
        assert abs(ours - 1.0) <= abs(theirs - 1.0), table
    assert max(t[3] for t in table) > 1.5 * max(t[2] for t in table), table
