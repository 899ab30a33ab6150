"""Trace-time argument checks and the dtype policy shared by every public function.

Everything here looks only at shapes and dtypes, never at values, so it runs once at trace time
under `jax.jit` and raises readable `ValueError`/`TypeError`s naming the argument.

Every public module imports this one, which installs the guard of `_memory_maps` (a process that
compiles many programs would otherwise abort at Linux's limit on memory mappings).
"""

from __future__ import annotations

import math
import operator
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from ._memory_maps import install as _install_memory_map_guard

_install_memory_map_guard()

_LOW_PRECISION = (jnp.dtype(jnp.float16), jnp.dtype(jnp.bfloat16))


def _dtype_of(x) -> np.dtype:
    return jnp.result_type(x) if not hasattr(x, "dtype") else jnp.dtype(x.dtype)


def compute_dtype(*dtypes) -> tuple[np.dtype, np.dtype]:
    """The (compute, return) dtypes for floating inputs of the given dtypes.

    float32/float64 are kept; float16/bfloat16 are computed in float32 and returned as given;
    integers and bools are promoted to JAX's default float (float32, or float64 with x64 on).
    """
    promoted = jnp.result_type(*dtypes)
    if jnp.issubdtype(promoted, jnp.complexfloating):
        raise TypeError(f"expected real floating or integer input, got {promoted}")
    if not jnp.issubdtype(promoted, jnp.floating):
        promoted = jnp.dtype(jnp.result_type(float))
    if promoted in _LOW_PRECISION:
        return jnp.dtype(jnp.float32), promoted
    return promoted, promoted


def _describe(x) -> str:
    text = repr(x)
    return f"{type(x).__name__} {text[:60] + '...' if len(text) > 60 else text}"


def as_array(x, name: str, *, allow_bool: bool = False):
    """`x` as an array of real numbers, or a `TypeError` naming `name`.

    JAX arrays, tracers and NumPy arrays are returned as they are (no copy, no device transfer);
    anything else goes through `np.asarray` (`jnp.asarray` for a sequence holding tracers).
    Refused: strings, `None`, dicts and other objects, ragged nested sequences, and arrays of
    complex, object, string or (unless `allow_bool`) bool dtype. Only the type, shape and dtype
    are looked at, so this is a trace-time check under `jax.jit`.
    """
    expected = "a real floating or integer array" + (" (or bool)" if allow_bool else "")
    if isinstance(x, (jax.Array, np.ndarray)):
        a = x
    elif isinstance(x, (str, bytes, dict, set)) or x is None:
        raise TypeError(f"`{name}` must be {expected}, got {_describe(x)}")
    else:
        try:
            a = np.asarray(x)
        except (TypeError, ValueError):
            try:  # a sequence of JAX arrays or tracers
                a = jnp.asarray(x)
            except (TypeError, ValueError):
                raise TypeError(
                    f"`{name}` must be {expected} (a nested sequence of numbers of one shape), "
                    f"got {_describe(x)}"
                ) from None
    dtype = jnp.dtype(a.dtype)
    if (not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)
             or (allow_bool and dtype == jnp.bool_))
            # times, and floats wider than JAX's (long double)
            or dtype.kind in "mM" or dtype.itemsize > 8):
        got = f"{_describe(x)} of dtype {dtype}" if dtype.kind in "OUS" else f"dtype {dtype}"
        raise TypeError(f"`{name}` must be {expected}, got {got}")
    if (isinstance(a, np.ndarray) and dtype.kind in "iu" and dtype.itemsize >= 4
            and not jax.config.jax_enable_x64 and a.size
            and (a.min() < np.iinfo(np.int32).min or a.max() > np.iinfo(np.int32).max)):
        # JAX would wrap them to int32 without a word: as floats, they keep their magnitude
        a = a.astype(np.float64)
    return a


def check_trailing(x, name: str, trailing: tuple[int | None, ...], what: str, *,
                   allow_bool: bool = False):
    """`x` as an array (see `as_array`), checked to end in the dims `trailing` (None matches any
    size); `what` is the expected shape as the message shows it."""
    a = as_array(x, name, allow_bool=allow_bool)
    shape = tuple(a.shape)
    ok = len(shape) >= len(trailing) and all(
        want is None or got == want
        for got, want in zip(shape[len(shape) - len(trailing):], trailing, strict=True)
    )
    if not ok:
        raise ValueError(f"`{name}` must have shape {what}, got shape {shape}")
    return a


def as_points(x, name: str, n: int | None = None) -> Array:
    """Check `x` is `(..., n, 2)` (any n if None) and return it as an array."""
    what = f"(..., {n}, 2)" if n is not None else "(..., N, 2)"
    return jnp.asarray(check_trailing(x, name, (n, 2), what))


def as_matrix3(x, name: str) -> Array:
    """Check `x` is `(..., 3, 3)` and return it as an array."""
    return jnp.asarray(check_trailing(x, name, (3, 3), "(..., 3, 3)"))


def as_image(x, name: str, *, batched: bool = False):
    """`x` checked to be an image: `(H, W)` or `(H, W, C)`, or with `batched` `(H, W)` or
    `(..., H, W, C)`; real floating, integer or bool; at least one pixel and one channel.

    Returned as `as_array` returns it (a NumPy array stays one).
    """
    a = as_array(x, name, allow_bool=True)
    what = "(H, W) or (..., H, W, C)" if batched else "(H, W) or (H, W, C)"
    if a.ndim < 2 or (a.ndim > 3 and not batched):
        hint = "" if batched else "; use jax.vmap for batches"
        raise ValueError(f"`{name}` must have shape {what}, got shape {tuple(a.shape)}{hint}")
    dims = a.shape if a.ndim == 2 else a.shape[-3:]
    if min(dims) < 1:
        raise ValueError(f"`{name}` must have at least one pixel and one channel, got shape "
                         f"{tuple(a.shape)}")
    return a


def check_int(value, name: str, minimum: int = 1) -> int:
    """`value` as a Python int `>= minimum`; bools, floats, strings and traced values are
    refused with a `ValueError` naming `name`."""
    try:
        ok = not isinstance(value, (bool, np.bool_)) and operator.index(value) >= minimum
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"`{name}` must be an integer >= {minimum}, got {_describe(value)}")
    return operator.index(value)


def check_levels(levels, name: str = "levels") -> int:
    """The number of pyramid levels: an integer >= 1."""
    return check_int(levels, name, 1)


def check_out_shape(out_shape, name: str = "out_shape") -> tuple[int, int]:
    """`(height, width)`: a sequence of two positive integers (not bools, and not the bytes of a
    `bytes` object)."""
    try:
        dims = tuple(out_shape)
        ok = (not isinstance(out_shape, (str, bytes, bytearray, dict, set)) and len(dims) == 2
              and all(not isinstance(d, (bool, np.bool_)) and operator.index(d) > 0
                      for d in dims))
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"`{name}` must be two positive ints (height, width), got {out_shape!r}")
    return operator.index(dims[0]), operator.index(dims[1])


def check_real(value, name: str, *, low: float | int | None = None,
               high: float | int | None = None, low_open: bool = False) -> float:
    """`value` as a Python float: a finite real number (a Python or NumPy scalar, or a concrete
    0-d array) within `[low, high]` (`(low, high]` with `low_open`)."""
    number = None
    try:
        if not isinstance(value, (bool, np.bool_, str, bytes)) and not np.iscomplexobj(value):
            number = float(value) if np.ndim(value) == 0 else None
    except (TypeError, ValueError, jax.errors.ConcretizationTypeError):
        pass
    ok = number is not None and math.isfinite(number)
    ok = ok and (low is None or number > low or (number == low and not low_open))
    ok = ok and (high is None or number <= high)
    if not ok:
        interval = "" if low is None and high is None else (
            f" in {'(' if low_open else '['}{'-inf' if low is None else low}, "
            f"{'inf' if high is None else high}]")
        raise ValueError(f"`{name}` must be a finite real number{interval}, got "
                         f"{_describe(value)}")
    return number


def check_concrete(value, name: str, function: str, alternative: str) -> None:
    """A `TypeError` naming `name` if `value` is traced (inside `jax.jit`, `vmap`, `grad`): the
    eager checker `function` reads values; `alternative` flags the same cases under `jit`."""
    if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(value)):
        raise TypeError(f"`{name}` is traced (inside jax.jit, vmap or grad): `{function}` reads "
                        f"values and runs eagerly only; under jit use `{alternative}`")


def check_bool(value, name: str) -> bool:
    """`value` as a Python bool (a Python or NumPy bool)."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"`{name}` must be True or False, got {_describe(value)}")
    return bool(value)


def check_dtype(dtype, name: str = "dtype") -> np.dtype:
    """A real floating or integer dtype, as `np.dtype`."""
    try:
        d = jnp.dtype(dtype)
    except TypeError:
        d = None
    if d is None or not (jnp.issubdtype(d, jnp.floating) or jnp.issubdtype(d, jnp.integer)):
        raise TypeError(f"`{name}` must be a real floating or integer dtype, got {dtype!r}")
    return d


def broadcast_batch(name_a: str, shape_a, name_b: str, shape_b) -> tuple[int, ...]:
    """Broadcast two batch shapes, raising a readable error if they do not broadcast."""
    try:
        return tuple(np.broadcast_shapes(tuple(shape_a), tuple(shape_b)))
    except ValueError:
        raise ValueError(
            f"batch dims of `{name_a}` {tuple(shape_a)} and `{name_b}` {tuple(shape_b)} "
            "do not broadcast"
        ) from None


def check_choice(value, name: str, choices: tuple):
    """`value` if it is one of `choices` (strings, or None); any other value, of any type, is a
    `ValueError` naming `name`."""
    if not any(value is c or (isinstance(value, str) and value == c) for c in choices):
        raise ValueError(f"`{name}` must be one of {choices}, got {_describe(value)}")
    return value


def check_pixel_arrays(*, template, warped, mask, valid):
    """The arrays of a photometric loss, checked: `template` and `warped` of one shape, `(N, C)`
    or `(h, w, C)`, and `mask` and `valid` of the template's shape less its channel axis.
    Returned as JAX arrays, integers and bools promoted to the default float dtype."""
    arrays = {"template": template, "warped": warped, "mask": mask, "valid": valid}
    arrays = {k: jnp.asarray(as_array(v, k, allow_bool=k in ("mask", "valid")))
              for k, v in arrays.items()}
    t = arrays["template"]
    if t.ndim not in (2, 3) or min(t.shape) < 1:
        raise ValueError("`template` must have shape (N, C) or (h, w, C) with at least one "
                         f"pixel and C >= 1, got shape {t.shape}")
    expected = {"warped": t.shape, "mask": t.shape[:-1], "valid": t.shape[:-1]}
    for k, shape in expected.items():
        if arrays[k].shape != shape:
            raise ValueError(f"`{k}` must have shape {shape} (`template` is {t.shape}), got shape "
                             f"{arrays[k].shape}")
    return tuple(a if jnp.issubdtype(a.dtype, jnp.floating)
                 else a.astype(compute_dtype(a.dtype)[0]) for a in arrays.values())


# ---------------------------------------------------------------------------------------------
# Memory
# ---------------------------------------------------------------------------------------------

MEMORY_ENV = "PERSP_JAX_MAX_BYTES"


def memory_limit() -> float:
    """The bytes a single call may plan to allocate: `$PERSP_JAX_MAX_BYTES` if set (a number of
    bytes such as `4e9`, or `inf` to switch the check off), else the memory of JAX's default
    device (a GPU's allocator limit, the machine's physical memory on CPU)."""
    text = os.environ.get(MEMORY_ENV)
    if text is not None:
        try:
            limit = float(text)
        except ValueError:
            limit = float("nan")
        if not limit > 0:
            raise ValueError(f"environment variable {MEMORY_ENV} must be a positive number of "
                             f"bytes or 'inf', got {text!r}")
        return limit
    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return float(stats["bytes_limit"])
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def _gib(n: float) -> str:
    return f"{n / 2**30:.3g} GiB"


def check_memory(nbytes: float, name: str, what: str) -> None:
    """Raise a `ValueError` naming `name` when `nbytes` (the estimated peak of `what`) exceeds
    `memory_limit()`."""
    limit = memory_limit()
    if nbytes > limit:
        raise ValueError(
            f"`{name}`: {what} needs about {_gib(nbytes)}, more than the {_gib(limit)} allowed; "
            f"set the environment variable {MEMORY_ENV} to a larger number of bytes (or 'inf') "
            "to try anyway"
        )


# Peak bytes per output pixel of one warp, in units of the compute dtype's size (`a + b·C` for C
# channels), plus the 1-byte mask: measured on XLA:CPU (peak resident memory, and the compiled
# program's temporaries) for 2-D and 3-channel images. Run op by op, every intermediate of the
# sampler is materialised; compiled, the sampling fuses into one loop.
_WARP_BYTES_EAGER = {"nearest": (6.0, 1.5), "bilinear": (7.5, 4.0), "bicubic": (28.0, 40.0)}
_WARP_BYTES_TRACED = {"nearest": (2.25, 1.0), "bilinear": (2.25, 1.0), "bicubic": (4.75, 0.5)}


def warp_bytes(out_shape: tuple[int, int], batch: tuple[int, ...], channels: int, mode: str,
               dtype, traced: bool) -> float:
    """The estimated peak bytes of one forward warp to `out_shape` (`traced`: under a
    transformation such as `jax.jit`, where XLA fuses the sampling; else run op by op)."""
    a, b = (_WARP_BYTES_TRACED if traced else _WARP_BYTES_EAGER)[mode]
    pixels = math.prod(out_shape) * math.prod(batch)
    return pixels * ((a + b * channels) * jnp.dtype(dtype).itemsize + 1)


def check_warp_memory(out_shape: tuple[int, int], batch: tuple[int, ...], channels: int,
                      mode: str, dtype, traced: bool) -> None:
    """Refuse a warp to `out_shape` whose estimated peak memory exceeds `memory_limit()`."""
    nbytes = warp_bytes(out_shape, batch, channels, mode, dtype, traced)
    size = " x ".join(str(n) for n in (*batch, *out_shape))
    check_memory(nbytes, "out_shape", f"a {mode} warp to {size} pixels of {channels} channel(s)")


def widened_call(fn, *arrays: Array):
    """Call `fn(*arrays)` in float64 when the arrays are float32 and the backend has float64.

    Used where a short, memory-bound computation (the synthesis of a 3×3 matrix) loses several
    ulps to cancellation in float32: computed in float64 and rounded once, the result is the
    float32 rounding of the exact answer, at almost no cost. Outputs of the input's float dtype
    come back in it; other outputs (bool flags) are returned as they are.

    Derivatives are those of `fn` evaluated in float32 (accurate to float32 rounding, which is
    all a float32 gradient can hold): autodiff transforms such as the transpose of a `lax.scan`
    body run after the float64 context has closed, where float64 values would clash with the
    canonicalised float32 ones, so no float64 value may reach a tangent or cotangent.
    """
    dtype = arrays[0].dtype
    if dtype != jnp.float32 or jax.default_backend() not in ("cpu", "gpu", "cuda", "rocm"):
        return fn(*arrays)

    def in_float64(*xs):
        out = fn(*(x.astype(jnp.float64) for x in xs))
        return jax.tree.map(lambda o: o.astype(dtype) if o.dtype == jnp.float64 else o, out)

    # Batched inside the float64 context: a `jax.vmap` applied from outside to a traced program
    # (`jax.vmap(jax.jit(...))`) would batch its float64 operations after the context has closed,
    # where some of them come out float32 and no longer fit together.
    @jax.custom_batching.custom_vmap
    def widened(*xs):
        with jax.enable_x64(True):
            return in_float64(*xs)

    @widened.def_vmap
    def _(axis_size, in_batched, *xs):
        with jax.enable_x64(True):
            out = jax.vmap(in_float64, in_axes=tuple(0 if b else None for b in in_batched),
                           axis_size=axis_size)(*xs)
        return out, jax.tree.map(lambda _: True, out)

    @jax.custom_jvp
    def precise(*xs):
        return widened(*xs)

    @precise.defjvp
    def precise_jvp(primals, tangents):
        out = precise(*primals)
        tangents_out = jax.jvp(fn, primals, tangents)[1]
        # a float constant inside `fn` can promote a tangent under x64; the rule must match `out`
        return out, jax.tree.map(
            lambda t, o: t.astype(o.dtype) if jnp.issubdtype(o.dtype, jnp.floating) else t,
            tangents_out, out,
        )

    return precise(*arrays)
