"""Trace-time argument checks and the dtype policy shared by every public function.

Everything here looks only at shapes and dtypes, never at values, so it runs once at trace time
under `jax.jit` and raises readable `ValueError`/`TypeError`s naming the argument.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

_LOW_PRECISION = (jnp.dtype(jnp.float16), jnp.dtype(jnp.bfloat16))


def _dtype_of(x) -> np.dtype:
    return jnp.result_type(x) if not hasattr(x, "dtype") else jnp.dtype(x.dtype)


def compute_dtype(*dtypes) -> tuple[np.dtype, np.dtype]:
    """The (compute, return) dtypes for floating inputs of the given dtypes.

    float32/float64 are kept; float16/bfloat16 are computed in float32 and returned as given;
    integers and bools are promoted to JAX's default float (float32, or float64 with x64 on).
    """
    promoted = jnp.result_type(*dtypes)
    if jnp.issubdtype(promoted, jnp.complexfloating):
        raise TypeError(f"expected real floating or integer input, got {promoted}")
    if not jnp.issubdtype(promoted, jnp.floating):
        promoted = jnp.dtype(jnp.result_type(float))
    if promoted in _LOW_PRECISION:
        return jnp.dtype(jnp.float32), promoted
    return promoted, promoted


def _check_numeric(x, name: str) -> None:
    dtype = _dtype_of(x)
    if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)
            or dtype == jnp.bool_):
        raise TypeError(f"`{name}` must be a real floating or integer array, got dtype {dtype}")


def check_trailing(x, name: str, trailing: tuple[int | None, ...], what: str) -> None:
    """Raise if `x` does not end in the dims `trailing` (None matches any size)."""
    _check_numeric(x, name)
    shape = jnp.shape(x)
    ok = len(shape) >= len(trailing) and all(
        want is None or got == want
        for got, want in zip(shape[len(shape) - len(trailing):], trailing, strict=True)
    )
    if not ok:
        raise ValueError(f"`{name}` must have shape {what}, got shape {tuple(shape)}")


def as_points(x, name: str, n: int | None = None) -> Array:
    """Check `x` is `(..., n, 2)` (any n if None) and return it as an array."""
    what = f"(..., {n}, 2)" if n is not None else "(..., N, 2)"
    check_trailing(x, name, (n, 2), what)
    return jnp.asarray(x)


def as_matrix3(x, name: str) -> Array:
    """Check `x` is `(..., 3, 3)` and return it as an array."""
    check_trailing(x, name, (3, 3), "(..., 3, 3)")
    return jnp.asarray(x)


def broadcast_batch(name_a: str, shape_a, name_b: str, shape_b) -> tuple[int, ...]:
    """Broadcast two batch shapes, raising a readable error if they do not broadcast."""
    try:
        return tuple(np.broadcast_shapes(tuple(shape_a), tuple(shape_b)))
    except ValueError:
        raise ValueError(
            f"batch dims of `{name_a}` {tuple(shape_a)} and `{name_b}` {tuple(shape_b)} "
            "do not broadcast"
        ) from None


def check_choice(value, name: str, choices: tuple[str | None, ...]) -> str | None:
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {choices}, got {value!r}")
    return value


def widened_call(fn, *arrays: Array):
    """Call `fn(*arrays)` in float64 when the arrays are float32 and the backend has float64.

    Used where a short, memory-bound computation (the synthesis of a 3×3 matrix) loses several
    ulps to cancellation in float32: computed in float64 and rounded once, the result is the
    float32 rounding of the exact answer, at almost no cost. Outputs of the input's float dtype
    come back in it; other outputs (bool flags) are returned as they are.

    Derivatives are those of `fn` evaluated in float32 (accurate to float32 rounding, which is
    all a float32 gradient can hold): autodiff transforms such as the transpose of a `lax.scan`
    body run after the float64 context has closed, where float64 values would clash with the
    canonicalised float32 ones, so no float64 value may reach a tangent or cotangent.
    """
    dtype = arrays[0].dtype
    if dtype != jnp.float32 or jax.default_backend() not in ("cpu", "gpu", "cuda", "rocm"):
        return fn(*arrays)

    @jax.custom_jvp
    def precise(*xs):
        with jax.enable_x64(True):
            out = fn(*(x.astype(jnp.float64) for x in xs))
            return jax.tree.map(lambda o: o.astype(dtype) if o.dtype == jnp.float64 else o, out)

    @precise.defjvp
    def precise_jvp(primals, tangents):
        out = precise(*primals)
        tangents_out = jax.jvp(fn, primals, tangents)[1]
        # a float constant inside `fn` can promote a tangent under x64; the rule must match `out`
        return out, jax.tree.map(
            lambda t, o: t.astype(o.dtype) if jnp.issubdtype(o.dtype, jnp.floating) else t,
            tangents_out, out,
        )

    return precise(*arrays)
