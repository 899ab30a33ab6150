"""The `persp-jax` command line: rectify a photographed quad, align a template, run the demo.

```
persp-jax rectify IMAGE --corners "x0,y0 x1,y1 x2,y2 x3,y3" [--size WxH] -o OUT
persp-jax align TEMPLATE IMAGE... --corners "x0,y0 ..." [-o DIR] [--json] [--loss NAME]
persp-jax demo [-o DIR] [--sigma PX] [--seed N]
```

Corners are pixel coordinates `(x, y)` (x to the right, y down, pixel centres at integers) in the
order top-left, top-right, bottom-right, bottom-left. Sizes are `WIDTHxHEIGHT`, as image viewers
print them.

Colour: `rectify` keeps the image's channels (grey, RGB, RGBA; see `persp_jax.io`). `align`
refines on the luminance of template and image, and writes the rectified image in the image's
own colour. Output images are 8-bit, in the format their extension names.

Exit status:
- 0 on success;
- 1 when `align` could not read or align some images (each is reported on stderr and skipped,
  the others' results are written) or a refinement failed, or when the demo's refined
  corners are not within 1 px of the truth;
- 2 for bad input (a missing or unreadable file, malformed corners, a degenerate or non-convex
  quad, a `rectify` quad wholly outside its image, an output that would overwrite an input, a
  size over the memory limit), with one line on stderr and no output file written;
- 130 on SIGINT (Ctrl-C) and 143 on SIGTERM, with one line on stderr; files already complete
  stay, the one being written is removed.

Memory: an estimate of a command's peak memory, from the sizes of its input and output images,
must stay under `--max-memory` (default `DEFAULT_MAX_MEMORY`), checked before any work is done.

Compiled programs are kept between runs in JAX's persistent compilation cache, in
`$PERSP_JAX_CACHE_DIR`, else `$XDG_CACHE_HOME/persp_jax` (`~/.cache/persp_jax`); `--no-cache` or
`PERSP_JAX_NO_CACHE=1` turns it off.

This module imports only the standard library at start-up, and JAX only once a command runs:
`--version` and `persp-jax --help` answer at once, and a signal during the import of JAX is
reported as any other.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path

from ._cli_errors import InputError, require

__all__ = ["main"]

PROG = "persp-jax"
DEMO_LEVELS = 2
_CORNER_NAMES = "top-left, top-right, bottom-right, bottom-left"
# Corners beyond this many pixels from the origin are refused: no image that fits in memory
# reaches them, and float32 loses whole pixels there.
_MAX_COORDINATE = 1e7
# The demo's corner perturbation at most, in pixels (the photograph is 384x191).
_MAX_SIGMA = 100.0

# Peak memory of a command's work, in bytes per pixel and channel of its input image and of its
# output image, measured (maximum resident size over that of a 100x100 run) from 4 to 17 Mpx
# (bench/RESULTS.md, "Command line"): the input's 8-bit and float32 copies (NumPy, then JAX);
# the output's sampling coordinates, taps and weights, the output and its 8-bit conversion.
_BYTES_PER_INPUT_VALUE = 9
_BYTES_PER_OUTPUT_VALUE = 16
# align, per pixel of each image on top of that: its luminance, the pyramid and the overlay
# (a 17 Mpx grey image: 17.5 bytes per pixel in all).
_BYTES_PER_ALIGNED_PIXEL = 9
DEFAULT_MAX_MEMORY = 4 << 30


# ---------------------------------------------------------------------------------------------
# Signals: one line, exit 130 (SIGINT) or 143 (SIGTERM), no temporary file left
# ---------------------------------------------------------------------------------------------


class Terminated(BaseException):
    """Raised in the main thread on SIGTERM (as `KeyboardInterrupt` is on SIGINT)."""


_SIGNAL_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}
_SIGNAL_WORDS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}
# The signal received, if any (also when code that ignores exceptions swallowed its exception),
# and who reports it: the main thread or the watcher, never both.
_received: int | None = None
_exiting = threading.Lock()
_SIGNAL_EXCEPTION = {signal.SIGINT: KeyboardInterrupt, signal.SIGTERM: Terminated}
# While JAX is imported, a signal raises nothing: an exception in the middle of the import of
# its compiled extension can crash the interpreter as it unwinds (SIGSEGV seen). The watcher
# ends the process instead, or the import's end raises it (`_import_library`).
_importing = False
# How long a signal waits for the main thread to unwind before the process exits without it
# (it is then inside a long call into XLA, such as a compilation, or the exception was
# swallowed by code that ignores exceptions, such as a finaliser).
_SIGNAL_GRACE_S = 0.5


def _received_line(signum: int) -> str:
    return f"{PROG}: {_SIGNAL_WORDS[signum]} ({signal.Signals(signum).name})"


@contextlib.contextmanager
def _process_signals():
    """In the `persp-jax` process: SIGINT and SIGTERM end it with one line and 130 or 143.

    The Python handler raises in the main thread (`KeyboardInterrupt`, `Terminated`), so that
    every `finally` runs and the file being written is removed (`io.atomic_path`). Python runs
    that handler only between bytecodes of the main thread, so a watcher thread also hears the
    signal (through the wake-up fd); if the process still lives after `_SIGNAL_GRACE_S`, the
    watcher removes the temporary files being written and exits the process itself.
    """
    def io():  # the module that writes files, if it is imported yet
        return sys.modules.get(f"{__package__}.io")

    def handler(signum, frame):
        global _received
        _received = signum
        for s in _SIGNAL_EXIT:  # once: a second signal must not interrupt the unwinding
            signal.signal(s, signal.SIG_IGN)
        if _importing:
            return
        if io() is None:
            raise _SIGNAL_EXCEPTION[signum]
        io().raise_or_defer(_SIGNAL_EXCEPTION[signum])

    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def watch():
        signum = None
        while signum not in _SIGNAL_EXIT:  # the fd also hears signals others handle
            signum = os.read(read_fd, 1)[0]
        time.sleep(_SIGNAL_GRACE_S)
        _exiting.acquire()  # the main thread is not saying it too
        with io().writing_lock() if io() else contextlib.nullcontext():
            if io():  # not while a file is being renamed into place
                io().remove_temporaries()
            os.write(2, (_received_line(signum) + "\n").encode())
            os._exit(_SIGNAL_EXIT[signum])

    def unraisable(info):
        # The signal's exception raised in code whose exceptions Python ignores (a finaliser,
        # a garbage-collection callback): it would print its traceback and be lost. The signal
        # is recorded, and the watcher ends the process.
        if not issubclass(info.exc_type, (KeyboardInterrupt, Terminated)):
            sys.__unraisablehook__(info)

    sys.unraisablehook = unraisable
    for s in _SIGNAL_EXIT:
        signal.signal(s, handler)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    threading.Thread(target=watch, name="persp-jax-signals", daemon=True).start()
    try:
        yield
    finally:
        # The process ends now: a signal from here on finds the work done, and is held back
        # rather than raised into the interpreter's shutdown.
        signal.pthread_sigmask(signal.SIG_BLOCK, set(_SIGNAL_EXIT))


# ---------------------------------------------------------------------------------------------
# Argument parsing
# ---------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (raised as InputError), not usage text + error."""

    def error(self, message: str):
        raise InputError(f"{message} (see '{self.prog} --help')")


def parse_corners(text: str):
    """Parse `"x0,y0 x1,y1 x2,y2 x3,y3"` (pairs split by spaces or `;`) into a `(4, 2)` array."""
    import numpy as np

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
        if not (abs(x) <= _MAX_COORDINATE and abs(y) <= _MAX_COORDINATE):  # also NaN
            raise argparse.ArgumentTypeError(
                f"corner {pair!r} is not a finite pixel position within ±{_MAX_COORDINATE:g}"
            )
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
    if width < 2 or height < 2:
        raise argparse.ArgumentTypeError(
            f"size {text!r} is impossible: width and height must be at least 2 pixels")
    return width, height


def parse_memory(text: str) -> int:
    """Parse a memory size: bytes, or a number with K, M, G or T (powers of 1024)."""
    units = {"k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}
    t = text.strip().lower().removesuffix("b").removesuffix("i")
    scale = units.get(t[-1:], 1)
    try:
        value = float(t[:-1] if t[-1:] in units else t) * scale
    except ValueError:
        value = -1.0
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r} is not a memory size such as 8G or 500M")
    return int(value)


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer >= {low}")
        return value

    return parse


def _sigma(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not 0 <= value <= _MAX_SIGMA:  # also NaN
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of pixels in "
                                         f"[0, {_MAX_SIGMA:g}]")
    return value


def _format_bytes(n: int | float) -> str:
    return f"{n / (1 << 30):.1f} GiB" if n >= 1 << 30 else f"{n / (1 << 20):.0f} MiB"


def _check_memory(args, what: str, estimate: int | float) -> None:
    if estimate > args.max_memory:
        raise InputError(
            f"{what} needs about {_format_bytes(estimate)} of memory, over the limit of "
            f"{_format_bytes(args.max_memory)} (raise it with --max-memory)")


def _image_bytes(pixels: int, channels: int, per_value: int) -> int:
    return pixels * channels * per_value


def _read_limit(args, extra_per_pixel: int = 0):
    """The largest image (in pixels of `channels`) that `args.max_memory` allows, for `io`."""
    def allowed(pixels: int, channels: int) -> int:
        return _image_bytes(pixels, channels, _BYTES_PER_INPUT_VALUE) + extra_per_pixel * pixels
    return lambda pixels, channels, path: _check_memory(
        args, f"{path}: reading an image of {pixels / 1e6:.1f} Mpx", allowed(pixels, channels))


def check_corners(corners, name: str = "--corners") -> None:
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


def quad_meets_image(corners, height: int, width: int) -> bool:
    """Whether the convex quad overlaps the image's area `[-0.5, W-0.5] x [-0.5, H-0.5]`.

    Two convex polygons are disjoint exactly when the normal of one of their edges separates
    them; the rectangle's edge normals are the axes.
    """
    import numpy as np

    quad = np.asarray(corners, np.float64)
    rect = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5],
                     [-0.5, height - 0.5]])
    edges = np.roll(quad, -1, axis=0) - quad
    for axis in np.concatenate([edges[:, ::-1] * [1, -1], np.eye(2)]):
        a, b = quad @ axis, rect @ axis
        if a.max() < b.min() or b.max() < a.min():
            return False
    return True


def infer_size(corners) -> tuple[int, int]:
    """The `(width, height)` a quad rectifies to: the mean lengths of its opposite edges.

    Corners sit on pixel centres, so an edge of length `L` spans `L + 1` pixels.
    """
    import numpy as np

    tl, tr, br, bl = np.asarray(corners, np.float64)
    width = round((np.linalg.norm(tr - tl) + np.linalg.norm(br - bl)) / 2) + 1
    height = round((np.linalg.norm(bl - tl) + np.linalg.norm(br - tr)) / 2) + 1
    return int(width), int(height)


def _format_corners(corners) -> str:
    import numpy as np

    return " ".join(f"{x:.3f},{y:.3f}" for x, y in np.asarray(corners, np.float64))


def _say(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def _json(value) -> str:
    """Strict JSON (no NaN or Infinity: a non-finite float becomes null)."""
    def clean(v):
        if isinstance(v, float):
            return v if math.isfinite(v) else None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v
    return json.dumps(clean(value), indent=2, allow_nan=False)


class _CacheMisses(logging.Handler):
    """Says `message` once, at JAX's first persistent-cache miss (a compilation starting)."""

    def __init__(self, message: str):
        super().__init__(logging.DEBUG)
        self.message = message

    def emit(self, record: logging.LogRecord) -> None:
        if self.message and record.getMessage().startswith("PERSISTENT COMPILATION CACHE MISS"):
            _say(self.message)
            self.message = ""


@contextlib.contextmanager
def _announce_compiling(message: str, first: bool, after_s: float = 0.5):
    """Say `message` on stderr when the block compiles: with the persistent cache, when JAX
    misses it; without, when the first call of the block in this process runs over `after_s`."""
    import jax

    if not first:
        yield
        return
    if jax.config.jax_compilation_cache_dir:
        logger = logging.getLogger("jax._src.compiler")
        handler, level = _CacheMisses(message), logger.level
        logger.addHandler(handler)
        logger.setLevel(logging.DEBUG)  # the misses are logged at DEBUG
        try:
            yield
        finally:
            logger.removeHandler(handler)
            logger.setLevel(level)
        return
    timer = threading.Timer(after_s, _say, (message,))
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()


# ---------------------------------------------------------------------------------------------
# JAX set-up: the persistent compilation cache
# ---------------------------------------------------------------------------------------------


def cache_dir() -> Path | None:
    """Where compiled programs are kept between runs, or None when the cache is off."""
    if os.environ.get("PERSP_JAX_NO_CACHE", "") not in ("", "0"):
        return None
    if os.environ.get("PERSP_JAX_CACHE_DIR"):
        return Path(os.environ["PERSP_JAX_CACHE_DIR"])
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local"))
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "persp_jax"


def _set_up_jax(args) -> None:
    import jax

    directory = None if args.no_cache else cache_dir()
    if directory is not None and not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", str(directory))
        # JAX keeps only programs that took at least 1 s to compile by default: the warp
        # `rectify` runs compiles faster than that, and would be compiled again on every run.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


# ---------------------------------------------------------------------------------------------
# Pictures
# ---------------------------------------------------------------------------------------------

_BEFORE, _AFTER, _TRUTH = (230, 40, 40), (40, 200, 60), (60, 120, 255)
_OVERLAY_MIN_SIDE = 768


def draw_overlay(image, quads: list[tuple[str, object, tuple]], wide: frozenset[str] = frozenset()):
    """The image with labelled quads drawn on it, and their legend in a white band below it.

    The image is upscaled by the smallest integer factor (nearest neighbour, so its pixels stay
    visible) that brings its long side to at least 768 px, so that lines can be thinner than a
    pixel of the image. `quads` is a list of `(label, corners (4, 2), rgb colour)`, drawn in that
    order; those whose label is in `wide` are drawn three times as wide, so that a quad drawn
    after them on the same place leaves them visible at its sides. Returns a uint8 RGB array.
    Drawn with Pillow alone.
    """
    import numpy as np

    Image = require("PIL.Image")
    ImageDraw, ImageFont = require("PIL.ImageDraw"), require("PIL.ImageFont")
    from .io import to_uint8

    photo = Image.fromarray(to_uint8(image)).convert("RGB")
    scale = max(1, math.ceil(_OVERLAY_MIN_SIDE / max(photo.size)))
    photo = photo.resize((photo.width * scale, photo.height * scale), Image.Resampling.NEAREST)
    width = max(1, round(max(photo.size) / 400))
    size = max(14, round(max(photo.size) / 50))
    try:
        font = ImageFont.load_default(size=size)  # scalable where Pillow has FreeType
    except (TypeError, ValueError, OSError):
        font = ImageFont.load_default()
    band = round(1.6 * size)
    im = Image.new("RGB", (photo.width, photo.height + band), (255, 255, 255))
    im.paste(photo, (0, 0))
    draw = ImageDraw.Draw(im)
    for label, corners, colour in quads:
        w = 3 * width if label in wide else width
        radius = 2 * w + 1
        # pixel centre (x, y) lies at ((x + 0.5) s - 0.5) in the upscaled picture
        pts = [((x + 0.5) * scale - 0.5, (y + 0.5) * scale - 0.5) for x, y in np.asarray(corners)]
        draw.line(pts + pts[:1], fill=colour, width=w, joint="curve")
        for x, y in pts:
            draw.ellipse((x - radius, y - radius, x + radius, y + radius), outline=colour,
                         width=w)
    x = 8
    for label, _, colour in quads:
        xy = (x, photo.height + (band - size) // 2)
        draw.text(xy, label, fill=colour, font=font)
        x = draw.textbbox(xy, label, font=font)[2] + 2 * size
    return np.asarray(im)


# ---------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------


@functools.cache
def _rectify_jit():
    import jax

    from .warp import rectify

    return jax.jit(rectify, static_argnums=2, static_argnames=("mode", "padding"))


_first_calls: set[str] = set()


def _first(what: str) -> bool:
    """Whether this is the first call of `what` in this process (which compiles it)."""
    first = what not in _first_calls
    _first_calls.add(what)
    return first


def _rectify(image, corners, height: int, width: int, **warp_kwargs):
    """`pj.rectify` in float32 on NumPy arrays, compiled once per shape and option set."""
    import numpy as np

    out = _rectify_jit()(np.asarray(image, np.float32), np.asarray(corners, np.float32),
                         (height, width), **warp_kwargs)
    return np.asarray(out)


def _refine(template, image, corners, **options):
    """`refine_corners` in float32 on NumPy arrays (it compiles once per shape and option set).

    Options that are None are left at the library's defaults; `robust="none"` is no kernel."""
    import numpy as np

    from .refine import refine_corners

    options = {k: v for k, v in options.items() if v is not None}
    if options.get("robust") == "none":
        options["robust"] = None
    try:
        return refine_corners(np.asarray(template, np.float32), np.asarray(image, np.float32),
                              np.asarray(corners, np.float32), **options)
    except ValueError as e:  # the library's own checks of the template, the levels, ...
        raise InputError(str(e).replace("`", "")) from None


def _make_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{path}: cannot create directory ({e.strerror or e})") from None


def _steps(result) -> list[int]:
    """Solver steps per pyramid level, coarsest first."""
    import numpy as np

    return np.atleast_1d(np.asarray(result.num_steps)).astype(int).tolist()


def output_names(images: list[str]) -> list[str]:
    """Output file stems, one per image, all distinct: an image's own stem where no other image
    has it, else `STEM_k` with the smallest `k` that no other name takes."""
    stems = [Path(p).stem for p in images]
    taken = {s for s in stems if stems.count(s) == 1}
    names, k = [], {}
    for stem in stems:
        if stems.count(stem) == 1:
            names.append(stem)
            continue
        i = k.get(stem, 0)
        while f"{stem}_{i}" in taken:
            i += 1
        k[stem] = i + 1
        taken.add(f"{stem}_{i}")
        names.append(f"{stem}_{i}")
    return names


def _same_file(a: Path, b: Path) -> bool:
    return os.path.realpath(a) == os.path.realpath(b)


def _check_no_overwrite(outputs: list[Path], inputs: list[str]) -> None:
    for out in outputs:
        for path in inputs:
            if _same_file(out, Path(path)):
                raise InputError(f"{out}: the output would overwrite the input {path}; choose "
                                 "another output")


def cmd_rectify(args) -> int:
    from .io import check_writable_image_path, image_size, read_image, write_image

    out = check_writable_image_path(args.output)
    _check_no_overwrite([out], [args.image])
    height, width, channels = image_size(args.image)
    check_corners(args.corners)
    if not quad_meets_image(args.corners, height, width):
        raise InputError(f"--corners: the quad lies wholly outside the {width}x{height} image "
                         f"{args.image}, so the output would be blank")
    out_w, out_h = args.size if args.size is not None else infer_size(args.corners)
    if min(out_w, out_h) < 2:  # as `--size`: a 1-pixel side has no corners to map the quad to
        raise InputError(f"--corners: the quad spans under 2 pixels ({out_w}x{out_h}), too small "
                         "to infer an output size from; give one with --size WxH")
    _check_memory(args, f"rectifying {args.image} to {out_w}x{out_h}",
                  _image_bytes(width * height, channels, _BYTES_PER_INPUT_VALUE)
                  + _image_bytes(out_w * out_h, channels, _BYTES_PER_OUTPUT_VALUE))
    image = read_image(args.image)
    with _announce_compiling(f"compiling the warp for a {out_w}x{out_h} output (first run for "
                           "this size; later ones use the cache)", _first("rectify")):
        rectified = _rectify(image, args.corners, out_h, out_w, mode=args.mode,
                             padding=args.padding)
    write_image(out, rectified)
    print(f"{out}: {out_w}x{out_h}")
    return 0


def cmd_align(args) -> int:
    import numpy as np

    from .io import read_image, to_grey, write_image

    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"{outdir}: exists and is not a directory")
    names = output_names(args.images)
    _check_no_overwrite([outdir / f"{n}_{kind}.png" for n in names
                         for kind in ("rectified", "overlay")], [args.template, *args.images])
    limit = _read_limit(args, _BYTES_PER_ALIGNED_PIXEL)
    template = to_grey(read_image(args.template, limit))
    h, w = template.shape
    check_corners(args.corners)
    options = {"loss": args.loss, "robust": args.robust, "max_steps": args.max_steps,
               "levels": args.levels}

    records, skipped, unconverged = [], [], 0
    # The bar only on a terminal, and only once an image has been aligned: a run where none
    # can be says one line. The library's own checks refuse an image (too small) or the
    # template (too small for its pyramid levels): then every image is refused.
    bar = None
    for k, (path, name) in enumerate(zip(args.images, names, strict=True)):
        try:
            image = read_image(path, limit)
            with _announce_compiling(
                    f"compiling the refinement for a {w}x{h} template in a {image.shape[1]}x"
                    f"{image.shape[0]} image (first run for these sizes; later ones use the "
                    "cache)", _first(f"align {image.shape[:2]}")):
                result = _refine(template, to_grey(image), args.corners, **options)
                refined = np.asarray(result.corners, np.float64)
        except InputError as e:
            if len(args.images) == 1:
                raise
            skipped.append((path, str(e)))
            records.append({"image": path, "status": "skipped", "error": str(e)})
            continue
        if bar is None and not args.no_progress and len(args.images) > 1 and sys.stderr.isatty():
            bar = require("tqdm").tqdm(total=len(args.images), initial=k, desc="align",
                                       unit="image", file=sys.stderr)
        if bar is not None:
            for skipped_path, error in skipped:
                bar.write(f"{PROG}: skipped {skipped_path}: {error}", file=sys.stderr)
            skipped.clear()
        # the library's verdict: when it did not succeed, `corners` are the start
        success = bool(result.success)
        unconverged += not success
        _make_dir(outdir)  # only once there is something to write
        rectified = write_image(outdir / f"{name}_rectified.png", _rectify(image, refined, h, w))
        overlay = write_image(outdir / f"{name}_overlay.png", draw_overlay(
            image, [("before", args.corners, _BEFORE), ("after", refined, _AFTER)]))
        record = {
            "image": path,
            "status": "converged" if success else "not converged",
            "success": success,
            "corners": refined.round(4).tolist(),
            "initial_corners": np.asarray(args.corners, np.float64).round(4).tolist(),
            "homography": np.asarray(result.homography, np.float64).tolist(),
            "loss": float(result.loss),
            "initial_loss": float(result.initial_loss),
            "num_steps": _steps(result),
            "rectified": str(rectified),
            "overlay": str(overlay),
        }
        records.append(record)
        if not args.json:
            flag = "" if success else "  [refinement failed: corners left at the start]"
            line = (f"{path}: {_format_corners(refined)}  (loss {record['initial_loss']:.4g}"
                    f" -> {record['loss']:.4g}, {sum(record['num_steps'])} steps){flag}")
            if bar is not None:
                bar.write(line, file=sys.stdout)
            else:
                print(line, flush=True)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if len(skipped) == len(args.images):
        path, error = skipped[0]
        more = f" (and {len(skipped) - 1} more)" if len(skipped) > 1 else ""
        raise InputError(f"none of the {len(skipped)} images could be aligned: {error}{more}")
    for path, error in skipped:  # without a bar, reported at the end
        _say(f"skipped {path}: {error}")
    if args.json:
        print(_json(records))
    failed = sum(1 for r in records if r["status"] == "skipped")
    return 1 if failed or unconverged else 0


def cmd_demo(args) -> int:
    import numpy as np

    from .io import write_image, write_text

    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(f"{outdir}: exists and is not a directory")
    h, w = 96, 192
    print(f"persp-jax demo: refine a {w}x{h} template cut from skimage.data.page(), "
          f"start perturbed by sigma = {args.sigma:g} px", flush=True)
    data = require("skimage.data")
    import jax

    # A photographed page (scikit-image's `page`), a known quad on it, and the template that quad
    # rectifies to: the true corners of the template in the photograph are known exactly.
    page = data.page().astype(np.float32) / 255.0
    truth = np.array([[58.0, 32.0], [322.0, 20.0], [340.0, 168.0], [46.0, 150.0]], np.float32)
    template = _rectify(page, truth, h, w)
    # Two pyramid levels are plenty for a start a few pixels off, and compile faster than the
    # default three.
    options = {"levels": DEMO_LEVELS}
    rng = np.random.default_rng(args.seed)
    start = (truth + rng.normal(0.0, args.sigma, truth.shape)).astype(np.float32)

    tick = time.perf_counter()
    with _announce_compiling("compiling the refinement (first run; later ones use the cache)",
                           True):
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
            ("refined", refined, _AFTER)], wide=frozenset({"truth"}))),
    ]
    summary = {
        "photo": "skimage.data.page()", "template_size": [w, h], "pyramid_levels": DEMO_LEVELS,
        "sigma_px": args.sigma, "seed": args.seed,
        "true_corners": truth.tolist(), "initial_corners": start.round(4).tolist(),
        "refined_corners": refined.round(4).tolist(),
        "corner_error_before_px": before, "corner_error_after_px": after,
        "loss_before": float(result.initial_loss), "loss_after": float(result.loss),
        "status": "converged" if bool(result.success) else "not converged",
        "success": bool(result.success), "num_steps": _steps(result),
        "seconds_first_call_with_compile": first, "seconds_compiled": steady,
        "jax_backend": jax.default_backend(),
        "compilation_cache": jax.config.jax_compilation_cache_dir,
    }
    written.append(write_text(outdir / "demo.json", _json(summary) + "\n"))
    print(f"  mean corner error   {before:8.3f} px -> {after:.2g} px")
    print(f"  photometric loss    {summary['loss_before']:8.4g}    -> {summary['loss_after']:.4g}"
          f"  ({sum(summary['num_steps'])} steps, converged: {summary['success']})")
    print(f"  time                {first:8.2f} s first call (compile, or load from the cache), "
          f"{1000 * steady:.1f} ms compiled")
    print("  wrote " + ", ".join(str(p) for p in written))
    return 0 if after < 1.0 else 1


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("persp_jax")
    except metadata.PackageNotFoundError:  # run from a source tree that is not installed
        from . import __version__

        return __version__


def _choices(module: str, name: str) -> tuple:
    """A list of option choices, from the library module that defines it."""
    import importlib

    return tuple(getattr(importlib.import_module(f".{module}", __package__), name))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; with `command`, only that command's options are built in full (building
    another command's imports the library modules that define its choices, and with them JAX).
    """
    parser = _Parser(prog=PROG, description=(
        "Differentiable perspective transforms in JAX: rectify a photographed quad, refine where "
        "a template sits in images, or run the built-in demo."),
        epilog=f"Corners: 'x0,y0 x1,y1 x2,y2 x3,y3' in pixels, order {_CORNER_NAMES}. "
               "Exit status: 0 ok, 1 some images failed, 2 bad input, 130/143 interrupted.")
    parser.add_argument("--version", action="version", version=f"{PROG} {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    corners_help = f"the quad's corners 'x0,y0 x1,y1 x2,y2 x3,y3' in pixels ({_CORNER_NAMES})"

    def common(p):
        p.add_argument("--max-memory", type=parse_memory, default=DEFAULT_MAX_MEMORY,
                       metavar="SIZE", help="refuse work whose estimated peak memory is over "
                       f"SIZE, such as 8G (default: {_format_bytes(DEFAULT_MAX_MEMORY)})")
        p.add_argument("--no-cache", action="store_true",
                       help="do not keep compiled programs between runs (default: kept in "
                       f"{cache_dir() or 'nowhere: PERSP_JAX_NO_CACHE is set'})")

    p = sub.add_parser("rectify", help="flatten a photographed quad into a rectangle",
                       description="Flatten the quad --corners of IMAGE into a WxH rectangle. "
                       "A quad wholly outside IMAGE is refused (exit 2).")
    if command == "rectify":
        p.add_argument("image", metavar="IMAGE", help="the photograph")
        p.add_argument("--corners", required=True, type=parse_corners,
                       metavar='"x0,y0 ... x3,y3"', help=corners_help)
        p.add_argument("--size", type=parse_size, metavar="WxH",
                       help="output size (default: the mean lengths of the quad's opposite "
                       "edges)")
        p.add_argument("-o", "--output", required=True, metavar="OUT",
                       help="output image; its extension picks the format")
        p.add_argument("--mode", choices=_choices("sampling", "MODES"), default="bilinear",
                       help="interpolation (default: bilinear)")
        p.add_argument("--padding", choices=[m for m in _choices("sampling", "PADDINGS")
                                             if m != "fill"], default="zeros",
                       help="value of output pixels that fall outside the image (default: "
                       "zeros)")
        common(p)
    p.set_defaults(run=cmd_rectify)

    p = sub.add_parser("align", help="refine where a template sits in each image",
                       description="Refine the corners of TEMPLATE in each IMAGE from the start "
                       "--corners; print them, write the rectified image and an overlay per "
                       "image. Options not given take refine_corners' defaults.")
    if command == "align":
        p.add_argument("template", metavar="TEMPLATE",
                       help="the template image (its whole rectangle)")
        p.add_argument("images", metavar="IMAGE", nargs="+",
                       help="images to find the template in")
        p.add_argument("--corners", required=True, type=parse_corners,
                       metavar='"x0,y0 ... x3,y3"',
                       help="the starting guess of the template's corners in the images: "
                       + corners_help)
        p.add_argument("-o", "--output", default=".", metavar="DIR",
                       help="directory for NAME_rectified.png and NAME_overlay.png (default: .)")
        p.add_argument("--loss", choices=_choices("losses", "LOSSES"), default=None,
                       help="photometric loss: ssd, the sum of squared differences; zncc, "
                       "zero-mean normalised cross-correlation, which ignores gain and bias; or "
                       "quadratic_zncc, which also absorbs a tone curve (gamma) of the image "
                       f"(default: {_library_default('loss')})")
        p.add_argument("--robust", choices=[*(r for r in _choices("losses", "ROBUST") if r),
                                            "none"],
                       default=None, help="robust penalty on the residuals at the finest level: "
                       "geman_mcclure, under which template pixels far off the image (an "
                       "occluder) stop pulling; charbonnier or huber, which grow linearly; none, "
                       "plain least squares (default: geman_mcclure)")
        p.add_argument("--max-steps", type=_int_at_least(1), default=None, metavar="N",
                       help="solver steps per pyramid level at most (default: "
                       f"{_library_default('max_steps')})")
        p.add_argument("--levels", type=_int_at_least(1), default=None, metavar="N",
                       help="Gaussian pyramid levels, coarse to fine (default: from the template "
                       "size, 128 px: 4)")
        p.add_argument("--json", action="store_true", help="print the results as JSON (strict: "
                       "null for a number that is not finite)")
        p.add_argument("--no-progress", action="store_true",
                       help="no progress bar (there is one only on a terminal)")
        common(p)
    p.set_defaults(run=cmd_align)

    p = sub.add_parser("demo", help="the main job on a built-in photograph",
                       description="Cut a template from skimage.data.page(), perturb its "
                       "corners, refine them, report the error and time, write the pictures.")
    if command == "demo":
        p.add_argument("-o", "--output", default="persp-jax-demo", metavar="DIR",
                       help="directory for the pictures (default: persp-jax-demo)")
        p.add_argument("--sigma", type=_sigma, default=3.0, metavar="PX",
                       help="standard deviation of the corner perturbation in px, at most "
                       f"{_MAX_SIGMA:g} (default: 3)")
        p.add_argument("--seed", type=_int_at_least(0), default=0, metavar="N",
                       help="random seed, an integer >= 0 (default: 0)")
        common(p)
    p.set_defaults(run=cmd_demo)
    return parser


def _library_default(option: str):
    """`refine_corners`' default for `option`: the command line leaves it to the library."""
    import inspect

    from .refine import refine_corners

    return inspect.signature(refine_corners).parameters[option].default


def _command(argv: list[str]) -> str | None:
    """The command named in `argv` (its first argument that is not an option), if any."""
    return next((a for a in argv if not a.startswith("-")), None)


def _import_library() -> None:
    """Import NumPy, JAX and the modules the commands use, with signals held (`_importing`)."""
    global _importing
    _importing = True
    try:
        from . import io, refine, warp  # noqa: F401
    finally:
        _importing = False
    if _received is not None:
        raise _SIGNAL_EXCEPTION[_received]


def _run(argv: list[str], process: bool) -> int:
    command = _command(argv)
    if process and command in ("rectify", "align", "demo"):
        _import_library()
    args = build_parser(command).parse_args(argv)
    _set_up_jax(args)
    return args.run(args)


def main(argv: list[str] | None = None) -> int:
    """Run the command line with `argv` (default: `sys.argv[1:]`); return the exit status.

    Called without `argv` (as the `persp-jax` program), it also handles SIGINT and SIGTERM
    (see the module docstring) and ends the process itself on them.
    """
    process = argv is None
    argv = sys.argv[1:] if argv is None else list(argv)
    signum = None
    try:
        with _process_signals() if process else contextlib.nullcontext():
            code = _run(argv, process)
    except InputError as e:
        _say(f"error: {e}")
        code = 2
    except SystemExit as e:  # --help and --version
        code = e.code if isinstance(e.code, int) else 0
    except (KeyboardInterrupt, Terminated) as e:
        signum = signal.SIGINT if isinstance(e, KeyboardInterrupt) else signal.SIGTERM
    if process and _received is not None:  # also when its exception was swallowed
        signum = _received
    if signum is None:
        return code
    if process:
        _exiting.acquire()
    print(_received_line(signum), file=sys.stderr, flush=True)
    if process:
        sys.stdout.flush()
        # no interpreter shutdown: XLA's threads may still be running (a compilation)
        os._exit(_SIGNAL_EXIT[signum])
    return _SIGNAL_EXIT[signum]


if __name__ == "__main__":
    sys.exit(main())
