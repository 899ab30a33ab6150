"""Two identities that steer XLA:CPU's fusion, for the refinement's hot loop.

Both return their argument's finite values unchanged, with the derivative of the identity; they
only change how XLA:CPU (jaxlib 0.10) splits the computation into loops. Non-finite entries:
`before_reduction` keeps NaN and turns ±Inf into ±max (whose square is still Inf);
`materialised` keeps every value as it is. Measured on a 128-px template (16,384 pixels), 2-core
x86-64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

__all__ = ["before_reduction", "materialised"]


def before_reduction(x: Array) -> Array:
    """`x`, through a clamp to the dtype's finite range (which leaves every value as it is).

    XLA:CPU hands a reduction, with the elementwise work that produces its operand, to a
    YNNPACK fusion, which runs that work one operation at a time over the whole array (the
    loss's sum of squares: 25 passes over memory instead of one loop). A clamp is not
    a YNNPACK operation, so the producer stays one XLA loop and the reduction reads its result.
    `lax.optimization_barrier` cannot do this: XLA:CPU removes it before fusion.
    """
    big = jnp.asarray(jnp.finfo(x.dtype).max, x.dtype)
    # clamp propagates NaN; ±Inf becomes ±max, whose square is still Inf
    return jax.lax.clamp(-big, x, big)


def materialised(x: Array) -> Array:
    """`x`, divided by a one computed at run time, so that it is a buffer.

    XLA:CPU otherwise fuses a per-pixel computation into each of its consumers and recomputes it
    there (the sampling's gathers, once for each of the Jacobian's rows). A division is an
    expensive operation, which XLA does not duplicate into several consumers, so the loop that
    ends in it writes its result once. The one must not be a constant, which XLA would fold
    away: `1 + 0·x₀` (exactly 1 for a finite first entry `x₀`, and 1 otherwise). It is cheaper
    than an identity matmul, the other way of forcing a buffer, which also needs its own batching
    rule under `jax.vmap`.
    """
    first = jax.lax.stop_gradient(x).reshape(-1)[0]
    one = jnp.where(jnp.isfinite(first), 1 + 0 * first, 1).astype(x.dtype)
    return x / one
