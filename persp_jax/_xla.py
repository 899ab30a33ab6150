"""Two identities that steer XLA:CPU's fusion, for the refinement's hot loop.

Both return their argument's finite values unchanged, with the derivative of the identity; they
only change how XLA:CPU (jaxlib 0.10) splits the computation into loops. Non-finite entries:
`before_reduction` keeps NaN and turns ±Inf into ±max (whose square is still Inf);
`materialised` makes the column of a non-finite entry NaN (0 · NaN), and no other. Measured on a
128-px template (16,384 pixels), 2-core x86-64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array
from jax.custom_batching import custom_vmap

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


@jax.custom_jvp
def materialised(x: Array) -> Array:
    """`x` `(..., K, N)`, through an exact identity matmul (HIGHEST precision), so that it is a
    buffer.

    A dot's result is always a buffer; XLA:CPU otherwise fuses a per-pixel computation into
    each of its consumers and recomputes it there (for the Jacobian's 9 rows: 2-5x slower).
    Under `jax.vmap` the identity is batched too (`_batched_identity_dot`), and the tangent
    passes through unchanged (the map is the identity).
    """
    return _identity_dot(x)


@materialised.defjvp
def _materialised_jvp(primals, tangents):
    return materialised(primals[0]), tangents[0]


@custom_vmap
def _identity_dot(x: Array) -> Array:
    return jnp.matmul(jnp.eye(x.shape[-2], dtype=x.dtype), x, precision=jax.lax.Precision.HIGHEST)


@_identity_dot.def_vmap
def _batched_identity_dot(axis_size, in_batched, x):
    # an identity with the batch axis too: a batched dot. With one shared identity XLA:CPU folds
    # the batch into N behind a transposed copy of `x` (a vmapped batch of 16: 6 ms per call).
    eye = jnp.broadcast_to(jnp.eye(x.shape[-2], dtype=x.dtype), x.shape[:-1] + x.shape[-2:-1])
    return jnp.matmul(eye, x, precision=jax.lax.Precision.HIGHEST), True
