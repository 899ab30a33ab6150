"""Two identities that steer XLA:CPU's fusion, for the refinement's hot loop.

Both return their argument's values unchanged (every finite value and NaN; `before_reduction`
turns ±Inf into ±max); they only change how XLA:CPU (jaxlib 0.10) splits the computation into
loops. Measured on a 128-px template
(16,384 pixels), 2-core x86-64.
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
    loss's sum of squares, 25 operations: 1.0 ms, against 0.2 ms as one loop). A clamp is not
    a YNNPACK operation, so the producer stays one XLA loop and the reduction reads its result.
    `lax.optimization_barrier` cannot do this: XLA:CPU removes it before fusion.
    """
    big = jnp.asarray(jnp.finfo(x.dtype).max, x.dtype)
    # clamp propagates NaN; ±Inf becomes ±max, whose square is still Inf
    return jax.lax.clamp(-big, x, big)


def materialised(x: Array) -> Array:
    """`x` `(K, N)`, through an exact identity matmul (HIGHEST precision), so that it is a buffer.

    A dot's result is always a buffer; XLA:CPU otherwise fuses a per-pixel computation into
    each of its consumers and recomputes it there (for the Jacobian's 9 rows: 2-5x slower).
    """
    return jnp.matmul(jnp.eye(x.shape[0], dtype=x.dtype), x,
                      precision=jax.lax.Precision.HIGHEST)
