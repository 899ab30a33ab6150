"""3×3 matrices as nested tuples of `(...)`-shaped arrays: the algebra the closed forms and the DLT
share.

Written out entry by entry, XLA sees plain elementwise arithmetic it can fuse; batched
`(..., 3, 3)` matmuls and stacks would each be a separate, much slower, pass over memory. The
Python int `0` marks a structural zero (the closed forms have several): `mul` and `matmul` skip
it, which XLA cannot do itself for floats (`x * 0.0` is not `0.0` when `x` is Inf or NaN); the
Python float `1.0` marks a static unit scale, which `mul` skips too.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import Array

# What counts as zero at the precision of the input, in units of its dtype's machine epsilon: a
# doubled triangle area relative to the quad's squared size (three corners collinear), and H[2, 2]
# relative to the largest entry of H (a homography that sends the origin to infinity).
ZERO_EPS_FACTOR = 64.0

Entry = Array | int | float  # an `(...)` array, or a static number (`0`, a scale `1.0`)
Mat3 = tuple[tuple[Entry, Entry, Entry], tuple[Entry, Entry, Entry], tuple[Entry, Entry, Entry]]


def unstack(m: Array) -> Mat3:
    return tuple(tuple(m[..., i, j] for j in range(3)) for i in range(3))  # type: ignore[return-value]


def stack(m: Mat3) -> Array:
    shape = jnp.broadcast_shapes(*(jnp.shape(v) for row in m for v in row))
    dtype = jnp.result_type(*(v for row in m for v in row))
    rows = [jnp.stack([jnp.broadcast_to(jnp.asarray(v, dtype), shape) for v in row], axis=-1)
            for row in m]
    return jnp.stack(rows, axis=-2)


def mul(a, b):
    """`a * b`, skipping the structural zero `0` and the static scale `1.0`."""
    if (isinstance(a, int) and a == 0) or (isinstance(b, int) and b == 0):
        return 0
    if isinstance(a, float) and a == 1.0:
        return b
    return a if isinstance(b, float) and b == 1.0 else a * b


def add_all(terms):
    terms = [t for t in terms if not (isinstance(t, int) and t == 0)]
    return functools.reduce(lambda a, b: a + b, terms) if terms else 0


def det2(a, b, c, d):
    """`a d - b c`, skipping structural zeros."""
    ad, bc = mul(a, d), mul(b, c)
    return ad if isinstance(bc, int) else add_all((ad, -bc))


def adj(m: Mat3) -> Mat3:
    (a, b, c), (d, e, f), (g, h, i) = m
    return (
        (det2(e, f, h, i), det2(c, b, i, h), det2(b, c, e, f)),
        (det2(f, d, i, g), det2(a, c, g, i), det2(c, a, f, d)),
        (det2(d, e, g, h), det2(b, a, h, g), det2(a, b, d, e)),
    )


def matmul(p: Mat3, q: Mat3) -> Mat3:
    return tuple(
        tuple(add_all(mul(p[i][k], q[k][j]) for k in range(3)) for j in range(3)) for i in range(3)
    )  # type: ignore[return-value]


def finish(m: Mat3, degenerate: Array, eps: float,
           source: tuple[Entry, Entry, Entry] | None = None, bounded: bool = False) -> Array:
    """Stack `m` and scale it so that `H[2, 2] = 1`, or so that the largest entry is 1 where
    `H[2, 2]` is zero at the precision of the input (machine epsilon `eps`; dividing by rounding
    noise would give a valid but absurdly scaled matrix). The zero matrix where `degenerate`.

    `source = (size, c_x, c_y)`: the source points' size and a point among them, in pixels (any
    estimate within a small factor). `H[2, 2]` is the homogeneous weight `w` of the origin,
    `w(c) - H20·c_x - H21·c_y`: computed from numbers of the order of
    `R = max(|H20|·size, |H21|·size, |w(c)|)` (the weight's variation across the points, and its
    value there), it carries a rounding error of about `eps · R · (1 + (|c_x| + |c_y|) / size)`,
    and counts as zero below 64 times that. `source=None`: `H[2, 2]` cannot be zero. With
    `bounded`, the fallback also applies where dividing by `H[2, 2]` would make an entry larger
    than `√max` of the input's dtype (the one whose epsilon is `eps`: 1.8e19 in float32).

    On the stacked `(..., 3, 3)` array, not entry by entry: XLA then materialises the nine entries
    once, in one pass, for the max, the divisor and the product to read (entry by entry, every
    entry got its own pass over the batch, recomputing the closed form: twice the time).
    """
    h = stack(m)
    h20, h21, h22 = h[..., 2, 0], h[..., 2, 1], h[..., 2, 2]
    largest = jnp.max(jnp.abs(h), axis=(-2, -1))
    usable = jnp.ones(h22.shape, bool)
    if source is not None:
        size, cx, cy = source
        weight_at_c = h22 + h20 * cx + h21 * cy
        row = jnp.maximum(jnp.maximum(jnp.abs(h20 * size), jnp.abs(h21 * size)),
                          jnp.abs(weight_at_c))
        noise = jax.lax.stop_gradient(row * (1.0 + (jnp.abs(cx) + jnp.abs(cy)) / size))
        usable &= jnp.abs(h22) > ZERO_EPS_FACTOR * eps * noise
    if bounded:
        dtype = next(d for d in (jnp.float32, jnp.float64) if float(jnp.finfo(d).eps) == eps)
        usable &= largest < math.sqrt(float(jnp.finfo(dtype).max)) * jnp.abs(h22)
    # double where: the fallback divisor must itself be non-zero for the gradient to stay finite
    divisor = jnp.where(usable, h22, jnp.where(largest > jnp.finfo(h.dtype).tiny, largest, 1.0))
    # a degenerate quad's stand-in matrix is finite, so zeroing it keeps the gradient finite
    return jnp.where(degenerate[..., None, None], 0.0, divide(h, divisor[..., None, None]))


def power_of_two_unit(largest: Array) -> Array:
    """`2^-e` for `largest = m·2^e`, `m` in `[0.5, 1)` (`frexp`), elementwise: the exact scale that
    brings `largest` to `[0.5, 1)`; 1 where `largest` is 0 or not finite. `e` is clipped to
    `[-120, 120]`, so that `2^-e` is finite and normal in float32 (subnormal input included)."""
    usable = jnp.isfinite(largest) & (largest > 0)
    exponent = jnp.clip(jnp.where(usable, jnp.frexp(jnp.where(usable, largest, 1.0))[1], 0),
                        -120, 120)
    return jnp.ldexp(jnp.ones_like(largest), -exponent)


@jax.custom_jvp
def divide(values: Array, divisor: Array) -> Array:
    """`values / divisor` (non-zero `divisor`, broadcasting), whose derivative is formed as
    `(dv - q·dd) / divisor` from the quotient `q`: JAX's own rule squares the divisor, which
    under- or overflows for divisors beyond ~1e±19 in float32 and makes the gradient NaN."""
    return values / divisor


@divide.defjvp
def _divide_jvp(primals, tangents):
    values, divisor = primals
    d_values, d_divisor = tangents
    quotient = values / divisor
    return quotient, (d_values - quotient * d_divisor) / divisor
