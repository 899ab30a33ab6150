"""Bad input for every public function: a `TypeError`/`ValueError` that names the argument and
says what was expected, raised at trace time from shapes and dtypes alone; valid inputs of every
accepted kind keep working. Organised by class of bad input; a hypothesis fuzz at the end throws
hostile values at every entry point."""

import math
import re

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import HealthCheck, given, settings

import persp_jax as pj
from persp_jax import _checks

QUAD = np.array([[1.0, 2.0], [30.0, 3.0], [28.0, 25.0], [2.0, 27.0]])
SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
H = np.array([[1.0, 0.1, 2.0], [0.05, 1.0, 1.0], [1e-3, 2e-3, 1.0]])
POINTS = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 7.0], [9.0, 1.0], [4.0, 4.0]])
IMAGE = np.arange(12 * 12, dtype=np.float64).reshape(12, 12) / 144
TEMPLATE = IMAGE[2:10, 2:10]
CORNERS = np.array([[2.0, 2.0], [9.0, 2.0], [9.0, 9.0], [2.0, 9.0]])
PIXELS = np.ones((6, 2))

# Every public function with valid arguments (by keyword), and its array arguments.
CALLS = {
    "square_to_quad": dict(quad=QUAD),
    "quad_to_square": dict(quad=QUAD),
    "quad_to_quad": dict(src=SQUARE, dst=QUAD),
    "get_perspective_transform": dict(src=SQUARE, dst=QUAD),
    "transform_points": dict(homography=H, points=POINTS),
    "adjugate": dict(matrix=H),
    "is_degenerate": dict(quad=QUAD),
    "is_convex": dict(quad=QUAD),
    "check_quad": dict(quad=QUAD),
    "paper_matrix": dict(homography=H),
    "paper_coefficients": dict(homography=H),
    "homography_from_points": dict(src=POINTS, dst=POINTS * 2, weights=np.ones(5)),
    "check_correspondences": dict(src=POINTS, dst=POINTS * 2, weights=np.ones(5)),
    "warp_perspective": dict(image=IMAGE, H=H, out_shape=(5, 6)),
    "rectify": dict(image=IMAGE, quad=QUAD / 3, out_shape=(5, 6)),
    "sample": dict(image=IMAGE, x=np.array([1.5, 2.0]), y=np.array([0.5, 3.0])),
    "gaussian_pyramid": dict(image=IMAGE, levels=2),
    "pyr_down": dict(image=IMAGE),
    "photometric_residuals": dict(template=PIXELS, warped=PIXELS * 0.5, mask=np.ones(6),
                                  valid=np.ones(6)),
    "refine_corners": dict(template=TEMPLATE, image=IMAGE, corners=CORNERS, levels=1,
                           max_steps=2),
}
ARRAY_ARGS = [(fn, arg) for fn, kwargs in CALLS.items() for arg, v in kwargs.items()
              if isinstance(v, np.ndarray)]


def call(fn, **changes):
    return getattr(pj, fn)(**{**CALLS[fn], **changes})


def raises_naming(name, call_, *args, types=(TypeError, ValueError), **kwargs):
    """`call_(*args, **kwargs)` raises one of `types` whose message names `name` (in backticks,
    or quoted as jaxtyping's runtime check quotes a parameter)."""
    with pytest.raises(types) as info:
        call_(*args, **kwargs)
    message = str(info.value)
    assert re.search(rf"[`']{re.escape(name)}[`']", message), message
    return message


# ---------------------------------------------------------------------------------------------
# Wrong types: strings, None, dicts, sets, objects, ragged or non-numeric nested lists
# ---------------------------------------------------------------------------------------------

NOT_ARRAYS = ["abcd", b"ab", None, {"a": 1}, {1, 2}, object(), [[1, 2], [3]],
              [["a", "b"]] * 4, [[1, None]] * 4, 10**30]


@pytest.mark.parametrize("fn,arg", ARRAY_ARGS)
@pytest.mark.parametrize("bad", NOT_ARRAYS, ids=lambda v: type(v).__name__)
def test_non_arrays_are_type_errors_naming_the_argument(fn, arg, bad):
    if bad is None and arg in ("weights", "mask"):
        pytest.skip("None is the default: no weights")
    message = raises_naming(arg, call, fn, **{arg: bad})
    assert "array" in message or "Expected type" in message


@pytest.mark.parametrize("value", ["bilinear", None, 3, ["bilinear"], np.array([1, 2])])
def test_a_bad_choice_of_any_type_is_a_value_error(value):
    raises_naming("method", call, "quad_to_quad", method=value)
    raises_naming("padding", call, "sample", padding=value)
    raises_naming("loss", call, "photometric_residuals", loss=value)
    if not isinstance(value, str):
        raises_naming("mode", call, "warp_perspective", mode=value)


# ---------------------------------------------------------------------------------------------
# Wrong rank and wrong trailing dims
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fn,arg,bad", [
    ("square_to_quad", "quad", np.zeros(8)),
    ("square_to_quad", "quad", np.zeros((4, 3))),
    ("is_convex", "quad", np.zeros((3, 2))),
    ("check_quad", "quad", np.zeros((2, 4))),
    ("quad_to_quad", "dst", np.zeros((4,))),
    ("transform_points", "homography", np.zeros((9,))),
    ("transform_points", "points", np.zeros((5, 3))),
    ("adjugate", "matrix", np.zeros((3, 4))),
    ("paper_coefficients", "homography", np.zeros(())),
    ("homography_from_points", "dst", np.zeros((5, 3))),
    ("homography_from_points", "weights", np.ones(4)),
    ("check_correspondences", "src", np.zeros(5)),
    ("warp_perspective", "image", np.zeros(5)),
    ("warp_perspective", "H", np.eye(2)),
    ("rectify", "quad", np.zeros((3, 2))),
    ("sample", "image", np.zeros((2, 3, 4, 1))),
    ("sample", "image", np.zeros(3)),
    ("pyr_down", "image", np.zeros((2, 3, 4, 1))),
    ("gaussian_pyramid", "image", np.zeros(())),
    ("photometric_residuals", "template", np.ones(6)),
    ("photometric_residuals", "warped", np.ones((5, 2))),
    ("photometric_residuals", "mask", np.ones((6, 1))),
    ("photometric_residuals", "valid", np.ones(5)),
    ("refine_corners", "template", np.zeros((1, 8, 8))[..., None]),
    ("refine_corners", "corners", np.zeros((2, 4, 2))),
    ("refine_corners", "corners", np.zeros((4, 3))),
    ("refine_corners", "mask", np.ones((8, 7))),
])
def test_wrong_rank_or_trailing_dims_name_the_argument(fn, arg, bad):
    message = raises_naming(arg, call, fn, **{arg: bad})
    assert "shape" in message or "Expected type" in message


# ---------------------------------------------------------------------------------------------
# Empty arrays and zero-size dims
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fn,arg,bad", [
    ("warp_perspective", "image", np.zeros((0, 5))),
    ("warp_perspective", "image", np.zeros((5, 5, 0))),
    ("rectify", "image", np.zeros((5, 0, 3))),
    ("sample", "image", np.zeros((0, 4))),
    ("pyr_down", "image", np.zeros((4, 0))),
    ("gaussian_pyramid", "image", np.zeros((0, 0, 1))),
    ("refine_corners", "template", np.zeros((0, 5))),
    ("refine_corners", "image", np.zeros((12, 0))),
    ("square_to_quad", "quad", np.zeros((0, 2))),
    ("homography_from_points", "src", np.zeros((0, 2))),
])
def test_empty_images_and_point_sets_are_value_errors(fn, arg, bad):
    kwargs = {arg: bad}
    if fn == "homography_from_points":
        kwargs.update(dst=bad, weights=None)
    raises_naming(arg, call, fn, types=(ValueError, TypeError), **kwargs)


def test_zero_size_batches_give_empty_results():
    assert pj.square_to_quad(np.zeros((0, 4, 2))).shape == (0, 3, 3)
    assert pj.transform_points(H, np.zeros((0, 2))).shape == (0, 2)
    assert pj.quad_to_quad(np.zeros((0, 4, 2)), QUAD).shape == (0, 3, 3)
    assert pj.warp_perspective(np.zeros((0, 4, 4, 1)), H, (3, 3)).shape == (0, 3, 3, 1)


# ---------------------------------------------------------------------------------------------
# Dtypes: bool, complex, object, strings
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", [bool, np.complex64, object, "U3", np.longdouble,
                                   "timedelta64[s]"])
@pytest.mark.parametrize("fn,arg", ARRAY_ARGS)
def test_bad_dtypes_are_type_errors(fn, arg, dtype):
    images = ("image", "template") if fn != "photometric_residuals" else ()
    if dtype is bool and arg in images + ("mask", "valid"):
        pytest.skip("bool images and masks are 0 and 1")
    bad = CALLS[fn][arg].astype(dtype)
    message = raises_naming(arg, call, fn, types=TypeError, **{arg: bad})
    assert "dtype" in message or "Expected type" in message


def test_integers_beyond_int32_keep_their_magnitude():
    # without x64, JAX would wrap int64 to int32 silently (2**32 + 5 -> 5)
    points = np.array([[2**32 + 5, 7]], np.int64)
    out = np.asarray(pj.transform_points(np.eye(3), points))
    np.testing.assert_allclose(out, points.astype(np.float64), rtol=1e-6)


@pytest.mark.parametrize("bad", ["yes", [True], np.array([True, False]), 1.0, float("nan")],
                         ids=repr)
def test_image_finite_must_be_a_bool(bad):
    with pytest.raises(TypeError, match="`image_finite`"):
        pj.sample(np.ones((4, 4)), 1.0, 1.0, image_finite=bad)
    assert float(pj.sample(np.ones((4, 4)), 1.0, 1.0, image_finite=np.bool_(True))[0]) == 1.0


@pytest.mark.parametrize("fn", ["warp_perspective", "sample", "pyr_down", "gaussian_pyramid"])
def test_images_refuse_complex_but_take_bool(fn):
    raises_naming("image", call, fn, types=TypeError, image=IMAGE.astype(np.complex128))
    out = call(fn, image=IMAGE > 0.5)
    assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree.leaves(out))


# ---------------------------------------------------------------------------------------------
# Sizes and counts: non-integers, negative, zero, bools passed as ints; NumPy ints accepted
# ---------------------------------------------------------------------------------------------

BAD_COUNTS = [0, -1, 2.0, 2.5, True, "2", None, np.float64(2), [2], math.nan]


@pytest.mark.parametrize("bad", BAD_COUNTS, ids=repr)
def test_bad_counts_name_the_argument(bad):
    raises_naming("levels", pj.gaussian_pyramid, IMAGE, bad)
    raises_naming("height", pj.default_levels, bad, 64)
    raises_naming("width", pj.default_levels, 64, bad)
    raises_naming("coarsest", pj.default_levels, 64, 64, bad)
    raises_naming("max_steps", call, "refine_corners", max_steps=bad)
    if bad is not None:  # levels=None is the default
        raises_naming("levels", call, "refine_corners", levels=bad)


@pytest.mark.parametrize("bad", [(4,), (4, 0), (4.0, 4), (-1, 3), "ab", 4, (True, 3),
                                 None, (4, 4, 1), (np.float32(4), 4), b"\x05\x06",
                                 bytearray(b"\x05\x06"), {5, 6}], ids=repr)
def test_bad_out_shapes_name_the_argument(bad):
    raises_naming("out_shape", call, "warp_perspective", out_shape=bad)
    raises_naming("out_shape", call, "rectify", out_shape=bad)
    raises_naming("out_shape", pj.template_corners, bad)


def test_numpy_integers_are_sizes():
    n = np.int64(5)
    assert pj.warp_perspective(IMAGE, H, (n, np.int32(6))).shape == (5, 6)
    assert pj.template_corners((n, n)).shape == (4, 2)
    assert len(pj.gaussian_pyramid(IMAGE, np.int64(2))) == 2
    assert pj.default_levels(np.int64(128), 128) == pj.default_levels(128, 128)


@pytest.mark.parametrize("bad", ["abc", complex, bool, object, "U3", 3])
def test_template_corners_dtype(bad):
    raises_naming("dtype", pj.template_corners, (4, 4), bad)


# ---------------------------------------------------------------------------------------------
# Options: real numbers, bools, solvers
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("arg,bad", [
    ("rtol", -1e-3), ("rtol", 0.0), ("rtol", math.nan), ("rtol", "1e-3"), ("rtol", True),
    ("atol", math.inf), ("atol", [1e-3]), ("atol", 1j),
    ("min_coverage", 1.5), ("min_coverage", -0.1), ("min_coverage", math.nan),
    ("min_coverage", None), ("robust_scale", 0.0), ("robust_scale", "big"),
    ("robust_scale", np.ones(2)),
    ("prefilter", "yes"), ("prefilter", None), ("polish", 1), ("wide_basin", "yes"),
    ("shading", "no"),
    ("solver", "lm"), ("solver", object()), ("solver", optx.LevenbergMarquardt),
    ("loss", "l1"), ("robust", "cauchy"),
])
def test_refine_options_name_the_argument(arg, bad):
    raises_naming(arg, call, "refine_corners", **{arg: bad})


@pytest.mark.parametrize("fn,arg,bad", [
    ("warp_perspective", "return_mask", "yes"),
    ("transform_points", "return_valid", None),
    ("homography_from_points", "return_valid", "no"),
    ("warp_perspective", "fill_value", "white"),
    ("warp_perspective", "fill_value", [[1, 2], [3]]),
    ("sample", "fill_value", np.zeros((2, 2))),
    ("photometric_residuals", "robust_scale", np.ones(3)),
    ("photometric_residuals", "robust_scale", "x"),
])
def test_other_options_name_the_argument(fn, arg, bad):
    kwargs = {arg: bad}
    if arg == "fill_value":
        kwargs["padding"] = "fill"
    raises_naming(arg, call, fn, **kwargs)


def test_numpy_and_jax_scalars_are_options():
    # the defaults' values, so the compiled solve of `CALLS` is reused
    result = call("refine_corners", robust_scale=jnp.asarray(0.02), min_coverage=np.float64(0.25),
                  max_steps=np.int64(2), prefilter=np.bool_(True))
    assert np.isfinite(np.asarray(result.corners)).all()
    assert _checks.check_real(np.float32(1e-4), "rtol", low=0, low_open=True) == np.float32(1e-4)
    assert _checks.check_real(jnp.asarray(1e-3), "atol", low=0, low_open=True) == 1e-3


# ---------------------------------------------------------------------------------------------
# Memory: sizes whose warp cannot fit are refused up front
# ---------------------------------------------------------------------------------------------

def test_a_huge_out_shape_is_refused_before_allocating():
    for warp in (lambda s: pj.warp_perspective(IMAGE, H, s), lambda s: pj.rectify(IMAGE, QUAD, s),
                 jax.jit(lambda h, s=(100_000, 100_000): pj.warp_perspective(IMAGE, h, s))):
        with pytest.raises(ValueError) as info:
            warp((100_000, 100_000)) if not hasattr(warp, "lower") else warp(H)
        message = str(info.value)
        assert "`out_shape`" in message and "100000 x 100000" in message, message
        assert re.search(r"needs about [\d.e+]+ GiB", message), message
        assert _checks.MEMORY_ENV in message


def test_the_memory_limit_is_set_by_the_environment(monkeypatch):
    monkeypatch.setenv(_checks.MEMORY_ENV, "1e6")
    with pytest.raises(ValueError, match="out_shape.*more than the 0.000931 GiB allowed"):
        pj.warp_perspective(IMAGE, H, (256, 256))
    assert pj.warp_perspective(IMAGE, H, (16, 16)).shape == (16, 16)
    monkeypatch.setenv(_checks.MEMORY_ENV, "inf")
    assert pj.warp_perspective(IMAGE, H, (16, 16)).shape == (16, 16)
    for bad in ("lots", "-1", "0"):
        monkeypatch.setenv(_checks.MEMORY_ENV, bad)
        with pytest.raises(ValueError, match=_checks.MEMORY_ENV):
            pj.warp_perspective(IMAGE, H, (16, 16))


@pytest.mark.parametrize("mode", ["nearest", "bilinear", "bicubic"])
@pytest.mark.parametrize("channels", [None, 3])
def test_the_compiled_estimate_covers_what_the_compiled_warp_allocates(mode, channels):
    """The estimate under `jit` against XLA's own account of the compiled program: at least the
    output, the mask and the temporaries, and not more than twice them."""
    shape = (16, 16) if channels is None else (16, 16, channels)
    image, h = jnp.zeros(shape, jnp.float32), jnp.asarray(H, jnp.float32)
    out_shape = (384, 256)
    warp = jax.jit(lambda i, m: pj.warp_perspective(i, m, out_shape, mode=mode, return_mask=True))
    stats = warp.lower(image, h).compile().memory_analysis()
    real = stats.output_size_in_bytes + stats.temp_size_in_bytes
    estimate = _checks.warp_bytes(out_shape, (), channels or 1, mode, jnp.float32, traced=True)
    assert real <= estimate <= 2 * real, (real, estimate)


# ---------------------------------------------------------------------------------------------
# Valid inputs of every accepted kind keep working
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fn", sorted(CALLS))
def test_python_lists_and_integer_arrays_work(fn):
    as_lists = {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in CALLS[fn].items()}
    as_ints = {k: np.round(v * 10).astype(np.int32) if isinstance(v, np.ndarray) else v
               for k, v in CALLS[fn].items()}
    # (refine_corners compiles once per dtype: its integer images are refine's own tests')
    for kwargs in (as_lists,) if fn == "refine_corners" else (as_lists, as_ints):
        out = getattr(pj, fn)(**kwargs)
        leaves = [np.asarray(a, np.float64) for a in jax.tree.leaves(out)
                  if not isinstance(a, (bool, int))]
        assert all(np.isfinite(a).all() for a in leaves)


@pytest.mark.parametrize("fn", [fn for fn in CALLS if fn not in (
    "is_degenerate", "is_convex", "check_quad", "check_correspondences")])  # (flags only)
def test_float32_inputs_give_float32_outputs(fn):
    # with JAX's 64-bit mode on (as in these tests), a float64 constant anywhere inside would
    # promote the result (the default loss's did, and the refinement's loss with it)
    assert jax.config.jax_enable_x64
    as_float32 = {k: v.astype(np.float32) if isinstance(v, np.ndarray) else v
                  for k, v in CALLS[fn].items()}
    floats = [np.asarray(a).dtype for a in jax.tree.leaves(getattr(pj, fn)(**as_float32))
              if jnp.issubdtype(np.asarray(a).dtype, jnp.floating)]
    assert floats and all(d == np.float32 for d in floats), floats


@pytest.mark.parametrize("dtype", [jnp.float16, jnp.bfloat16, jnp.float32])
def test_low_precision_and_jax_arrays_work(dtype):
    q = jnp.asarray(QUAD, dtype)
    assert pj.square_to_quad(q).dtype == dtype
    assert pj.transform_points(jnp.asarray(H, dtype), q).dtype == dtype
    assert pj.warp_perspective(jnp.asarray(IMAGE, dtype), jnp.asarray(H, dtype),
                               (4, 4)).dtype == dtype


def test_checks_see_only_shapes_under_jit_and_vmap():
    quads = np.stack([QUAD, QUAD + 1])
    batched = jax.jit(jax.vmap(pj.square_to_quad))(quads)
    np.testing.assert_allclose(batched, pj.square_to_quad(quads), rtol=1e-12)
    warp = jax.jit(lambda q: pj.rectify(IMAGE, q, (4, 5)))
    assert jax.vmap(warp)(quads / 3).shape == (2, 4, 5)
    with pytest.raises(ValueError, match="`quad` must have shape"):
        jax.jit(pj.square_to_quad)(np.zeros((4, 3)))
    with pytest.raises(TypeError, match="`quad` must be a real"):
        jax.jit(pj.square_to_quad)(np.zeros((4, 2), bool))
    # a list holding tracers is an array like any other
    stacked = jax.jit(lambda a: pj.square_to_quad([[a, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]))
    assert np.isfinite(stacked(0.1)).all()


# ---------------------------------------------------------------------------------------------
# Fuzz: hostile values at every entry point
# ---------------------------------------------------------------------------------------------

def _shapes(draw_dims):
    return st.lists(st.integers(0, 5), min_size=0, max_size=4).map(tuple)


HOSTILE = st.one_of(
    st.sampled_from(NOT_ARRAYS + [True, 3, -2.5, math.nan, (), [], [[]], "4", 1j]),
    st.builds(lambda shape, dtype: np.zeros(shape, dtype), _shapes(None),
              st.sampled_from([np.float32, np.float64, np.int32, np.uint8, bool, np.complex64])),
    st.builds(lambda shape: np.ones(shape).tolist(), _shapes(None)),
    st.builds(np.float64, st.floats(-1e3, 1e3)),
)


@settings(max_examples=60, derandomize=True, deadline=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(fn=st.sampled_from(sorted(CALLS)), data=st.data())
def test_fuzz_hostile_values_give_named_errors_or_finite_results(fn, data):
    kwargs = dict(CALLS[fn])
    arg = data.draw(st.sampled_from(sorted(kwargs)), label="argument")
    kwargs[arg] = data.draw(HOSTILE, label="value")
    try:
        out = getattr(pj, fn)(**kwargs)
    except (TypeError, ValueError) as error:
        names = [arg] + (["src", "dst"] if fn == "homography_from_points" else [])
        assert any(re.search(rf"[`']{n}[`']", str(error)) for n in names), str(error)
        return
    leaves = [np.asarray(a) for a in jax.tree.leaves(out)]
    assert all(np.isfinite(a).all() for a in leaves if a.dtype != bool)
