"""Image files in and out for the command line: reading with Pillow, atomic writing.

Images come in as float32 arrays in `[0, 1]`, `(H, W)` for grey and `(H, W, C)` channels-last
otherwise, the layout every array function of the package takes. Colour policy:

- grey (`L`, `1`, 16-bit and float modes) is read as `(H, W)`; 16-bit integers are scaled by
  `1/65535`, float (`F`) images are taken as already in `[0, 1]`;
- RGB stays `(H, W, 3)` and RGBA stays `(H, W, 4)` (alpha is warped like any other channel);
- grey with alpha (`LA`), palette images with transparency and other colour spaces (CMYK, YCbCr,
  palette) are converted by Pillow to RGBA or RGB.

`to_grey` gives the luminance (ITU-R 601, the weights of Pillow's `L` mode) that photometric
refinement uses. Files are written as 8-bit images, rounded and clipped; the format comes from
the file's extension.

Writing is atomic: the data go to a temporary file in the target's own directory, which is
renamed over the target (`os.replace`) only once it is complete, so an interrupted or failed
run never leaves a partial output file behind. The temporary files being written are listed,
so that a process ending on a signal can remove them (`remove_temporaries`).

Pillow, like scikit-image and tqdm, is a dependency of the command line alone (the `cli`
extra): it is imported when an image is first read or written, and its absence is reported in
one line (`require`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from jaxtyping import Float

from ._cli_errors import InputError, require

__all__ = [
    "InputError",
    "atomic_path",
    "check_writable_image_path",
    "image_size",
    "read_image",
    "raise_or_defer",
    "remove_temporaries",
    "require",
    "to_grey",
    "to_uint8",
    "write_image",
    "write_text",
    "writing_lock",
]

# Pillow modes kept as they are; everything else is converted (see the module docstring).
_GREY_MODES = {"L", "1", "I", "I;16", "I;16B", "I;16L", "I;16N", "F"}
_KEPT_MODES = {"RGB", "RGBA"}
# read once: os.umask can only be read by setting it
_UMASK = os.umask(0o022)
os.umask(_UMASK)
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def _pillow():
    image = require("PIL.Image")
    # The caller bounds the size from memory (`read_image`'s `check_size`), in place of
    # Pillow's own bound, which warns from 89 Mpx on and fails from 179 Mpx.
    image.MAX_IMAGE_PIXELS = None
    return image


def _channels(im) -> int:
    mode = im.mode if im.mode in _GREY_MODES | _KEPT_MODES else _converted_mode(im)
    return 1 if mode in _GREY_MODES else len(mode)


def _converted_mode(im) -> str:
    has_alpha = im.mode in ("LA", "PA", "La", "RGBa") or "transparency" in im.info
    return "RGBA" if has_alpha else "RGB"


@contextlib.contextmanager
def _open(path: str | os.PathLike):
    Image = _pillow()
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    try:
        with Image.open(path) as im:
            yield im
    except Image.UnidentifiedImageError:
        raise InputError(f"{path}: not an image file Pillow can read") from None
    except (OSError, SyntaxError, ValueError) as e:
        # truncated or corrupt data, permission denied
        raise InputError(f"{path}: cannot read image ({e})") from None


def image_size(path: str | os.PathLike) -> tuple[int, int, int]:
    """`(height, width, channels)` of an image file as `read_image` would return it, from its
    header alone. Raises `InputError` as `read_image` does."""
    with _open(path) as im:
        return im.height, im.width, _channels(im)


def read_image(path: str | os.PathLike,
               check_size: Callable[[int, int, str], None] | None = None
               ) -> Float[np.ndarray, "H W *C"]:
    """Read an image file as float32 in `[0, 1]`: `(H, W)` grey, `(H, W, 3)` RGB, `(H, W, 4)` RGBA.

    `check_size(pixels, channels, path)`, if given, is called with the image's size (from its
    header, before the pixels are decoded) and raises `InputError` to refuse it. Raises
    `InputError` naming the file if it is missing, not a file, or not an image Pillow can decode.
    """
    with _open(path) as im:
        if check_size is not None:
            check_size(im.width * im.height, _channels(im), str(path))
        im.load()
        return _to_array(im)


def _to_array(im) -> np.ndarray:
    if im.mode in _GREY_MODES:
        a = np.asarray(im)
        if a.dtype == np.bool_:
            return a.astype(np.float32)
        if np.issubdtype(a.dtype, np.floating):
            return np.clip(a.astype(np.float32), 0.0, 1.0)
        scale = 255.0 if a.dtype == np.uint8 else 65535.0
        return np.clip(a.astype(np.float32) / scale, 0.0, 1.0)
    if im.mode not in _KEPT_MODES:
        im = im.convert(_converted_mode(im))
    return np.asarray(im, dtype=np.float32) / 255.0


def to_grey(image: Float[np.ndarray, "H W *C"]) -> Float[np.ndarray, "H W"]:
    """Luminance of a `(H, W)`, `(H, W, 3)` or `(H, W, 4)` image (alpha is ignored)."""
    if image.ndim == 2:
        return image
    return (image[..., :3] @ _LUMA).astype(np.float32)


def to_uint8(image) -> np.ndarray:
    """A float image in `[0, 1]` as uint8, rounded and clipped (NaN becomes 0); uint8 as it is."""
    if isinstance(image, np.ndarray) and image.dtype == np.uint8:
        return image
    a = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0)
    return np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)


def _format_for(path: Path) -> str:
    Image = _pillow()
    fmt = Image.registered_extensions().get(path.suffix.lower())
    if fmt is None or fmt not in Image.SAVE:
        raise InputError(
            f"{path}: unknown image extension {path.suffix!r} (use e.g. .png, .jpg, .tif)"
        )
    return fmt


def check_writable_image_path(path: str | os.PathLike) -> Path:
    """Check, before any work is done, that an image can be written at `path`.

    The extension must name a format Pillow writes, and the directory must exist.
    """
    path = Path(path)
    _format_for(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: directory {path.parent} does not exist")
    if path.is_dir():
        raise InputError(f"{path}: is a directory")
    return path


# The temporary files being written, and a lock held while one is created or renamed into place
# (so that `remove_temporaries`, from another thread, sees each file either listed or gone).
_temporaries: set[Path] = set()
_lock = threading.RLock()


# A signal's exception, held back while the lock is held by this thread (`raise_or_defer`).
_deferred: list[type[BaseException]] = []
_depth = 0


def writing_lock() -> threading.RLock:
    """The lock `atomic_path` holds while it creates or renames a temporary file."""
    return _lock


def raise_or_defer(exception: type[BaseException]) -> None:
    """For a signal handler: raise `exception`, or, while `atomic_path` creates or renames a
    file (when raising would lose track of it), raise it once that is done."""
    if _depth:
        _deferred.append(exception)
        return
    raise exception


@contextlib.contextmanager
def _critical() -> Iterator[None]:
    global _depth
    with _lock:
        _depth += 1
        try:
            yield
        finally:
            _depth -= 1
    if _deferred and not _depth:
        raise _deferred.pop()


def remove_temporaries() -> None:
    """Remove the temporary files being written (for a process about to end on a signal)."""
    with _lock:
        for tmp in list(_temporaries):
            tmp.unlink(missing_ok=True)
        _temporaries.clear()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success rename it to `path`, else delete it."""
    path = Path(path)
    tmp = None
    try:
        with _critical():
            fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            tmp = Path(name)
            _temporaries.add(tmp)
            os.close(fd)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give outputs the usual mode
        yield tmp
        with _critical():
            os.replace(tmp, path)
            _temporaries.discard(tmp)
    finally:
        if tmp is not None:
            with _critical():
                tmp.unlink(missing_ok=True)
                _temporaries.discard(tmp)


def write_image(path: str | os.PathLike, image) -> Path:
    """Write an image (`(H, W)`, `(H, W, 3)` or `(H, W, 4)`; float in `[0, 1]`, or uint8) as an
    8-bit file, atomically.

    JPEG cannot hold alpha, so RGBA written to `.jpg` loses its alpha channel.
    """
    path = Path(path)
    fmt = _format_for(path)
    im = _pillow().fromarray(to_uint8(image))
    if fmt == "JPEG" and im.mode == "RGBA":
        im = im.convert("RGB")
    try:
        with atomic_path(path) as tmp:
            im.save(tmp, format=fmt)
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror or e})") from None
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    except OSError as e:
        raise InputError(f"{path}: cannot write ({e.strerror or e})") from None
    return path
