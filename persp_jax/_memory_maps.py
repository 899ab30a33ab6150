"""A guard against the abort that XLA:CPU's compiler meets at Linux's limit on memory mappings.

XLA:CPU loads each compiled program's code as many small objects, three memory mappings each
(code, read-only data, data): a default 128-px `refine_corners` program adds about 2,900, under
`jax.vmap` or `jax.grad` about 2,900–3,400. JAX keeps every program it compiled, so a process that
compiles a few dozen refinement programs (new shapes, options, transformations) reaches
`vm.max_map_count` (65,530 by default on Linux); the next compile's `mmap` then fails and the
process aborts without a Python exception ("Fatal Python error: Aborted", a dead notebook
kernel).

`install` registers listeners that JAX calls around every backend compile. When the process
holds more than three quarters of the allowed mappings as a compile starts, the guard clears
JAX's caches of compiled programs (`jax.clear_caches()`), which unmaps those that nothing else
holds, and warns: programs are compiled again when next called, instead of the process ending.
Executables the user keeps (from `jax.jit(f).lower(...).compile()`) stay mapped; when the count
stays high, the warning says so. Elsewhere than Linux, or where the limit cannot be read, the
guard does nothing.
"""

from __future__ import annotations

import sys
import time
import types
import warnings

import jax

__all__ = ["install", "mapping_count", "mapping_limit"]

_BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_HIGH_FRACTION = 0.75
# the modules a compile passes through between the user's call and the listener
_INTERNAL = frozenset({"jax", "jaxlib", "persp_jax", "equinox", "optimistix", "lineax",
                       "jaxtyping", "beartype", "contextlib", "functools"})


def mapping_limit() -> int | None:
    """Linux's `vm.max_map_count`, the most memory mappings a process may hold; None elsewhere."""
    try:
        with open("/proc/sys/vm/max_map_count", "rb") as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


def mapping_count() -> int:
    """The memory mappings this process holds now (one line of `/proc/self/maps` each)."""
    with open("/proc/self/maps", "rb") as f:
        return f.read().count(b"\n")


class _Guard:
    """The listeners: `before` runs as a backend compile starts, `after` when it has ended.

    Counting costs about 1.25 µs a mapping (60 ms at 48,000), more than a small program takes to
    compile, so the guard counts again only once the compiles since its last count have taken ten
    times as long as that count did: it adds at most a tenth to the compile time, and the unseen
    compiles in between add up to a few thousand mappings, far fewer than the quarter of the
    limit it keeps free.
    """

    def __init__(self, limit: int):
        self.limit = limit
        self.high = int(_HIGH_FRACTION * limit)
        self.count_seconds = 0.0
        self.compile_seconds = float("inf")  # since the last count: the first compile counts

    def before(self, event: str, value: float, **kwargs) -> None:
        if event != _BACKEND_COMPILE_EVENT or self.compile_seconds < 10 * self.count_seconds:
            return
        start = time.perf_counter()
        held = mapping_count()
        self.count_seconds, self.compile_seconds = time.perf_counter() - start, 0.0
        if held > self.high:
            self._clear(held)

    def after(self, event: str, duration: float, **kwargs) -> None:
        if event == _BACKEND_COMPILE_EVENT:
            self.compile_seconds += duration

    def _clear(self, held: int) -> None:
        jax.clear_caches()
        after = mapping_count()
        still = (f"; {after:,} are still held by compiled programs kept elsewhere, and a compile "
                 "that needs more than the rest aborts the process" if after > self.high else "")
        warnings.warn(
            f"this process held {held:,} memory mappings of the {self.limit:,} that Linux allows "
            "(vm.max_map_count), most of them XLA's compiled code; persp_jax cleared JAX's "
            "caches of compiled programs (jax.clear_caches()) so that the next compile does not "
            f"abort the process, leaving {after:,}{still}. Cleared programs compile again when "
            "next called; raising vm.max_map_count (e.g. to 1048576) avoids this",
            RuntimeWarning, stacklevel=_users_frame(sys._getframe()))


def _users_frame(frame: types.FrameType) -> int:
    """The `stacklevel` of the first caller outside JAX, this package and the libraries between
    them, counted from `frame`, the one that calls `warnings.warn`, so that the warning names the
    user's line (in a notebook, the cell that compiled). `frame` is passed, not found here: a
    decorator around this function (jaxtyping's import hook) would add frames above it."""
    level = 1
    while frame.f_back is not None and \
            frame.f_globals.get("__name__", "").partition(".")[0] in _INTERNAL:
        frame, level = frame.f_back, level + 1
    return level


_installed = False


def install() -> None:
    """Register the guard with `jax.monitoring` (once per process)."""
    global _installed
    if _installed:
        return
    _installed = True
    limit = mapping_limit()
    if limit is not None:
        guard = _Guard(limit)
        jax.monitoring.register_scalar_listener(guard.before)
        jax.monitoring.register_event_duration_secs_listener(guard.after)
