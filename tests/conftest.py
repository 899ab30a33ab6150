"""Test session set-up.

- float64 is enabled so the float64 reference paths can run; tests of float32 behaviour create
  float32 arrays explicitly.
- The package's jaxtyping annotations are checked at every call (`--jaxtyping-packages` in the
  pytest options), except in the tests that expect an exception (`pytest.raises` in their source,
  or the `user_errors` marker): they pass bad input on purpose and check the readable error that
  a user, who runs without the checks, gets.
"""

import inspect

import jax
import jaxtyping
import pytest

jax.config.update("jax_enable_x64", True)


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "user_errors: bad input on purpose; runs without the jaxtyping checks, to see "
        "the error a user gets")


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
