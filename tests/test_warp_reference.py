"""`warp_perspective` against its references: kornia (values and corner gradients, float64), an
exact float64 bilinear reference, and OpenCV `warpPerspective` (within its 1/32-px rounding)."""

import itertools

import cv2
import jax
import jax.numpy as jnp
import kornia
import numpy as np
import pytest
import skimage.data
import torch

import persp_jax as pj

# a real photograph, downsized: (128, 128, 3) float64 in [0, 1]
ASTRONAUT = skimage.data.astronaut()[::4, ::4].astype(np.float64) / 255.0
# a small perspective warp whose whole output is in front of the camera
SRC = np.array([[0.0, 0.0], [127, 0], [127, 127], [0, 127]])
DST = np.array([[6.3, -4.1], [121.7, 9.2], [131.4, 118.8], [-3.2, 124.5]])
H = np.array(pj.quad_to_quad(SRC, DST))
OUT_SHAPE = (120, 136)
MODES = ("bilinear", "nearest", "bicubic")
PADDINGS = ("zeros", "border", "reflection", "fill")
FILL = np.array([0.2, 0.5, 0.9])


def _kornia_warp(image, h, out_shape, mode, padding):
    img = torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1)))[None]
    extra = {"fill_value": torch.from_numpy(FILL)} if padding == "fill" else {}
    out = kornia.geometry.transform.warp_perspective(
        img, torch.from_numpy(np.array(h))[None], out_shape, mode=mode, padding_mode=padding,
        align_corners=True, **extra)
    return out[0].numpy().transpose(1, 2, 0)


@pytest.fixture(scope="module")
def all_warps():
    """Every (mode, padding) warp of ASTRONAUT by H, computed in one compiled function."""

    @jax.jit
    def warps(image, h):
        return {(m, p): pj.warp_perspective(image, h, OUT_SHAPE, mode=m, padding=p, fill_value=FILL)
                for m, p in itertools.product(MODES, PADDINGS)}

    return warps(ASTRONAUT, H)


@pytest.mark.parametrize("mode,padding", itertools.product(MODES, PADDINGS))
def test_matches_kornia(all_warps, mode, padding):
    expected = _kornia_warp(ASTRONAUT, H, OUT_SHAPE, mode, padding)
    np.testing.assert_allclose(all_warps[mode, padding], expected, rtol=0, atol=1e-10)


def test_matches_exact_float64_bilinear_reference(all_warps):
    """Inverse matrix, perspective divide and four taps, written out independently in numpy."""
    h_img, w_img, _ = ASTRONAUT.shape
    ys, xs = np.mgrid[: OUT_SHAPE[0], : OUT_SHAPE[1]].astype(np.float64)
    pts = np.linalg.inv(H) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    u, v = pts[0] / pts[2], pts[1] / pts[2]
    expected = np.zeros((u.size, 3))
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    for du, dv in itertools.product((0, 1), (0, 1)):
        iu, iv = u0 + du, v0 + dv
        weight = (1 - np.abs(u - iu)) * (1 - np.abs(v - iv))
        inside = (iu >= 0) & (iu < w_img) & (iv >= 0) & (iv < h_img)
        taps = ASTRONAUT[np.clip(iv, 0, h_img - 1), np.clip(iu, 0, w_img - 1)]
        expected += np.where(inside, weight, 0.0)[:, None] * taps
    np.testing.assert_allclose(all_warps["bilinear", "zeros"],
                               expected.reshape(OUT_SHAPE + (3,)), rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "mode,padding",
    [("bilinear", "zeros"), ("bilinear", "border"), ("bilinear", "reflection"),
     ("bicubic", "zeros"), ("bicubic", "border")],
)
def test_matches_opencv_within_its_rounding(mode, padding):
    image = ASTRONAUT.astype(np.float32)
    flags = {"bilinear": cv2.INTER_LINEAR, "bicubic": cv2.INTER_CUBIC}[mode]
    border = {"zeros": cv2.BORDER_CONSTANT, "border": cv2.BORDER_REPLICATE,
              "reflection": cv2.BORDER_REFLECT_101}[padding]
    expected = cv2.warpPerspective(image, H, OUT_SHAPE[::-1], flags=flags, borderMode=border,
                                   borderValue=0)
    ours = np.asarray(pj.warp_perspective(image, H.astype(np.float32), OUT_SHAPE, mode=mode,
                                          padding=padding))
    # OpenCV rounds the source coordinates to 1/32 px: an error of up to 1/64 px per axis, times
    # the largest difference between neighbouring pixels (the bicubic kernel overshoots, x2)
    step = max(np.abs(np.diff(image, axis=0)).max(), np.abs(np.diff(image, axis=1)).max())
    bound = (2 / 64) * step * (2 if mode == "bicubic" else 1) + 1e-5
    np.testing.assert_allclose(ours, expected, rtol=0, atol=bound)
    # and the rounding is the only difference: most pixels agree far better than the bound
    assert np.median(np.abs(ours - expected)) < bound / 4


def test_corner_gradient_matches_kornia_autograd():
    """d/dcorners of a photometric loss of rectify(), against torch autograd through kornia's
    get_perspective_transform + warp_perspective."""
    template_shape = (40, 48)
    true_quad = np.array([[30.0, 22], [92, 28], [96, 90], [26, 84]])
    template = np.array(pj.rectify(ASTRONAUT, true_quad, template_shape))
    corners = true_quad + np.array([[1.3, -0.7], [-0.4, 1.1], [0.8, 0.6], [-1.2, -0.3]])
    target = pj.template_corners(template_shape)

    def loss(c):
        h = pj.quad_to_quad(c, target)
        out = pj.warp_perspective(ASTRONAUT, h, template_shape)
        return jnp.mean((out - template) ** 2)

    our_loss, ours = jax.jit(jax.value_and_grad(loss))(corners)

    c = torch.tensor(corners[None], requires_grad=True)
    h = kornia.geometry.transform.get_perspective_transform(c, torch.from_numpy(
        np.array(target))[None])
    img = torch.from_numpy(np.ascontiguousarray(ASTRONAUT.transpose(2, 0, 1)))[None]
    out = kornia.geometry.transform.warp_perspective(img, h, template_shape, align_corners=True)
    torch_loss = torch.mean((out - torch.from_numpy(template.transpose(2, 0, 1))[None]) ** 2)
    torch_loss.backward()
    expected = c.grad[0].numpy()

    np.testing.assert_allclose(float(our_loss), float(torch_loss.detach()), rtol=1e-10)
    np.testing.assert_allclose(ours, expected, rtol=1e-7, atol=1e-12)
    assert np.abs(expected).max() > 1e-4
