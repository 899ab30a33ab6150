"""Test session set-up.

- float64 is enabled so the float64 reference paths can run; tests of float32 behaviour create
  float32 arrays explicitly.
- JAX's persistent compilation cache is on, in a directory of this session's (removed at its
  end): the test processes (pytest-xdist's workers) and the notebooks' kernels compile many of
  the same programs, and a program the memory-map guard cleared is read back instead of
  compiled again. Compiled programs are cached by their whole computation, so no test sees
  another's results. (The CLI's subprocesses run without it: their own cache is under test.)
- The package's jaxtyping annotations are checked at every call (`--jaxtyping-packages` in the
  pytest options), except in the tests that expect an exception (`pytest.raises` in their source,
  or the `user_errors` marker): they pass bad input on purpose and check the readable error that
  a user, who runs without the checks, gets.
"""

import inspect
import os
import shutil
import tempfile

import jax
import jaxtyping
import pytest

# set before the workers and subprocesses start, which inherit the environment; a directory
# given by the caller is theirs to keep
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="persp_jax_tests_")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "user_errors: bad input on purpose; runs without the jaxtyping checks, to see "
        "the error a user gets")


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the process that made it
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


def pytest_collection_modifyitems(items):
    for item in items:
        function = getattr(item, "function", None)
        if function is not None and "pytest.raises(" in inspect.getsource(function):
            item.add_marker("user_errors")


@pytest.fixture(autouse=True)
def _annotation_checks(request):
    if request.node.get_closest_marker("user_errors") is None:
        yield
        return
    jaxtyping.config.update("jaxtyping_disable", True)
    try:
        yield
    finally:
        jaxtyping.config.update("jaxtyping_disable", False)
