"""Benchmark: photometric corner refinement against OpenCV's findTransformECC and kornia's
ImageRegistrator, following DESIGN.md §6 (Baker–Matthews protocol) on skimage.data photographs.

A template is cut from a photograph at a known rectangle (its true corners); the initial corners
are the true ones plus Gaussian noise of σ px per coordinate; a trial converges when the mean
corner error ends under 1 px. Per template size, variant and σ: convergence frequency, median
final corner error (over all trials), median time per refinement, for persp_jax.refine_corners
(default pyramid, Levenberg–Marquardt) and cv2.findTransformECC(MOTION_HOMOGRAPHY) on the very same
trials, in the same process. ECC gets the same pyramid-free start (the homography of the initial
corners), OpenCV's default criteria (50 iterations, eps 1e-3) and gaussFiltSize=5 (its Gaussian
pre-blur). Variants: clean; noise (σ_n = 0.03 added to template and image independently);
illumination (image · 1.3 + 0.1; persp_jax uses loss="zncc", ECC is invariant by construction);
occlusion (a random square of 20 % of the template replaced by noise; persp_jax uses
robust="charbonnier"); noise again with polish=True.

The protocol on perspective templates (`--protocol`, on camera, astronaut, coffee and chelsea in
grey): the truth is a random quad (a square with every corner moved by up to 8 % of its side),
the template is rendered from it exactly (float64 bilinear); kinds: clean; noise (0.02 on
template and image independently); intcut (the template cut at an integer position, noise 0.02
on both); photo (image x0.8 + 0.1, Gaussian blur 0.7 px, noise 0.01, JPEG q75; template JPEG
q90); gamma (image^0.6); occlusion (20 % of the template replaced by noise); shading (the
image's gain rising from 0.6 to 1.4 across it, a light to one side: about 0.2 across a template;
noise 0.01 on both). Per cell: ours with
default options against ECC on the same trials, conv % / median error of the converged trials /
median ms, then rows for non-default options. Also: first-call compile time per
configuration, the per-item time of a jitted, vmapped batch of 64 (against ECC one by one on the
same 64), and kornia's ImageRegistrator (Adam on L1 over 5 levels) on a few trials: it always
starts from the identity, so it is given the image rectified by the initial corners and the
residual homography is composed back.

Run: python bench/refine.py [--trials 100] [--kornia-trials 3] [--protocol] [--quick]
(`--quick`: 20 trials, 128 px, σ = 2, 8, 16, the perspective protocol only;
`--protocol-options NAME ...`: only those rows of non-default options; `--basin-cost`:
only the time `wide_basin` adds near the optimum, with and without it on the same trials)
"""

from __future__ import annotations

import argparse
import functools
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import skimage.color
import skimage.data

import persp_jax as pj

SIGMAS = (1, 2, 4, 8, 12, 16)
VARIANTS = ("clean", "noise", "illumination", "occlusion", "noise-polish")
OPTIONS = {"clean": {}, "noise": {}, "noise-polish": {"polish": True}, "illumination": {},
           "occlusion": {"robust": "charbonnier"}}
MARGIN = 40
# The protocol on perspective templates (`bench_protocol`): data kinds, and the non-default
# options printed beside the defaults for each (the loss before 2026-12-24, then the defaults
# before 2026-12-17).
PROTOCOL = ("clean", "noise", "intcut", "photo", "gamma", "occlusion", "shading")
PROTOCOL_SIGMAS = (1, 2, 4, 8, 16)
PROTOCOL_OPTIONS = {
    "zncc": {"loss": "zncc"},
    "ssd+polish": {"loss": "ssd", "polish": True, "levels": 3},
    "polish": {"polish": True},
    "charbonnier 0.5": {"robust": "charbonnier", "robust_scale": 0.5},
    "robust=None": {"robust": None},
    "wide_basin=False": {"wide_basin": False},
    "shading=False": {"shading": False},
}


def photographs() -> list[np.ndarray]:
    camera = skimage.data.camera().astype(np.float32) / 255.0
    astronaut = skimage.color.rgb2gray(skimage.data.astronaut()).astype(np.float32)
    return [camera, astronaut]


def rectangle_corners(x0: int, y0: int, s: int) -> np.ndarray:
    return np.array([[x0, y0], [x0 + s - 1, y0], [x0 + s - 1, y0 + s - 1], [x0, y0 + s - 1]],
                    np.float32)


class Trial:
    """One template, image, true and initial corners (float32)."""

    def __init__(self, rng, images, size, sigma, variant):
        image = images[rng.integers(len(images))]
        h, w = image.shape
        x0 = int(rng.integers(MARGIN, w - size - MARGIN))
        y0 = int(rng.integers(MARGIN, h - size - MARGIN))
        template = image[y0:y0 + size, x0:x0 + size].copy()
        if variant.startswith("noise"):
            template = template + rng.normal(0, 0.03, template.shape).astype(np.float32)
            image = image + rng.normal(0, 0.03, image.shape).astype(np.float32)
        elif variant == "illumination":
            image = 1.3 * image + np.float32(0.1)
        elif variant == "occlusion":
            side = int(round(np.sqrt(0.2) * size))
            ox, oy = rng.integers(0, size - side, 2)
            template[oy:oy + side, ox:ox + side] = rng.random((side, side)).astype(np.float32)
        self.template, self.image = template, image
        self.true = rectangle_corners(x0, y0, size)
        self.start = (self.true + rng.normal(0, sigma, (4, 2))).astype(np.float32)


def error(corners, true) -> float:
    return float(np.mean(np.linalg.norm(np.asarray(corners, np.float64) - true, axis=-1)))


def run_ours(trial, options):
    t = time.perf_counter()
    r = pj.refine_corners(trial.template, trial.image, trial.start, **options)
    corners = np.asarray(r.corners)  # blocks
    return corners, time.perf_counter() - t


def run_ecc(trial):
    s = trial.template.shape[0]
    src = rectangle_corners(0, 0, s)
    warp = cv2.getPerspectiveTransform(src, trial.start).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-3)
    t = time.perf_counter()
    try:
        _, warp = cv2.findTransformECC(trial.template, trial.image, warp, cv2.MOTION_HOMOGRAPHY,
                                       criteria, None, 5)
        corners = cv2.perspectiveTransform(src[None], warp)[0]
    except cv2.error:  # "the algorithm stopped before its convergence"
        corners = trial.start
    return corners, time.perf_counter() - t


def summary(errors, times) -> tuple[float, float, float]:
    errors = np.asarray(errors)
    return 100.0 * np.mean(errors < 1.0), float(np.median(errors)), 1e3 * float(np.median(times))


def bench_accuracy(args, images, rng):
    print(f"\n## Convergence (trials={args.trials} per cell; conv = mean corner error < 1 px)")
    print("| size | variant | σ | ours conv % | ECC conv % | ours med err px | ECC med err px"
          " | ours ms | ECC ms | time ratio ours/ECC |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        for variant in args.variants:
            options = OPTIONS[variant]
            warm = Trial(rng, images, size, 1.0, variant)
            t = time.perf_counter()
            run_ours(warm, options)
            print(f"<!-- first call (trace + compile), size {size}, {variant}: "
                  f"{time.perf_counter() - t:.1f} s -->", flush=True)
            sigmas = SIGMAS if variant == "clean" else args.variant_sigmas
            for sigma in sigmas:
                ours_e, ours_t, ecc_e, ecc_t = [], [], [], []
                for _ in range(args.trials):
                    trial = Trial(rng, images, size, sigma, variant)
                    c, dt = run_ours(trial, options)
                    ours_e.append(error(c, trial.true))
                    ours_t.append(dt)
                    c, dt = run_ecc(trial)
                    ecc_e.append(error(c, trial.true))
                    ecc_t.append(dt)
                oc, oe, ot = summary(ours_e, ours_t)
                ec, ee, et = summary(ecc_e, ecc_t)
                print(f"| {size} | {variant} | {sigma} | {oc:.0f} | {ec:.0f} | {oe:.4f} | {ee:.4f}"
                      f" | {ot:.1f} | {et:.1f} | {ot / et:.2f} |", flush=True)


def gray(a) -> np.ndarray:
    return (skimage.color.rgb2gray(a) if a.ndim == 3 else a / 255.0).astype(np.float32)


def protocol_photographs() -> list[np.ndarray]:
    return [gray(getattr(skimage.data, name)())
            for name in ("camera", "astronaut", "coffee", "chelsea")]


def bilinear(image, x, y) -> np.ndarray:
    """float64 bilinear samples of `image` at `(x, y)` (border clamped)."""
    image = image.astype(np.float64)
    h, w = image.shape
    x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), w - 2)
    y0 = np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = x - x0, y - y0
    return ((1 - fy) * ((1 - fx) * image[y0, x0] + fx * image[y0, x0 + 1])
            + fy * ((1 - fx) * image[y0 + 1, x0] + fx * image[y0 + 1, x0 + 1]))


def render(image, quad, size) -> np.ndarray:
    """The template whose corners land on `quad`: `image` sampled through its homography."""
    src = rectangle_corners(0, 0, size).astype(np.float64)
    h = cv2.getPerspectiveTransform(src.astype(np.float32), quad.astype(np.float32))
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    p = h.astype(np.float64) @ np.stack([xs.ravel(), ys.ravel(), np.ones(size * size)])
    return bilinear(image, p[0] / p[2], p[1] / p[2]).reshape(size, size).astype(np.float32)


def jpeg(image, quality) -> np.ndarray:
    u8 = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
    _, encoded = cv2.imencode(".jpg", u8, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(encoded, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0


class ProtocolTrial:
    """One trial of the perspective protocol (float32 images; true corners float64)."""

    def __init__(self, rng, images, size, sigma, kind):
        image = images[rng.integers(len(images))]
        h, w = image.shape
        x0 = rng.uniform(MARGIN, w - size - MARGIN)
        y0 = rng.uniform(MARGIN, h - size - MARGIN)
        if kind == "intcut":
            x0, y0 = int(x0), int(y0)
            true = rectangle_corners(x0, y0, size).astype(np.float64)
            template = image[y0:y0 + size, x0:x0 + size].copy()
        else:
            true = (rectangle_corners(0, 0, size).astype(np.float64) + (x0, y0)
                    + rng.uniform(-0.08, 0.08, (4, 2)) * size)
            template = render(image, true, size)
        noise = {"noise": 0.02, "intcut": 0.02}.get(kind)
        if noise:
            template = template + rng.normal(0, noise, template.shape).astype(np.float32)
            image = image + rng.normal(0, noise, image.shape).astype(np.float32)
        elif kind == "photo":
            image = cv2.GaussianBlur(0.8 * image + np.float32(0.1), (0, 0), 0.7)
            image = jpeg(image + rng.normal(0, 0.01, image.shape).astype(np.float32), 75)
            template = jpeg(template, 90)
        elif kind == "gamma":
            image = image ** np.float32(0.6)
        elif kind == "occlusion":
            side = int(round(np.sqrt(0.2) * size))
            ox, oy = rng.integers(0, size - side, 2)
            template[oy:oy + side, ox:ox + side] = rng.random((side, side)).astype(np.float32)
        elif kind == "shading":
            # a light to one side: the gain grows by 0.5 across the image's width and 0.3
            # down its height (about 0.2 across a 128-px template), and a little noise
            xs = np.linspace(0.0, 1.0, w, dtype=np.float32)[None, :]
            ys = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
            image = image * (0.6 + 0.5 * xs + 0.3 * ys)
            template = template + rng.normal(0, 0.01, template.shape).astype(np.float32)
            image = image + rng.normal(0, 0.01, image.shape).astype(np.float32)
        self.template, self.image = template.astype(np.float32), image.astype(np.float32)
        self.true = true
        self.start = (true + rng.normal(0, sigma, (4, 2))).astype(np.float32)


def converged_summary(errors, times) -> str:
    """conv % / median error of the converged trials / median ms."""
    errors = np.asarray(errors)
    conv = errors < 1.0
    median = float(np.median(errors[conv])) if conv.any() else float("nan")
    return f"{100 * conv.mean():.0f} % / {median:.3f} / {1e3 * np.median(times):.1f}"


def bench_protocol(args, rng):
    images = protocol_photographs()
    size = 128
    names = ["defaults", *args.protocol_options]
    configs = [{}, *(PROTOCOL_OPTIONS[name] for name in args.protocol_options)]
    # compiled before timing: one program per image shape and configuration
    for image in images:
        warm = ProtocolTrial(rng, [image], size, 1.0, "clean")
        for options in configs:
            run_ours(warm, options)
    print(f"\n## Perspective protocol ({size} px, trials={args.trials} per cell; each entry: "
          "conv % (mean corner error < 1 px) / median error of the converged trials, px / "
          "median ms per solve)")
    print("| data | σ | ECC | ours (defaults) | err ours/ECC | time ours/ECC | "
          + " | ".join(names[1:]) + " |")
    print("|---|---|---|---|---|---|" + "---|" * (len(names) - 1))
    for kind in args.protocol_kinds:
        for sigma in args.protocol_sigmas:
            trials = [ProtocolTrial(rng, images, size, sigma, kind) for _ in range(args.trials)]
            # interleaved per trial: ECC, then every configuration of ours
            errors = [[] for _ in range(len(configs) + 1)]
            times = [[] for _ in range(len(configs) + 1)]
            for trial in trials:
                runs = [run_ecc(trial)] + [run_ours(trial, options) for options in configs]
                for k, (c, dt) in enumerate(runs):
                    errors[k].append(error(c, trial.true))
                    times[k].append(dt)
            cells = [converged_summary(e, t) for e, t in zip(errors, times, strict=True)]
            conv = [np.asarray(e) < 1.0 for e in errors]
            med = [np.median(np.asarray(e)[c]) if c.any() else np.nan
                   for e, c in zip(errors, conv, strict=True)]
            print(f"| {kind} | {sigma:g} | {cells[0]} | {cells[1]} | {med[1] / med[0]:.2f} | "
                  f"{np.median(times[1]) / np.median(times[0]):.2f} | "
                  + " | ".join(cells[2:]) + " |", flush=True)


def bench_batch(images, rng, size=128, sigma=4.0, n=64):
    trials = [Trial(rng, images[:1], size, sigma, "clean") for _ in range(n)]
    templates = jnp.asarray(np.stack([t.template for t in trials]))
    starts = jnp.asarray(np.stack([t.start for t in trials]))
    batched = jax.jit(jax.vmap(pj.refine_corners, in_axes=(0, None, 0)))
    image = jnp.asarray(images[0])
    t = time.perf_counter()
    jax.block_until_ready(batched(templates, image, starts))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(3):
        t = time.perf_counter()
        out = jax.block_until_ready(batched(templates, image, starts))
        times.append(time.perf_counter() - t)
    per_item = 1e3 * min(times) / n
    ecc = [run_ecc(trial) for trial in trials]
    ecc_ms = 1e3 * float(np.median([dt for _, dt in ecc]))
    ours_err = [error(c, trial.true) for c, trial in zip(np.asarray(out.corners), trials,
                                                       strict=True)]
    ecc_err = [error(c, trial.true) for (c, _), trial in zip(ecc, trials, strict=True)]
    print(f"\n## vmapped batch of {n} ({size} px, σ = {sigma:g}, clean)")
    print(f"compile {compile_s:.1f} s; ours {per_item:.2f} ms/item (best of 3), "
          f"ECC one by one {ecc_ms:.2f} ms/item (median): ratio {per_item / ecc_ms:.2f}; "
          f"conv ours {100 * np.mean(np.asarray(ours_err) < 1):.0f} %, "
          f"ECC {100 * np.mean(np.asarray(ecc_err) < 1):.0f} %; "
          f"success flags {int(np.sum(np.asarray(out.success)))}/{n}")


def bench_kornia(images, rng, trials, size=256, sigma=4.0):
    import kornia.geometry as kg
    import torch

    torch.set_num_threads(2)
    print(f"\n## kornia ImageRegistrator ({size} px, σ = {sigma:g}, clean, {trials} trials)")
    print("| trial | kornia err px | kornia s | ours err px | ours ms (median of 3) | ECC err px "
          "| ECC ms |")
    print("|---|---|---|---|---|---|---|")
    ratios = []
    run_ours(Trial(rng, images, size, sigma, "clean"), {})  # compiled before timing
    for k in range(trials):
        trial = Trial(rng, images, size, sigma, "clean")
        src = rectangle_corners(0, 0, size)
        h0 = cv2.getPerspectiveTransform(src, trial.start).astype(np.float64)
        rectified = cv2.warpPerspective(trial.image, h0, (size, size),
                                        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        # ours as the median of 3 calls: single calls of the same trial varied 26-38 ms
        runs = [run_ours(trial, {}) for _ in range(3)]
        ours, ours_t = runs[0][0], float(np.median([dt for _, dt in runs]))
        ecc, ecc_t = run_ecc(trial)
        to_torch = functools.partial(lambda a: torch.from_numpy(a)[None, None])
        registrator = kg.ImageRegistrator("homography")
        t = time.perf_counter()
        # the model maps destination (template) to source (rectified image), normalised coords
        model = registrator.register(to_torch(rectified), to_torch(trial.template))
        kornia_s = time.perf_counter() - t
        norm = np.array([[2 / (size - 1), 0, -1], [0, 2 / (size - 1), -1], [0, 0, 1]])
        residual = np.linalg.inv(norm) @ model.detach().numpy()[0].astype(np.float64) @ norm
        h = h0 @ residual
        corners = cv2.perspectiveTransform(src[None].astype(np.float64), h)[0]
        ratios.append(kornia_s / ours_t)
        print(f"| {k} | {error(corners, trial.true):.3f} | {kornia_s:.2f} | "
              f"{error(ours, trial.true):.4f} | {1e3 * ours_t:.1f} | {error(ecc, trial.true):.4f}"
              f" | {1e3 * ecc_t:.1f} |", flush=True)
    print(f"kornia / ours time ratio (median): {np.median(ratios):.0f}x")


def bench_basin_cost(rng, kinds=("clean", "noise", "photo"), sigmas=(2.0, 4.0), trials=20,
                     repeats=3):
    """The time `wide_basin` adds near the optimum: per kind and σ, the median time per solve
    with `wide_basin=False` and with the default, alternating on the same trials (both compiled
    first for every photograph's shape)."""
    images = protocol_photographs()
    configs = [{"wide_basin": False}, {}]
    for image in images:
        warm = ProtocolTrial(rng, [image], 128, 1.0, "clean")
        for options in configs:
            run_ours(warm, options)
    print("\n## The cost of `wide_basin` near the optimum (128 px; median ms per solve, "
          f"{trials} trials x {repeats} repeats)")
    print("| data | σ | wide_basin=False | default | ratio |")
    print("|---|---|---|---|---|")
    for kind in kinds:
        for sigma in sigmas:
            cases = [ProtocolTrial(rng, images, 128, sigma, kind) for _ in range(trials)]
            times = [[], []]
            for trial in cases:
                for _ in range(repeats):
                    for k, options in enumerate(configs):
                        times[k].append(run_ours(trial, options)[1])
            off, on = (1e3 * float(np.median(t)) for t in times)
            print(f"| {kind} | {sigma:g} | {off:.2f} | {on:.2f} | {on / off:.3f} |", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--variant-sigmas", type=float, nargs="+", default=[2.0, 8.0])
    parser.add_argument("--kornia-trials", type=int, default=3)
    parser.add_argument("--skip-batch", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--protocol", action="store_true",
                        help="also run the perspective protocol (128 px)")
    parser.add_argument("--protocol-kinds", nargs="+", default=list(PROTOCOL), choices=PROTOCOL)
    parser.add_argument("--protocol-sigmas", type=float, nargs="+",
                        default=list(PROTOCOL_SIGMAS))
    parser.add_argument("--protocol-options", nargs="*", default=list(PROTOCOL_OPTIONS),
                        choices=PROTOCOL_OPTIONS, metavar="NAME",
                        help="the protocol's rows of non-default options (default: all of "
                        f"{', '.join(PROTOCOL_OPTIONS)})")
    parser.add_argument("--quick", action="store_true",
                        help="the perspective protocol only, 20 trials, σ = 2, 8, 16")
    parser.add_argument("--basin-cost", action="store_true",
                        help="only the time wide_basin adds at σ = 2, 4")
    args = parser.parse_args()
    if args.quick:
        args.trials, args.protocol_sigmas = 20, [2.0, 8.0, 16.0]
    rng = np.random.default_rng(args.seed)
    images = photographs()
    print(f"# bench/refine.py — jax {jax.__version__} ({jax.default_backend()}), "
          f"OpenCV {cv2.__version__}, float32")
    if args.basin_cost:
        bench_basin_cost(rng)
        return
    if args.protocol or args.quick:
        bench_protocol(args, rng)
    if args.quick:
        return
    bench_accuracy(args, images, rng)
    if not args.skip_batch:
        bench_batch(images, rng)
    if args.kornia_trials:
        bench_kornia(images, rng, args.kornia_trials)


if __name__ == "__main__":
    main()
