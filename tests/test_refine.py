"""refine_corners: convergence on a real photograph (float32, float64), illumination with the
normalised loss, occlusion with the robust loss, vmap = loop with per-element flags, a template
outside the image, the never-worse guarantee, other optimistix solvers, implicit gradients against
finite differences, and argument errors.

Kept fast: 64-px templates (3 pyramid levels) cut from a 160-px crop, a few starts, and as few
distinct (dtype, loss, solver) configurations as possible, since each one compiles once.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import skimage.data

import persp_jax.refine as refine_module
from persp_jax import refine_corners
from persp_jax.refine import default_solver
from persp_jax.sampling import sample

S, X0, Y0 = 64, 48, 48
IMAGE64 = skimage.data.camera()[100:260, 150:310].astype(np.float64) / 255.0
IMAGE = IMAGE64.astype(np.float32)
TEMPLATE = IMAGE[Y0:Y0 + S, X0:X0 + S]
TRUE = np.array([[X0, Y0], [X0 + S - 1, Y0], [X0 + S - 1, Y0 + S - 1], [X0, Y0 + S - 1]],
                np.float32)
# the same scene shifted so that `TEMPLATE` overhangs its top-left corner by 3 and 2 pixels
OVERHANG = np.float32([X0 + 3, Y0 + 2])
OVERHUNG = (skimage.data.camera()[150:310, 201:361].astype(np.float64) / 255.0).astype(np.float32)


def weighted_corners(template, image, corners, weights):
    """`sum(weights * corners)` of a one-level refinement: a scalar to differentiate."""
    return jnp.sum(weights * refine_corners(template, image, corners, levels=1).corners)


# a gradient through the refinement compiles for minutes: the float32 checks share this one
grad_weighted_corners = jax.jit(jax.grad(weighted_corners, argnums=(0, 1, 2)))


def starts(n, sigma, seed=0, dtype=np.float32):
    rng = np.random.default_rng(seed)
    return (TRUE + rng.normal(0.0, sigma, (n, 4, 2))).astype(dtype)


def corner_error(corners, true=TRUE):
    return float(np.mean(np.linalg.norm(np.asarray(corners) - true, axis=-1)))


@pytest.fixture(scope="module")
def float32_results():
    return [refine_corners(TEMPLATE, IMAGE, c) for c in starts(3, 3.0)]


def test_converges_float32(float32_results):
    for c0, r in zip(starts(3, 3.0), float32_results, strict=True):
        assert corner_error(c0) > 1.5
        assert corner_error(r.corners) < 1e-3
        assert bool(r.success)
        # every float the refinement returns is float32, with JAX's 64-bit mode on (as in these
        # tests): a float64 constant in the loss once made its loss, and its finest solve, float64
        for name in ("corners", "homography", "loss", "initial_loss", "coverage"):
            assert getattr(r, name).dtype == jnp.float32, name
        assert float(r.loss) <= float(r.initial_loss)
        # 3 levels, the finest one blurred after the warp
        assert r.num_steps.shape == (3,) and np.all(np.asarray(r.num_steps) >= 1)
        assert float(r.coverage) == pytest.approx(1.0)


def test_clean_far_starts_end_at_the_optimum():
    # a coarser level that fits a clean image well leaves the finest one a start whose residuals
    # are already under `atol`; the finest solve must still step from it, not keep it
    for c0 in starts(8, 6.0, seed=7):
        r = refine_corners(TEMPLATE, IMAGE, c0)
        assert bool(r.success) and int(r.num_steps[-1]) >= 2
        assert corner_error(r.corners) < 1e-3


def test_homography_maps_template_corners(float32_results):
    r = float32_results[0]
    src = np.array([[0, 0], [S - 1, 0], [S - 1, S - 1], [0, S - 1]], np.float64)
    h = np.asarray(r.homography, np.float64)
    mapped = (h @ np.c_[src, np.ones(4)].T).T
    np.testing.assert_allclose(mapped[:, :2] / mapped[:, 2:], np.asarray(r.corners), atol=1e-3)


def test_converges_float64():
    c0 = starts(1, 3.0, seed=1, dtype=np.float64)[0]
    r = refine_corners(IMAGE64[Y0:Y0 + S, X0:X0 + S], IMAGE64, c0)
    assert r.corners.dtype == jnp.float64
    assert bool(r.success)
    assert corner_error(r.corners) < 1e-4


def test_illumination_with_normalised_loss():
    lit = 1.3 * IMAGE + np.float32(0.1)
    c0 = starts(1, 3.0, seed=2)[0]
    ssd = refine_corners(TEMPLATE, lit, c0, loss="ssd")
    for loss in ("quadratic_zncc", "zncc"):  # the default, and the plain ZNCC
        normalised = refine_corners(TEMPLATE, lit, c0, loss=loss)
        assert bool(normalised.success)
        assert corner_error(normalised.corners) < 0.02
        assert corner_error(normalised.corners) < corner_error(ssd.corners)


def test_occlusion_with_robust_loss():
    occluded = TEMPLATE.copy()
    occluded[:29, :29] = 1.0  # a white patch over 20 % of the template
    c0 = starts(1, 3.0, seed=3)[0]
    ssd = refine_corners(occluded, IMAGE, c0, loss="ssd", robust=None, shading=False)
    # converged (< 1 px; this hard white patch ends near 0.5 px with Charbonnier's, 0.2 px with
    # the default bounded kernel), where plain least squares is pulled many pixels away
    assert corner_error(ssd.corners) > 5.0
    for robust in ("charbonnier", "auto"):
        result = refine_corners(occluded, IMAGE, c0, loss="ssd", robust=robust)
        assert bool(result.success)
        assert corner_error(result.corners) < 1.0


def test_flat_inputs_give_finite_losses_and_gradients_in_float32():
    # flat images (black, grey, of values near 1e-20), a template wholly masked out (or NaN,
    # which counts as masked), with the default loss in float32: the loss's variances sit at
    # their floor there, the solve's optimum is not determined, and the refinement fails. The
    # derivatives of the loss and corners w.r.t. every input stay finite: none passes through
    # the undetermined optimum, whose own derivatives overflow (they were NaN)
    ones = np.ones((S, S), np.float32)
    cases = [(TEMPLATE, np.zeros_like(IMAGE), ones), (TEMPLATE, np.full_like(IMAGE, 0.5), ones),
             (TEMPLATE, np.full_like(IMAGE, 1e-20), ones), (TEMPLATE, IMAGE, 0 * ones),
             (np.full_like(TEMPLATE, np.nan), IMAGE, ones)]
    start = jnp.asarray(starts(1, 1.0, seed=2)[0])
    weights = jnp.asarray(np.random.default_rng(3).normal(size=(4, 2)), jnp.float32)

    def loss_and_corners(template, image, corners, mask):
        result = refine_corners(template, image, corners, mask=mask)
        return result.loss + jnp.sum(weights * result.corners), result.success

    # (w.r.t. the template and the image too: through the finest level's shading fit, whose
    # share is nil here but whose derivatives are still formed)
    loss_and_gradient = jax.jit(jax.value_and_grad(loss_and_corners, argnums=(0, 1, 2),
                                                   has_aux=True))
    with jax.enable_x64(False):
        for template, image, mask in cases:
            (value, success), gradients = loss_and_gradient(template, image, start, mask)
            assert not bool(success)
            assert np.isfinite(float(value))
            for gradient in gradients:
                assert np.all(np.isfinite(np.asarray(gradient)))


def test_images_of_any_finite_scale_give_the_same_corners_in_float32():
    # the built-in losses do not change with a scale of both images; values up to float32's
    # largest (3.4e38) once overflowed the statistics' sums (loss NaN, success False)
    start = starts(1, 1.0, seed=4)[0]
    refine = jax.jit(lambda template, image, corners: refine_corners(template, image, corners))
    with jax.enable_x64(False):
        reference = refine(TEMPLATE, IMAGE, start)
        assert bool(reference.success) and corner_error(reference.corners) < 0.01
        for scale in (1e-38, 1e-30, 1e-25, 1e-20, 1e-10, 1e20, 1e37, 1e38,
                      np.finfo(np.float32).max):
            result = refine(TEMPLATE * np.float32(scale), IMAGE * np.float32(scale), start)
            fields = jax.tree.leaves(result)
            assert all(np.all(np.isfinite(np.asarray(f))) for f in fields), scale
            if scale < 1e-35:
                # most values below float32's smallest normal number (1.2e-38), flushed to 0:
                # a failure, which keeps the start, or the same corners
                if not bool(result.success):
                    np.testing.assert_array_equal(result.corners, start)
                    continue
            else:
                # (down to 1e-18 once: the normalised errors' derivatives underflowed, and the
                # solve did not converge)
                np.testing.assert_allclose(result.initial_loss, reference.initial_loss,
                                           rtol=1e-3)
                assert bool(result.success), scale
            np.testing.assert_allclose(result.corners, reference.corners, atol=5e-3)


def test_defaults_find_templates_under_a_flat_occluder():
    # the same white patch with the default loss: the ZNCC's statistics, which the patch shifts
    # and widens, are reweighted until the weights settle (a fixed two passes failed the first
    # of these starts)
    occluded = TEMPLATE.copy()
    occluded[:29, :29] = 1.0
    for seed in range(3, 9):
        result = refine_corners(occluded, IMAGE, starts(1, 3.0, seed=seed)[0])
        assert bool(result.success)
        assert corner_error(result.corners) < 0.25


# (`polish` chooses only among prefiltered solves)
@pytest.mark.parametrize("prefilter, polish", [(True, False), (True, True), (False, False)],
                         ids=["prefilter-blurred-after-warp", "prefilter-polish", "no-prefilter"])
def test_masked_template_pixels_never_reach_the_loss(prefilter, polish):
    # whatever a masked-out template pixel holds, no level sees it: every blur of the template
    # and of the warped image is a normalised convolution with the mask, so the result is the
    # same to the bit
    mask = np.ones((S, S), np.float32)
    mask[10:30, 24:44] = 0.0
    bright, noisy = TEMPLATE.copy(), TEMPLATE.copy()
    bright[10:30, 24:44] = 1.0
    noisy[10:30, 24:44] = np.random.default_rng(2).random((20, 20))
    c0 = starts(1, 2.0, seed=4)[0]
    kw = dict(mask=mask, polish=polish, prefilter=prefilter)
    a, b = refine_corners(bright, IMAGE, c0, **kw), refine_corners(noisy, IMAGE, c0, **kw)
    np.testing.assert_array_equal(np.asarray(a.corners), np.asarray(b.corners))
    assert bool(a.success)
    # and the unmasked 90 % are the image itself: found to the solver's tolerance
    assert corner_error(a.corners) < 1e-3


@pytest.mark.parametrize("fill", ["nan", "masked white"])
def test_an_occluder_that_is_masked_or_nan_leaves_no_bias(fill):
    # a 20 % patch that is NaN (masked out by itself) or white and masked: the rest of the
    # template is exact, and so is the result (before the blurs were normalised: 0.1-0.7 px)
    template, mask = TEMPLATE.copy(), np.ones((S, S), np.float32)
    template[34:63, 2:31] = np.nan if fill == "nan" else 1.0
    mask[34:63, 2:31] = 1.0 if fill == "nan" else 0.0
    for c0 in starts(2, 2.0, seed=6):
        r = refine_corners(template, IMAGE, c0, mask=mask)
        assert bool(r.success)
        assert corner_error(r.corners) < 1e-3
    # weights beyond [0, 1] are clipped to it: a 0/255 mask (as OpenCV writes them), or one of
    # 1e30 and -1 (squares that overflowed float32 before), reads as the 0/1 one
    for scaled in (mask * 255.0, np.where(mask > 0, 1e30, -1.0).astype(np.float32)):
        np.testing.assert_array_equal(refine_corners(template, IMAGE, c0, mask=scaled).corners,
                                      r.corners)


@pytest.mark.parametrize("polish", [True, False], ids=["polish", "blurred-after-warp"])
def test_perspective_template_is_found_without_bias(polish):
    # a template rectified from a perspective quad: a blur of the image before the warp would
    # leave ~0.05 px of bias here, since it does not commute with a warp that is not a
    # translation; the finest level is solved unfiltered (polish) or blurred after the warp
    from persp_jax import rectify

    quad = TRUE + np.array([[3.0, 2.0], [-2.0, 4.0], [4.0, -3.0], [-3.0, -2.0]], np.float32)
    template = rectify(IMAGE, quad, (S, S))
    start = quad + np.random.default_rng(5).normal(0.0, 2.0, (4, 2)).astype(np.float32)
    r = refine_corners(template, IMAGE, start, polish=polish)
    assert r.num_steps.shape == (3,)
    assert bool(r.success)
    assert corner_error(r.corners, quad) < 0.02


def test_noisy_images_without_polish():
    # the unfiltered finest solve is drawn towards half-pixel shifts, where bilinear
    # interpolation averages the noise (here ~0.4 px off); blurred after the warp it is not
    rng = np.random.default_rng(10)
    template = TEMPLATE + rng.normal(0.0, 0.03, TEMPLATE.shape).astype(np.float32)
    image = IMAGE + rng.normal(0.0, 0.03, IMAGE.shape).astype(np.float32)
    c0 = starts(1, 3.0)[0]
    blurred = refine_corners(template, image, c0)  # the default final solve
    unfiltered = refine_corners(template, image, c0, polish=True)
    assert bool(blurred.success)
    assert corner_error(blurred.corners) < 0.25
    assert corner_error(blurred.corners) < corner_error(unfiltered.corners)


@pytest.mark.parametrize("one_by_one, shared_image", [(True, False), (True, True), (False, True)],
                         ids=["one-by-one-batched-image", "one-by-one-shared-image",
                              "lockstep-shared-image"])
def test_vmap_equals_loop_with_per_element_flags(float32_results, one_by_one, shared_image,
                                                 monkeypatch):
    # the solves loop over the batch on the CPU, and step it in lockstep on other backends
    monkeypatch.setattr(refine_module, "_loops_over_batches", lambda: one_by_one)
    c0 = starts(3, 3.0)
    # the fourth lies outside the image, the fifth is the optimum itself
    c0 = np.concatenate([c0, TRUE[None] + 1000.0, TRUE[None]])
    # a batch size per strategy: JAX caches the batched program per size, not per strategy
    if not one_by_one:
        c0 = np.concatenate([c0, c0[:1]])
    n = len(c0)
    templates = np.broadcast_to(TEMPLATE, (n, S, S))
    if shared_image:
        batched = jax.vmap(refine_corners, in_axes=(0, None, 0))(templates, IMAGE, c0)
    else:
        batched = jax.vmap(refine_corners)(templates, np.broadcast_to(IMAGE, (n,) + IMAGE.shape),
                                           c0)
    assert batched.corners.shape == (n, 4, 2) and batched.num_steps.shape == (n, 3)
    np.testing.assert_array_equal(np.asarray(batched.success)[:4], [True, True, True, False])
    for k, r in enumerate(float32_results):
        np.testing.assert_allclose(np.asarray(batched.corners[k]), np.asarray(r.corners),
                                   atol=1e-3)
        np.testing.assert_array_equal(np.asarray(batched.num_steps[k]), np.asarray(r.num_steps))
    np.testing.assert_array_equal(np.asarray(batched.corners[3]), c0[3])
    assert bool(batched.success[4]) and corner_error(batched.corners[4]) < 1e-3


def test_corners_the_data_do_not_determine_are_a_failure():
    # a black image, a flat grey one, and templates of vertical stripes and of one vertical
    # edge in images of the same (moving a corner up or down changes nothing): the solves
    # converge, but not to corners the data determine. Each is a failure that keeps its start,
    # alone and under vmap; the photograph beside them is found. (A batch of 5, as the
    # one-by-one batched-image case above: one compiled program serves both.)
    x = np.arange(IMAGE.shape[1], dtype=np.float32)
    stripes = np.tile(0.5 + 0.4 * np.sin(x / 3.0), (IMAGE.shape[0], 1))
    edge = np.tile(np.where(x > X0 + 30.5, 0.8, 0.2).astype(np.float32), (IMAGE.shape[0], 1))
    cut = (slice(Y0, Y0 + S), slice(X0, X0 + S))
    templates = np.stack([TEMPLATE, TEMPLATE, stripes[cut], edge[cut], TEMPLATE])
    images = np.stack([np.zeros_like(IMAGE), np.full_like(IMAGE, 0.3), stripes, edge, IMAGE])
    c0 = starts(1, 1.0, seed=3)[0]
    batched = jax.vmap(refine_corners)(templates, images, np.broadcast_to(c0, (5, 4, 2)))
    np.testing.assert_array_equal(np.asarray(batched.success), [False] * 4 + [True])
    np.testing.assert_array_equal(np.asarray(batched.corners[:4]), np.broadcast_to(c0, (4, 4, 2)))
    assert corner_error(batched.corners[4]) < 0.05
    for leaf in jax.tree.leaves(batched):
        assert np.all(np.isfinite(np.asarray(leaf)))
    alone = refine_corners(stripes[cut], stripes, c0)
    assert not bool(alone.success)
    np.testing.assert_array_equal(np.asarray(alone.corners), c0)
    assert float(alone.loss) == float(alone.initial_loss)


def jpeg(image, quality):
    import cv2

    u8 = np.clip(np.round(np.asarray(image) * 255.0), 0, 255).astype(np.uint8)
    _, encoded = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(encoded, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0


def test_defaults_find_a_perspective_template_under_gain_and_jpeg():
    # a second photograph of the scene: exposure changed, both compressed; the template is the
    # quad's view rendered exactly (bilinear) before compression
    from persp_jax import rectify

    quad = TRUE + np.array([[4.0, -3.0], [-3.0, 2.0], [2.0, 4.0], [-4.0, -2.0]], np.float32)
    template = jpeg(rectify(IMAGE, quad, (S, S)), 90)
    image = jpeg(0.8 * IMAGE + 0.1, 75)
    start = quad + np.random.default_rng(6).normal(0.0, 3.0, (4, 2)).astype(np.float32)
    r = refine_corners(template, image, start)
    assert corner_error(start, quad) > 2.0
    assert bool(r.success)
    assert corner_error(r.corners, quad) < 0.1


def test_defaults_find_a_perspective_template_under_a_tone_curve():
    # a second exposure through another tone curve (a gamma of 0.6, then a gain): ZNCC absorbs
    # only the gain, and its optimum moves (here ~0.46 px); the default's quadratic intensity
    # map absorbs most of the curve
    from persp_jax import rectify

    quad = TRUE + np.array([[3.0, -2.0], [-4.0, 3.0], [2.0, 3.0], [-3.0, -4.0]], np.float32)
    template = rectify(IMAGE, quad, (S, S))
    image = np.float32(0.9) * IMAGE ** np.float32(0.6)
    start = quad + np.random.default_rng(2).normal(0.0, 3.0, (4, 2)).astype(np.float32)
    r = refine_corners(template, image, start)
    zncc = refine_corners(template, image, start, loss="zncc")
    assert corner_error(start, quad) > 2.0
    assert bool(r.success) and bool(zncc.success)
    assert corner_error(r.corners, quad) < 0.15
    assert corner_error(r.corners, quad) < 0.3 * corner_error(zncc.corners, quad)


def test_defaults_refine_templates_occluded_by_noise():
    # 128-px templates cut from astronaut(), 20 % of each replaced by a square of noise (an
    # occluder unlike the image), starts 2 px off per coordinate. Under plain least squares the
    # occluder pulls the optimum pixels off (here up to ~5 px from the truth) and leads the
    # coarse levels away; the default's bounded kernel at the finest level lets it stop pulling
    import skimage.color

    image = skimage.color.rgb2gray(skimage.data.astronaut()).astype(np.float32)
    rng = np.random.default_rng(0)
    size, side = 128, 57
    templates, trues, starts = [], [], []
    for _ in range(16):
        x0, y0 = rng.integers(40, 512 - size - 40, 2)
        template = image[y0:y0 + size, x0:x0 + size].copy()
        ox, oy = rng.integers(0, size - side, 2)
        template[oy:oy + side, ox:ox + side] = rng.random((side, side))
        true = np.float32([[x0, y0], [x0 + size - 1, y0], [x0 + size - 1, y0 + size - 1],
                           [x0, y0 + size - 1]])
        templates.append(template)
        trues.append(true)
        starts.append(true + rng.normal(0.0, 2.0, (4, 2)).astype(np.float32))

    def errors(**options):
        refined = jax.vmap(lambda t, i, c: refine_corners(t, i, c, **options).corners,
                           in_axes=(0, None, 0))(np.stack(templates), image, np.stack(starts))
        return np.array([corner_error(c, true) for c, true in zip(refined, trues, strict=True)])

    default, plain = errors(), errors(robust=None)
    assert np.mean(default < 1.0) >= 0.7  # 12 of 16 seen
    assert np.mean(default < 1.0) >= np.mean(plain < 1.0)
    assert np.median(default) < 0.45  # ~0.27 px seen, where plain least squares is ~0.65
    assert np.median(default) < 0.6 * np.median(plain)


def test_wide_basin_finds_far_starts():
    # 128-px perspective template of camera(); starts 24 px off per coordinate (σ): the coarsest
    # level alone takes some of them to wrong minima, the extra coarser level does not
    from persp_jax import rectify

    image = skimage.data.camera().astype(np.float32) / 255.0
    square = np.array([[0, 0], [127, 0], [127, 127], [0, 127]], np.float32)
    quad = square + np.float32([200, 150]) + np.float32([[6, -5], [-4, 7], [5, 3], [-7, -6]])
    template = np.asarray(rectify(image, quad, (128, 128)))
    starts = (quad + np.random.default_rng(0).normal(0, 24, (16, 4, 2))).astype(np.float32)
    # batched as in the test above (the same shapes): one compiled program serves both
    templates = np.broadcast_to(template, (len(starts),) + template.shape)

    def found(**options):
        corners = jax.vmap(lambda t, i, c: refine_corners(t, i, c, **options).corners,
                           in_axes=(0, None, 0))(templates, image, starts)
        return np.array([corner_error(c, quad) < 0.01 for c in corners])

    wide, narrow = found(), found(wide_basin=False)
    assert wide.sum() >= 14 and wide.sum() > narrow.sum()  # 15 and 14 of 16 seen
    assert np.all(wide[narrow])


def coffee_views():
    """A 128-px template of coffee() and a second view of it (rotated 3°, shifted, brightness
    x0.75 + 15) on which a plain SSD refinement from the template's own position fails (its
    finest solve runs out of steps, at a lower loss than the start's); and that start."""
    import cv2
    import skimage.color

    first = skimage.color.rgb2gray(skimage.data.coffee()).astype(np.float32) * 255.0
    h, w = first.shape
    motion = cv2.getRotationMatrix2D((w / 2, h / 2), 3.0, 1.0)
    motion[:, 2] += (-3.41, 16.74)
    second = cv2.warpAffine(first, motion, (w, h), borderMode=cv2.BORDER_REFLECT) * 0.75 + 15.0
    s, x0, y0 = 128, 182, 91
    start = np.array([[x0, y0], [x0 + s - 1, y0], [x0 + s - 1, y0 + s - 1], [x0, y0 + s - 1]],
                     np.float32)
    return first[y0:y0 + s, x0:x0 + s], first, np.clip(second, 0.0, 255.0), start


def test_failed_refinement_keeps_its_start_alone_and_under_vmap():
    template, first, second, start = coffee_views()
    failed = refine_corners(template, second, start, loss="ssd")
    assert not bool(failed.success)
    assert not bool(failed.level_success[-1])
    np.testing.assert_array_equal(np.asarray(failed.corners), start)
    assert float(failed.loss) == float(failed.initial_loss)
    # batched with a refinement that succeeds (the same view, a start 2 px off)
    images = np.stack([second, first])
    starts = np.stack([start, start + np.float32(2.0)])
    batched = jax.vmap(lambda i, c: refine_corners(template, i, c, loss="ssd"))(images, starts)
    np.testing.assert_array_equal(np.asarray(batched.success), [False, True])
    np.testing.assert_array_equal(np.asarray(batched.corners[0]), start)
    assert corner_error(batched.corners[1], start) < 0.02


@pytest.mark.parametrize("where", ["image corner", "image edge", "under the template",
                                   "template", "image Inf"])
def test_non_finite_pixels_leave_the_loss(where):
    # a NaN or Inf pixel takes out only the samples that weigh it: the refinement still finds
    # the template, and gradients w.r.t. the corners and the image stay finite
    template, image = TEMPLATE.copy(), IMAGE.copy()
    true, c0 = TRUE.copy(), starts(1, 2.0, seed=11)[0]
    if where in ("image corner", "image edge"):
        # another view of the scene, of the same size, that the template overhangs at its
        # top-left corner by 3 and 2 pixels
        image = OVERHUNG.copy()
        true, c0 = true - OVERHANG, c0 - OVERHANG
        image[(0, 0) if where == "image corner" else (0, 20)] = np.nan
    elif where == "under the template":
        image[Y0 + 20, X0 + 30] = np.nan
    elif where == "template":
        template[5, 40] = np.nan
    else:
        image[Y0 + 20, X0 + 30] = np.inf
    r = refine_corners(template, image, c0)
    assert bool(r.success)
    assert corner_error(r.corners, true) < 0.05
    for leaf in jax.tree.leaves(r):
        assert np.all(np.isfinite(np.asarray(leaf)))

    if where != "under the template":
        return  # (a gradient through the refinement compiles for minutes: one case)

    # the implicit adjoint differentiates the finest level's optimum: one level, a near start
    near = true + np.float32(0.3)
    grads = grad_weighted_corners(template, image, near, np.ones((4, 2), np.float32))
    for grad in grads:
        assert np.all(np.isfinite(np.asarray(grad)))
    assert float(jnp.abs(grads[1]).sum()) > 0


def test_implicit_gradients_under_vmap_equal_a_loop():
    # reverse mode through solves that run one by one under vmap (float32, default tolerances),
    # w.r.t. the template, the image shared by the batch, and the corners
    problems = [subpixel_template(60.3, 50.2, s=S), subpixel_template(70.6, 40.1, s=S)]
    templates = jnp.stack([t for t, _ in problems]).astype(jnp.float32)
    rng = np.random.default_rng(9)
    c0 = jnp.asarray(np.stack([true + rng.normal(0, 0.3, (4, 2)) for _, true in problems]),
                     jnp.float32)
    weights = jnp.asarray(rng.normal(size=(4, 2)), jnp.float32)

    batched = jax.vmap(grad_weighted_corners, in_axes=(0, None, 0, None))(templates, IMAGE, c0,
                                                                            weights)
    for k in range(len(problems)):
        one = grad_weighted_corners(templates[k], IMAGE, c0[k], weights)
        for b, o in zip(batched[:2], one[:2], strict=True):
            assert np.abs(np.asarray(o)).max() > 0
            np.testing.assert_allclose(np.asarray(b[k]), np.asarray(o), rtol=1e-4,
                                       atol=1e-4 * np.abs(np.asarray(o)).max())
        np.testing.assert_array_equal(np.asarray(batched[2][k]), np.asarray(one[2]))


def turns(quad):
    """The cross products of a quad's consecutive edges, `(4,)`: one sign for a convex quad."""
    quad = np.asarray(quad, np.float64)
    edges = np.roll(quad, -1, axis=0) - quad
    following = np.roll(edges, -1, axis=0)
    return edges[:, 0] * following[:, 1] - edges[:, 1] * following[:, 0]


def test_a_success_is_a_convex_quad_with_the_start_orientation():
    # SSD on a negative of the template: from some starts the solve converges, its loss below
    # the start's, at a quad that folds part of the template behind the camera (not convex).
    # That is no view of the template: it must be reported as a failure, the start kept.
    negative = (0.9 - 0.6 * IMAGE).astype(np.float32)
    for c0 in starts(8, 3.0, seed=6):  # half of them fold
        r = refine_corners(TEMPLATE, negative, c0, loss="ssd")
        if bool(r.success):
            orientation = np.sign(turns(c0).sum())
            assert np.all(turns(r.corners) * orientation > 0), np.asarray(r.corners)
        else:
            np.testing.assert_array_equal(np.asarray(r.corners), c0)


def test_template_outside_image():
    c0 = TRUE + np.float32(1000.0)
    r = refine_corners(TEMPLATE, IMAGE, c0)
    for leaf in jax.tree.leaves(r):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert not bool(r.success)
    np.testing.assert_array_equal(np.asarray(r.corners), c0)
    assert float(r.coverage) == 0.0


def test_never_worse_than_the_start():
    # a gradient descent with an absurd learning rate throws the corners far away
    wild = optx.GradientDescent(learning_rate=1e4, rtol=1e-5, atol=1e-5)
    c0 = starts(1, 3.0, seed=4)[0]
    r = refine_corners(TEMPLATE, IMAGE, c0, solver=wild, levels=1, max_steps=5)
    assert not bool(r.success)
    np.testing.assert_array_equal(np.asarray(r.corners), c0)
    assert float(r.loss) == float(r.initial_loss)
    assert np.all(np.isfinite(np.asarray(r.homography)))


def test_other_least_squares_solver():
    c0 = starts(1, 1.0, seed=5)[0]
    solver = optx.GaussNewton(rtol=1e-5, atol=1e-3)
    r = refine_corners(TEMPLATE, IMAGE, c0, solver=solver, levels=1)
    assert bool(r.success)
    assert corner_error(r.corners) < 0.02


def test_options_that_change_nothing_share_one_compiled_program():
    # `polish` without `prefilter`, and `wide_basin` and `shading` with one level (no coarser
    # level to add, or to fit the shading at)
    compiles = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(kwargs)

    # the memory-map guard clears the caches when this process holds many compiled programs:
    # were it to fire inside the first call, the second would compile again
    jax.clear_caches()
    c0 = starts(1, 2.0, seed=4)[0]
    first = refine_corners(TEMPLATE, IMAGE, c0, levels=1, prefilter=False, polish=False,
                           wide_basin=True, shading=True)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        second = refine_corners(TEMPLATE, IMAGE, c0, levels=1, prefilter=False, polish=True,
                                wide_basin=False, shading=False)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == []
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert bool(first.success) and corner_error(first.corners) < 1e-3


def test_default_solver_is_cached_per_dtype_and_tolerances():
    # the same object for the same arguments: the compiled refinement is keyed on it
    assert default_solver(jnp.float32) is default_solver(jnp.float32)
    assert default_solver(jnp.float32, 1e-4) is not default_solver(jnp.float32)
    f32, f64 = default_solver(jnp.float32), default_solver(jnp.float64)
    assert (f32.rtol, f32.atol, f64.rtol, f64.atol) == (1e-5, 1e-3, 1e-8, 1e-6)
    assert f32.norm is optx.rms_norm


def subpixel_template(x0, y0, s=32):
    """A template sampled from `IMAGE64` at a sub-pixel offset, so that the optimum is not on the
    integer grid where the bilinear interpolant has kinks; and its true corners."""
    ys, xs = np.mgrid[0:s, 0:s].astype(np.float64)
    template, _ = sample(jnp.asarray(IMAGE64), jnp.asarray(xs + x0), jnp.asarray(ys + y0))
    true = np.array([[x0, y0], [x0 + s - 1, y0], [x0 + s - 1, y0 + s - 1], [x0, y0 + s - 1]])
    return template, true


def test_implicit_gradients_match_finite_differences():
    # float64 and tight tolerances so that the solve is converged far below the
    # finite-difference step
    image = jnp.asarray(IMAGE64)
    template, true = subpixel_template(60.3, 50.2)
    c0 = jnp.asarray(true + np.random.default_rng(6).normal(0, 0.3, (4, 2)))
    weights = jnp.asarray(np.random.default_rng(7).normal(size=(4, 2)))

    def f(template, image, corners):
        r = refine_corners(template, image, corners, levels=1, rtol=1e-12, atol=1e-12,
                           max_steps=100)
        return jnp.sum(weights * r.corners)

    r = refine_corners(template, image, c0, levels=1, rtol=1e-12, atol=1e-12, max_steps=100)
    assert bool(r.success) and corner_error(r.corners, true) < 1e-6
    grads = jax.grad(f, argnums=(0, 1, 2))(template, image, c0)
    rng = np.random.default_rng(8)
    eps = 1e-5
    for k, (arg, grad) in enumerate(zip((template, image), grads[:2], strict=True)):
        direction = jnp.asarray(rng.normal(size=arg.shape))
        args = [template, image, c0]
        args[k] = arg + eps * direction
        plus = f(*args)
        args[k] = arg - eps * direction
        minus = f(*args)
        fd = (plus - minus) / (2 * eps)
        assert np.isfinite(np.asarray(grad)).all()
        assert float(jnp.sum(grad * direction)) == pytest.approx(float(fd), rel=1e-4, abs=1e-7)
    # locally, the optimum does not depend on where the solve started
    np.testing.assert_allclose(np.asarray(grads[2]), 0.0, atol=1e-12)

    # the same derivatives through another solver's optimum, whose state holds no normal matrix
    # (the adjoint forms it to tell that the data determine the optimum; it once raised there)
    solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)

    def through_solver(template, image, corners):
        r = refine_corners(template, image, corners, levels=1, solver=solver, max_steps=100)
        return jnp.sum(weights * r.corners)

    for grad, other in zip(grads, jax.grad(through_solver, argnums=(0, 1, 2))(template, image, c0),
                           strict=True):
        np.testing.assert_allclose(np.asarray(other), np.asarray(grad), rtol=1e-8,
                                   atol=1e-10 * float(jnp.abs(grad).max()) + 1e-12)


def test_bad_inputs():
    c0 = TRUE
    with pytest.raises(ValueError, match="channels"):
        refine_corners(np.zeros((S, S, 3), np.float32), IMAGE, c0)
    with pytest.raises(ValueError, match="channels"):
        refine_corners(np.zeros((S, S, 3), np.float32), np.zeros((99, 99, 2), np.float32), c0)
    with pytest.raises(ValueError, match="too small for 5 pyramid levels"):
        refine_corners(TEMPLATE, IMAGE, c0, levels=5)
    with pytest.raises(ValueError, match="too small"):
        refine_corners(TEMPLATE[:6, :6], IMAGE, c0)
    with pytest.raises(ValueError, match="corners"):
        refine_corners(TEMPLATE, IMAGE, c0[:3])
    with pytest.raises(ValueError, match="corners"):
        refine_corners(TEMPLATE, IMAGE, np.stack([c0, c0]))
    with pytest.raises(ValueError, match="mask"):
        refine_corners(TEMPLATE, IMAGE, c0, mask=np.ones((S, S + 1)))
    with pytest.raises(ValueError, match="loss"):
        refine_corners(TEMPLATE, IMAGE, c0, loss="l2")
    with pytest.raises(ValueError, match="rtol"):
        refine_corners(TEMPLATE, IMAGE, c0, solver=optx.GaussNewton(1e-5, 1e-5), rtol=1e-3)
