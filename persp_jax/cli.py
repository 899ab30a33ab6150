"""The `persp-jax` command line: rectify a photographed quad, align a template, run the demo.

```
persp-jax rectify IMAGE --corners "x0,y0 x1,y1 x2,y2 x3,y3" [--size WxH] -o OUT
persp-jax align TEMPLATE IMAGE... --corners "x0,y0 ..." [-o DIR] [--json] [--loss ssd|zncc]
persp-jax demo [-o DIR] [--sigma PX] [--seed N]
```

Corners are pixel coordinates `(x, y)` (x to the right, y down, pixel centres at integers) in the
order top-left, top-right, bottom-right, bottom-left. Sizes are `WIDTHxHEIGHT`, as image viewers
print them.

Colour: `rectify` keeps the image's channels (grey, RGB, RGBA; see `persp_jax.io`). `align`
refines on the luminance of template and image, and writes the rectified image in the image's
own colour. Output images are 8-bit, in the format their extension names.

Exit status: 0 on success; 1 when `align` could not read some images (each is reported on stderr
and skipped, the others' results are written) or a refinement did not converge, or when the
demo's refined corners are not within 1 px of the truth; 2 for bad input (a missing or
unreadable file, malformed corners, a degenerate or non-convex quad, an impossible size), with
one line on stderr and no output file written.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from .io import InputError, check_writable_image_path, read_image, to_grey, write_image, write_text

__all__ = ["main"]

PROG = "persp-jax"
# Output sizes beyond this many pixels are refused as "impossible" (a 3-channel float32 image of
# this size already takes 800 MB).
_MAX_PIXELS = 1 << 26
DEMO_LEVELS = 2
_CORNER_NAMES = "top-left, top-right, bottom-right, bottom-left"


# ---------------------------------------------------------------------------------------------
# Argument parsing
# ---------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (raised as InputError), not usage text + error."""

    def error(self, message: str):
        raise InputError(f"{message} (see '{self.prog} --help')")


def parse_corners(text: str) -> np.ndarray:
    """Parse `"x0,y0 x1,y1 x2,y2 x3,y3"` (pairs split by spaces or `;`) into a `(4, 2)` array."""
    pairs = text.replace(";", " ").split()
    if len(pairs) != 4:
        raise argparse.ArgumentTypeError(
            f"expected 4 corners 'x0,y0 x1,y1 x2,y2 x3,y3', got {len(pairs)} in {text!r}"
        )
    corners = []
    for pair in pairs:
        parts = pair.split(",")
        try:
            x, y = (float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"corner {pair!r} is not 'x,y' with two numbers"
            ) from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise argparse.ArgumentTypeError(f"corner {pair!r} is not finite")
        corners.append((x, y))
    return np.array(corners, np.float32)


def parse_size(text: str) -> tuple[int, int]:
    """Parse `"WxH"` into `(width, height)`, each at least 2 pixels."""
    parts = text.lower().split("x")
    try:
        width, height = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"size {text!r} is not WIDTHxHEIGHT in whole pixels, e.g. 640x480"
        ) from None
    return _check_size(width, height, f"size {text!r}", argparse.ArgumentTypeError)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return value


def _check_size(width: int, height: int, what: str, error=InputError) -> tuple[int, int]:
    if width < 2 or height < 2:
        raise error(f"{what} is impossible: width and height must be at least 2 pixels")
    if width * height > _MAX_PIXELS:
        raise error(f"{what} is impossible: {width}x{height} is over {_MAX_PIXELS} pixels")
    return width, height


def check_corners(corners: np.ndarray, name: str = "--corners") -> None:
    """Raise InputError for a degenerate or non-convex quad (almost always mis-ordered corners)."""
    import persp_jax as pj

    try:
        pj.check_quad(corners, name)
    except ValueError as e:
        raise InputError(str(e)) from None
    if not bool(pj.is_convex(corners)):
        raise InputError(
            f"`{name}` is not a convex quad: give the corners in the order {_CORNER_NAMES}"
        )


def infer_size(corners: np.ndarray) -> tuple[int, int]:
    """The `(width, height)` a quad rectifies to: the mean lengths of its opposite edges.

    Corners sit on pixel centres, so an edge of length `L` spans `L + 1` pixels.
    """
    tl, tr, br, bl = corners.astype(np.float64)
    width = round((np.linalg.norm(tr - tl) + np.linalg.norm(br - bl)) / 2) + 1
    height = round((np.linalg.norm(bl - tl) + np.linalg.norm(br - tr)) / 2) + 1
    return _check_size(int(width), int(height), "the size inferred from --corners")


def _format_corners(corners) -> str:
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in np.asarray(corners, np.float64))


def _error(message: str) -> None:
    print(f"{PROG}: error: {message}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# Pictures
# ---------------------------------------------------------------------------------------------

_BEFORE, _AFTER, _TRUTH = (230, 40, 40), (40, 200, 60), (60, 120, 255)


def draw_overlay(image: np.ndarray, quads: list[tuple[str, np.ndarray, tuple]]) -> np.ndarray:
    """The image (upscaled so its long side is at least 768 px) with labelled quads drawn on it.

    `quads` is a list of `(label, corners (4, 2), rgb colour)`; returns a uint8 RGB array.
    Drawn with Pillow alone (no matplotlib at run time).
    """
    from PIL import Image, ImageDraw, ImageFont

    from .io import to_uint8

    im = Image.fromarray(to_uint8(image)).convert("RGB")
    scale = max(1, math.ceil(768 / max(im.size)))
    im = im.resize((im.width * scale, im.height * scale), Image.Resampling.NEAREST)
    draw = ImageDraw.Draw(im)
    width = max(1, round(max(im.size) / 400))
    radius = 2 * width + 1
    for _, corners, colour in quads:
        # pixel centre (x, y) lies at ((x + 0.5) s - 0.5) in the upscaled picture
        pts = [((x + 0.5) * scale - 0.5, (y + 0.5) * scale - 0.5) for x, y in np.asarray(corners)]
        draw.line(pts + pts[:1], fill=colour, width=width, joint="curve")
        for x, y in pts:
            draw.ellipse((x - radius, y - radius, x + radius, y + radius), outline=colour,
                         width=width)
    size = max(14, round(max(im.size) / 50))
    try:
        font = ImageFont.load_default(size=size)  # scalable where Pillow has FreeType
    except (TypeError, ValueError, OSError):
        font = ImageFont.load_default()
    for k, (label, _, colour) in enumerate(quads):
        xy = (8, 8 + round(1.3 * size) * k)
        draw.rectangle(draw.textbbox(xy, label, font=font), fill=(255, 255, 255))
        draw.text(xy, label, fill=colour, font=font)
    return np.asarray(im)


# ---------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------


@functools.cache
def _rectify_jit():
    import jax

    from .warp import rectify

    return jax.jit(rectify, static_argnums=2, static_argnames=("mode", "padding"))


def _rectify(image: np.ndarray, corners: np.ndarray, height: int, width: int,
             **warp_kwargs) -> np.ndarray:
    """`pj.rectify` in float32 on NumPy arrays, compiled once per shape and option set."""
    out = _rectify_jit()(np.asarray(image, np.float32), np.asarray(corners, np.float32),
                         (height, width), **warp_kwargs)
    return np.asarray(out)


def cmd_rectify(args) -> int:
    out = check_writable_image_path(args.output)
    image = read_image(args.image)
    check_corners(args.corners)
    width, height = args.size if args.size is not None else infer_size(args.corners)
    write_image(out, _rectify(image, args.corners, height, width, mode=args.mode,
                              padding=args.padding))
    print(f"{out}: {width}x{height}")
    return 0


def _refine(template: np.ndarray, image: np.ndarray, corners: np.ndarray, **options):
    """`refine_corners` in float32 on NumPy arrays (it compiles once per shape and option set)."""
    from .refine import refine_corners

    return refine_corners(np.asarray(template, np.float32), np.asarray(image, np.float32),
                          np.asarray(corners, np.float32), **options)


def _check_levels(height: int, width: int, levels: int | None, what: str) -> None:
    """Refuse a template too small for its pyramid before any work is done."""
    from .pyramid import MIN_LEVEL_SIZE, default_levels

    n = default_levels(height, width) if levels is None else levels
    if min(height, width) / 2 ** (n - 1) < MIN_LEVEL_SIZE:
        raise InputError(
            f"{what} of {width}x{height} pixels is too small for {n} pyramid level(s): the "
            f"coarsest level must keep a side of at least {MIN_LEVEL_SIZE} px"
        )


def _make_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path}: cannot create directory ({e.strerror or e})") from None


def _steps(result) -> list[int]:
    """Solver steps per pyramid level, coarsest first."""
    return np.atleast_1d(np.asarray(result.num_steps)).astype(int).tolist()


def _output_names(images: list[str]) -> list[str]:
    """Output file stems, one per image, made unique where two images share a name."""
    stems = [Path(p).stem for p in images]
    seen: dict[str, int] = {}
    names = []
    for stem in stems:
        count = seen.get(stem, 0)
        seen[stem] = count + 1
        names.append(stem if stems.count(stem) == 1 else f"{stem}_{count}")
    return names


def cmd_align(args) -> int:
    from tqdm import tqdm

    template = to_grey(read_image(args.template))
    h, w = template.shape
    _check_levels(h, w, args.levels, f"template {args.template}")
    check_corners(args.corners)
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"{outdir}: exists and is not a directory")
    options = {"loss": args.loss, "robust": args.robust, "max_steps": args.max_steps,
               "levels": args.levels}

    records, failed, unconverged = [], 0, 0
    bar = tqdm(list(zip(args.images, _output_names(args.images), strict=True)), desc="align",
               unit="image", file=sys.stderr, disable=args.no_progress or len(args.images) < 2)
    for path, name in bar:
        try:
            image = read_image(path)
            if min(image.shape[:2]) < 2:
                raise InputError(f"{path}: image of {image.shape[1]}x{image.shape[0]} pixels is "
                                 "too small to align to")
        except InputError as e:
            if len(args.images) == 1:
                raise
            failed += 1
            bar.write(f"{PROG}: skipped {path}: {e}", file=sys.stderr)
            records.append({"image": path, "error": str(e)})
            continue
        result = _refine(template, to_grey(image), args.corners, **options)
        refined = np.asarray(result.corners, np.float64)
        success = bool(result.success)
        unconverged += not success
        _make_dir(outdir)  # only once there is something to write
        rectified = write_image(outdir / f"{name}_rectified.png",
                                _rectify(image, refined, h, w))
        overlay = write_image(outdir / f"{name}_overlay.png", draw_overlay(
            image, [("before", args.corners, _BEFORE), ("after", refined, _AFTER)]))
        record = {
            "image": path,
            "corners": refined.round(4).tolist(),
            "initial_corners": np.asarray(args.corners, np.float64).round(4).tolist(),
            "homography": np.asarray(result.homography, np.float64).tolist(),
            "loss": float(result.loss),
            "initial_loss": float(result.initial_loss),
            "success": success,
            "num_steps": _steps(result),
            "rectified": str(rectified),
            "overlay": str(overlay),
        }
        records.append(record)
        if not args.json:
            flag = "" if success else "  [did not converge: corners left at the start]"
            bar.write(f"{path}: {_format_corners(refined)}  (loss {record['initial_loss']:.4g}"
                      f" -> {record['loss']:.4g}, {sum(record['num_steps'])} steps){flag}",
                      file=sys.stdout)
    bar.close()
    if args.json:
        print(json.dumps(records, indent=2))
    if failed == len(args.images):
        raise InputError(f"none of the {failed} images could be aligned")
    return 1 if failed or unconverged else 0


def cmd_demo(args) -> int:
    import jax
    from skimage import data

    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"{outdir}: exists and is not a directory")
    if args.sigma < 0 or not math.isfinite(args.sigma):
        raise InputError(f"--sigma {args.sigma} must be a non-negative number")

    # A photographed page (scikit-image's `page`), a known quad on it, and the template that quad
    # rectifies to: the true corners of the template in the photograph are known exactly.
    page = data.page().astype(np.float32) / 255.0
    truth = np.array([[58.0, 32.0], [322.0, 20.0], [340.0, 168.0], [46.0, 150.0]], np.float32)
    h, w = 96, 192
    template = _rectify(page, truth, h, w)
    # Two pyramid levels are plenty for a start a few pixels off, and compile faster than the
    # default three.
    options = {"loss": "ssd", "robust": None, "max_steps": 64, "levels": DEMO_LEVELS}
    rng = np.random.default_rng(args.seed)
    start = (truth + rng.normal(0.0, args.sigma, truth.shape)).astype(np.float32)

    tick = time.perf_counter()
    result = _refine(template, page, start, **options)
    refined = np.asarray(result.corners)  # waits for the result
    first = time.perf_counter() - tick
    tick = time.perf_counter()
    np.asarray(_refine(template, page, start, **options).corners)
    steady = time.perf_counter() - tick

    def error(c):
        return float(np.mean(np.linalg.norm(np.asarray(c, np.float64) - truth, axis=-1)))

    before, after = error(start), error(refined)
    _make_dir(outdir)
    written = [
        write_image(outdir / "photo.png", page),
        write_image(outdir / "template.png", template),
        write_image(outdir / "rectified.png", _rectify(page, refined, h, w)),
        write_image(outdir / "overlay.png", draw_overlay(page, [
            ("truth", truth, _TRUTH), ("start (perturbed)", start, _BEFORE),
            ("refined", refined, _AFTER)])),
    ]
    summary = {
        "photo": "skimage.data.page()", "template_size": [w, h], "pyramid_levels": DEMO_LEVELS,
        "sigma_px": args.sigma,
        "true_corners": truth.tolist(), "initial_corners": start.round(4).tolist(),
        "refined_corners": refined.round(4).tolist(),
        "corner_error_before_px": before, "corner_error_after_px": after,
        "loss_before": float(result.initial_loss), "loss_after": float(result.loss),
        "success": bool(result.success), "num_steps": _steps(result),
        "seconds_first_call_with_compile": first, "seconds_compiled": steady,
        "jax_backend": jax.default_backend(),
    }
    written.append(write_text(outdir / "demo.json", json.dumps(summary, indent=2) + "\n"))
    print(f"persp-jax demo: refine a {w}x{h} template cut from skimage.data.page(), "
          f"start perturbed by sigma = {args.sigma:g} px")
    print(f"  mean corner error   {before:8.3f} px -> {after:.2g} px")
    print(f"  photometric loss    {summary['loss_before']:8.4g}    -> {summary['loss_after']:.4g}"
          f"  ({sum(summary['num_steps'])} steps, converged: {summary['success']})")
    print(f"  time                {first:8.2f} s first call (includes JIT compile), "
          f"{1000 * steady:.1f} ms compiled")
    print("  wrote " + ", ".join(str(p) for p in written))
    return 0 if after < 1.0 else 1


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .losses import LOSSES, ROBUST
    from .sampling import MODES, PADDINGS

    parser = _Parser(prog=PROG, description=(
        "Differentiable perspective transforms in JAX: rectify a photographed quad, refine where "
        "a template sits in images, or run the built-in demo."),
        epilog=f"Corners: 'x0,y0 x1,y1 x2,y2 x3,y3' in pixels, order {_CORNER_NAMES}. "
               "Exit status: 0 ok, 1 some images failed, 2 bad input.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    corners_help = f"the quad's corners 'x0,y0 x1,y1 x2,y2 x3,y3' in pixels ({_CORNER_NAMES})"

    p = sub.add_parser("rectify", help="flatten a photographed quad into a rectangle",
                       description="Flatten the quad --corners of IMAGE into a WxH rectangle.")
    p.add_argument("image", metavar="IMAGE", help="the photograph")
    p.add_argument("--corners", required=True, type=parse_corners, metavar='"x0,y0 ... x3,y3"',
                   help=corners_help)
    p.add_argument("--size", type=parse_size, metavar="WxH",
                   help="output size (default: the mean lengths of the quad's opposite edges)")
    p.add_argument("-o", "--output", required=True, metavar="OUT",
                   help="output image; its extension picks the format")
    p.add_argument("--mode", choices=MODES, default="bilinear",
                   help="interpolation (default: bilinear)")
    p.add_argument("--padding", choices=[p for p in PADDINGS if p != "fill"], default="zeros",
                   help="value of output pixels that fall outside the image (default: zeros)")
    p.set_defaults(run=cmd_rectify)

    p = sub.add_parser("align", help="refine where a template sits in each image",
                       description="Refine the corners of TEMPLATE in each IMAGE from the start "
                       "--corners; print them, write the rectified image and an overlay per image.")
    p.add_argument("template", metavar="TEMPLATE", help="the template image (its whole rectangle)")
    p.add_argument("images", metavar="IMAGE", nargs="+", help="images to find the template in")
    p.add_argument("--corners", required=True, type=parse_corners, metavar='"x0,y0 ... x3,y3"',
                   help="the starting guess of the template's corners in the images: "
                   + corners_help)
    p.add_argument("-o", "--output", default=".", metavar="DIR",
                   help="directory for NAME_rectified.png and NAME_overlay.png (default: .)")
    p.add_argument("--loss", choices=LOSSES, default="ssd",
                   help="photometric loss: sum of squared differences, or zero-mean normalised "
                   "cross-correlation, which ignores gain and bias (default: ssd)")
    p.add_argument("--robust", choices=[r for r in ROBUST if r is not None], default=None,
                   help="robust penalty on the residuals, for partly occluded templates "
                   "(default: none)")
    p.add_argument("--max-steps", type=_positive_int, default=64, metavar="N",
                   help="solver steps per pyramid level at most (default: 64)")
    p.add_argument("--levels", type=_positive_int, default=None, metavar="N",
                   help="Gaussian pyramid levels, coarse to fine (default: from the template "
                   "size, 128 px: 3)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=cmd_align)

    p = sub.add_parser("demo", help="the main job on a built-in photograph",
                       description="Cut a template from skimage.data.page(), perturb its "
                       "corners, refine them, report the error and time, write the pictures.")
    p.add_argument("-o", "--output", default="persp-jax-demo", metavar="DIR",
                   help="directory for the pictures (default: persp-jax-demo)")
    p.add_argument("--sigma", type=float, default=3.0,
                   help="standard deviation of the corner perturbation in px (default: 3)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.set_defaults(run=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line with `argv` (default: `sys.argv[1:]`); return the exit status."""
    try:
        args = build_parser().parse_args(argv)
        return args.run(args)
    except InputError as e:
        _error(str(e))
        return 2
    except SystemExit as e:  # --help and --version
        return e.code if isinstance(e.code, int) else 0
    except KeyboardInterrupt:
        _error("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
