"""Test session set-up: float64 is enabled so the float64 reference paths can run.

Tests of float32 behaviour create float32 arrays explicitly.
"""

import jax

jax.config.update("jax_enable_x64", True)
