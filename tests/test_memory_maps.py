"""The guard against Linux's limit on memory mappings (`persp_jax._memory_maps`).

XLA:CPU maps every compiled program's code; past `vm.max_map_count` the next compile aborts the
process. The guard's threshold is tested with a limit just above the process's own count (run in
a subprocess, so that clearing JAX's caches does not touch this test session's programs).
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import warnings

import pytest

from persp_jax import _memory_maps

linux_only = pytest.mark.skipif(_memory_maps.mapping_limit() is None,
                                reason="/proc/sys/vm/max_map_count is Linux's")

GUARDED = textwrap.dedent("""
    import re, warnings
    import jax, jax.numpy as jnp, numpy as np
    from persp_jax import _memory_maps
    # a limit whose three quarters the process already holds: the guard fires at the next compile
    held = _memory_maps.mapping_count()
    _memory_maps.mapping_limit = lambda: int(held / 0.75) - 1
    import persp_jax
    for n in range(1, 21):  # programs to clear
        jax.jit(lambda x: jnp.cumsum(x) * 2)(jnp.ones(n)).block_until_ready()
    square = np.float32([[0, 0], [1, 0], [1, 1], [0, 1]])
    quad = np.float32([[2, 1], [9, 0], [10, 8], [1, 9]])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        h = persp_jax.quad_to_quad(square, quad)
    warned = [w for w in caught if w.category is RuntimeWarning]
    messages = [str(w.message) for w in warned]
    assert messages and "vm.max_map_count" in messages[0], messages
    assert warned[0].filename == "<string>", warned[0].filename  # this script's call
    assert "jax.clear_caches()" in messages[0], messages[0]
    before, after = (int(n.replace(",", "")) for n in
                     re.search(r"held ([0-9,]+) .* leaving ([0-9,]+)", messages[0]).groups())
    assert after < before - 20, (before, after)  # the twenty programs were unmapped
    mapped = np.asarray(persp_jax.transform_points(h, square))
    np.testing.assert_allclose(mapped, quad, atol=1e-4)
    print("ok")
""")


# jaxtyping's import hook (as in this suite) wraps every persp_jax function, the guard's too
TYPECHECKED = ('import jaxtyping\n'
               'jaxtyping.install_import_hook("persp_jax", "beartype.beartype")\n')


@linux_only
@pytest.mark.parametrize("prefix", ["", TYPECHECKED], ids=["plain", "type-checked"])
def test_near_the_limit_the_guard_clears_compiled_programs_and_warns(prefix):
    run = subprocess.run([sys.executable, "-c", prefix + GUARDED], capture_output=True,
                         text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().endswith("ok")


@linux_only
def test_far_from_the_limit_the_guard_does_nothing():
    guard = _memory_maps._Guard(10 * _memory_maps.mapping_count() + 10**6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the guard's warning would fail the test
        guard.before(_memory_maps._BACKEND_COMPILE_EVENT, 0.0, fun_name="f")
    assert guard.compile_seconds == 0.0  # it counted


def test_the_guard_listens_to_backend_compiles_only():
    # a limit of 1: any count is over it, so only the event's name keeps the listener quiet
    guard = _memory_maps._Guard(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        guard.before("/jax/some/other/event", 0.0)
    assert guard.compile_seconds == float("inf")  # it did not count


@linux_only
def test_the_guard_counts_again_after_ten_times_its_counting_time_of_compiles():
    guard = _memory_maps._Guard(10 * _memory_maps.mapping_count() + 10**6)
    guard.before(_memory_maps._BACKEND_COMPILE_EVENT, 0.0)
    assert guard.count_seconds > 0 and guard.compile_seconds == 0.0
    guard.after(_memory_maps._BACKEND_COMPILE_EVENT, 9 * guard.count_seconds)
    guard.before(_memory_maps._BACKEND_COMPILE_EVENT, 0.0)  # too soon: no count
    assert guard.compile_seconds == 9 * guard.count_seconds
    guard.after(_memory_maps._BACKEND_COMPILE_EVENT, 2 * guard.count_seconds)
    guard.before(_memory_maps._BACKEND_COMPILE_EVENT, 0.0)
    assert guard.compile_seconds == 0.0


@linux_only
def test_the_package_installs_the_guard():
    import persp_jax.warp  # noqa: F401 (any public module)

    assert _memory_maps._installed
    assert _memory_maps.mapping_limit() >= 1 and _memory_maps.mapping_count() >= 1
