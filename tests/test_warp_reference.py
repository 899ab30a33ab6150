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


@pytest.mark.parametrize("mode,padding", list(itertools.product(MODES, PADDINGS)))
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


# ---------------------------------------------------------------------------------------------
# Which side of the horizon is sampled, against kornia and OpenCV
# ---------------------------------------------------------------------------------------------

SMALL = ASTRONAUT[20:52, 30:78]  # (32, 48, 3)
FAMILY_OUT = (40, 44)


def _sides_seen(h, image_shape, out_shape):
    """Per output pixel: the sign of w = (adj(H) q)_3; whether its source point (on either side)
    is inside the image (`seen`); and whether it is clear of the image's border by 1e-6 px
    (`clear`, where a mask can be compared without rounding deciding it)."""
    ys, xs = np.mgrid[: out_shape[0], : out_shape[1]].astype(np.float64)
    p = np.einsum("ij,jhw->ihw", np.linalg.inv(h) * np.linalg.det(h),
                  np.stack([xs, ys, np.ones_like(xs)]))
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = p[0] / p[2], p[1] / p[2]
    h_img, w_img = image_shape
    seen = (u >= 0) & (u <= w_img - 1) & (v >= 0) & (v <= h_img - 1)
    distance = np.minimum(np.minimum(np.abs(u), np.abs(u - (w_img - 1))),
                          np.minimum(np.abs(v), np.abs(v - (h_img - 1))))
    return np.sign(p[2]), seen, ~(distance < 1e-6)


def _horizon_family():
    """(name, H): strong random perspectives of the image's rectangle; horizons across the
    source image, with the output frame seeing one side of it or both; horizons outside it. Each
    also as -H. Drawn at random and kept by what the output sees (numpy's own count)."""
    rng = np.random.default_rng(21)
    h_img, w_img = SMALL.shape[:2]
    corners = np.array([[0.0, 0], [w_img - 1, 0], [w_img - 1, h_img - 1], [0, h_img - 1]])
    family = []
    for k in range(6):  # strong perspective: corners moved by up to 45 % of the size
        dst = corners + rng.uniform(-0.45, 0.45, (4, 2)) * [w_img, h_img]
        family.append((f"strong{k}", np.array(pj.quad_to_quad(corners, dst))))
    wanted = {"across, one side seen": 6, "across, both sides seen": 6}
    while any(wanted.values()):
        angle = rng.uniform(0, 2 * np.pi)
        n = np.array([np.cos(angle), np.sin(angle)])
        through = rng.uniform([4, 4], [w_img - 5, h_img - 5])
        h = np.eye(3)
        h[2] = rng.choice([0.05, 0.2]) * np.concatenate([n, [-n @ through]])
        h[:2, 2] = rng.uniform(-80, 80, 2)
        side, seen, _ = _sides_seen(h, (h_img, w_img), FAMILY_OUT)
        counts = [(seen & (side == s)).sum() for s in (1, -1)]
        kind = "across, both sides seen" if min(counts) > 20 else "across, one side seen"
        if max(counts) > 50 and (min(counts) == 0 or min(counts) > 20) and wanted[kind]:
            wanted[kind] -= 1
            family.append((f"{kind} {wanted[kind]}", h))
    for k in range(4):  # the horizon outside the image
        h = np.eye(3)
        h[2, :2] = rng.uniform(-0.01, 0.01, 2)
        h[:2, 2] = rng.uniform(-5, 5, 2)
        family.append((f"outside{k}", h))
    return [(name, sign * h) for name, h in family for sign in (1.0, -1.0)]


def test_horizon_family_matches_kornia_and_opencv():
    """Over the family: where every pixel that sees the image sees it from one side, the mask
    is exactly those pixels and the values are kornia's (float64) and OpenCV's (within its
    1/32-px rounding); where both sides are seen, the side more pixels see is sampled (as
    kornia) and the other is zero; `behind_camera="sample"` is kornia everywhere."""
    family = _horizon_family()
    hs = np.stack([h for _, h in family])
    warp = jax.jit(lambda img, h, bc: pj.warp_perspective(img, h, FAMILY_OUT, behind_camera=bc,
                                                          return_mask=True), static_argnums=2)
    ours, mask = map(np.asarray, warp(SMALL, hs, "mask"))
    sampled, _ = map(np.asarray, warp(SMALL, hs, "sample"))
    img = torch.from_numpy(np.ascontiguousarray(SMALL.transpose(2, 0, 1)))[None]
    expected = kornia.geometry.transform.warp_perspective(
        img.expand(len(family), -1, -1, -1), torch.from_numpy(hs), FAMILY_OUT,
        align_corners=True).numpy().transpose(0, 2, 3, 1)
    small32 = SMALL.astype(np.float32)
    step = max(np.abs(np.diff(small32, axis=0)).max(), np.abs(np.diff(small32, axis=1)).max())
    kinds = {"one side": 0, "both sides": 0}
    for k, (name, h) in enumerate(family):
        side, seen, clear = _sides_seen(h, SMALL.shape[:2], FAMILY_OUT)
        counts = {s: int((seen & (side == s)).sum()) for s in (1, -1)}
        assert counts[1] + counts[-1] > 0, name
        front = 1 if counts[1] >= counts[-1] else -1
        kinds["both sides" if min(counts.values()) else "one side"] += 1
        expected_mask = seen & (side == front)
        np.testing.assert_array_equal(mask[k][clear], expected_mask[clear], err_msg=name)
        np.testing.assert_allclose(sampled[k], expected[k], atol=1e-9, err_msg=name)
        np.testing.assert_allclose(ours[k][side == front], expected[k][side == front],
                                   atol=1e-9, err_msg=name)
        np.testing.assert_array_equal(ours[k][side == -front], 0.0, err_msg=name)
        if not min(counts.values()):  # one side seen: nothing blanked; OpenCV agrees too
            cv = cv2.warpPerspective(small32, h, FAMILY_OUT[::-1], flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            ours32 = np.asarray(pj.warp_perspective(small32, h.astype(np.float32), FAMILY_OUT))
            # OpenCV's 1/32-px source coordinates: compare away from the image's border
            interior = seen & clear
            np.testing.assert_allclose(ours32[interior], cv[interior], atol=(2 / 64) * step + 1e-4,
                                       err_msg=name)
    assert kinds["one side"] >= 30 and kinds["both sides"] == 12, kinds
