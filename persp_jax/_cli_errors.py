"""The command line's error for bad input, and its optional dependencies (standard library only,
so that the `persp-jax` process sets up its signal handling before it imports anything heavy)."""

from __future__ import annotations

import importlib

__all__ = ["InputError", "require"]


class InputError(ValueError):
    """A problem with what the user gave (a file, a number, a shape): reported in one line."""


def require(module: str):
    """Import `module`, a dependency of the command line, or say in one line how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        raise InputError(f"the command line needs {top}, which is not installed: "
                         'pip install "persp_jax[cli]"') from None
