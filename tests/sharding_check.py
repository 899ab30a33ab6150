"""Run persp_jax on a batch sharded across 8 simulated CPU devices; print a JSON report.

Run by `tests/test_sharding.py` in a subprocess, because the device count is fixed when JAX
starts: `python tests/sharding_check.py [--skip-refine]`. Uses JAX's own machinery only: a
`jax.make_mesh` device mesh, `NamedSharding(mesh, P("batch"))` inputs, `jax.jit`, and
`jax.set_mesh` — under both mesh axis types, `AxisType.Explicit` (the default of `make_mesh`:
shardings are part of the array types) and `AxisType.Auto` (the compiler propagates them).

For every case the report says whether it ran, the largest difference from the single-device
result, the output's sharding, whether every leaf of the output is still split over the 8 devices
(one batch slice each, nothing gathered), and which collectives the compiled program contains.
"""

from __future__ import annotations

import json
import sys
import time
import traceback

import jax

jax.config.update("jax_num_cpu_devices", 8)
jax.config.update("jax_platforms", "cpu")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import AxisType, NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

import persp_jax as pj  # noqa: E402

DEVICES = 8
COLLECTIVES = ("all-gather", "all-to-all", "all-reduce", "collective-permute", "reduce-scatter")
MARKER = "SHARDING_REPORT "


# ---------------------------------------------------------------------------------------------
# inputs: float32, batch of 16 (two per device)
# ---------------------------------------------------------------------------------------------


def _inputs():
    rng = np.random.default_rng(0)
    b = 2 * DEVICES
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    src = (square * 60 + rng.normal(0, 4, (b, 4, 2))).astype(np.float32)
    dst = (square * 80 + 10 + rng.normal(0, 6, (b, 4, 2))).astype(np.float32)
    pts_src = rng.uniform(0, 100, (b, 10, 2)).astype(np.float32)
    pts_dst = (pts_src * 1.2 + 5 + rng.normal(0, 0.5, (b, 10, 2))).astype(np.float32)
    # smooth textured images, and templates cut from them at a known square
    yy, xx = np.mgrid[0:40, 0:40]
    base = (np.sin(xx / 3.0) + np.cos(yy / 4.0) + np.sin((xx + yy) / 5.0)) / 3
    images = np.stack([np.roll(base, (k % 5, k % 7), (0, 1)) for k in range(b)])
    images = np.stack([images, images**2], axis=-1).astype(np.float32)  # (b, 40, 40, 2)
    templates = images[:, 12:28, 12:28]
    true = np.array([[12, 12], [27, 12], [27, 27], [12, 27.0]])
    corners = (true + rng.normal(0, 0.7, (b, 4, 2))).astype(np.float32)
    homographies = np.asarray(jax.jit(pj.quad_to_quad)(src, dst))
    return dict(src=src, dst=dst, pts_src=pts_src, pts_dst=pts_dst, images=images,
                templates=templates, corners=corners, homographies=homographies)


def _refine(template, image, corners):
    return pj.refine_corners(template, image, corners, levels=1, max_steps=20)


def _cases(x):
    """name -> (function of the batch arrays, names of its arguments in `x`)."""
    warp = lambda img, h: pj.warp_perspective(img, h, (24, 24))  # noqa: E731
    return {
        "quad_to_quad": (pj.quad_to_quad, ("src", "dst")),
        "homography_from_points": (pj.homography_from_points, ("pts_src", "pts_dst")),
        "warp_perspective": (warp, ("images", "homographies")),
        "warp_perspective_vmap": (jax.vmap(warp), ("images", "homographies")),
        "refine_corners_vmap": (jax.vmap(_refine), ("templates", "images", "corners")),
    }


# ---------------------------------------------------------------------------------------------
# checks
# ---------------------------------------------------------------------------------------------


def _spec_of(leaf, axis_type) -> str:
    if axis_type == AxisType.Explicit:
        return str(jax.typeof(leaf).sharding.spec)
    return str(leaf.sharding.spec)


def _split_over_devices(leaf, mesh) -> bool:
    """Every device holds exactly its own batch slice: the leaf was not gathered or replicated."""
    expected = NamedSharding(mesh, P("batch"))
    shards = leaf.addressable_shards
    return (
        leaf.sharding.is_equivalent_to(expected, leaf.ndim)
        and len({s.device for s in shards}) == DEVICES
        and all(s.data.shape[0] == leaf.shape[0] // DEVICES for s in shards)
    )


def _run_case(fn, names, x, reference, mesh, axis_type, auto_axes: bool):
    sharding = NamedSharding(mesh, P("batch"))
    args = [jax.device_put(x[n], sharding) for n in names]
    if auto_axes:
        # Explicit axes switched to Auto for the call: the documented way to run code that does
        # not support sharding-in-types (here optimistix/lineax) inside an Explicit mesh.
        fn = jax.sharding.auto_axes(fn, out_sharding=P("batch"))
    with jax.set_mesh(mesh):
        compiled = jax.jit(fn).lower(*args).compile()  # compiled once, run and inspected
        out = compiled(*args)
        jax.block_until_ready(out)
    hlo = compiled.as_text()
    leaves = jax.tree.leaves(out)
    ref_leaves = jax.tree.leaves(reference)
    diffs = [float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
             for a, b in zip(leaves, ref_leaves, strict=True)]
    return {
        "ran": True,
        "max_abs_diff": max(diffs),
        "spec": _spec_of(leaves[0], axis_type),
        "split": all(_split_over_devices(leaf, mesh) for leaf in leaves),
        "collectives": sorted(c for c in COLLECTIVES if c in hlo),
    }


def main(skip_refine: bool = False) -> dict:
    assert jax.device_count() == DEVICES, jax.devices()
    x = _inputs()
    cases = _cases(x)
    if skip_refine:
        cases.pop("refine_corners_vmap")
    report = {"devices": jax.device_count(), "jax": jax.__version__, "cases": {},
              "single_device_seconds": {}}
    for name, (fn, names) in cases.items():
        start = time.perf_counter()
        reference = jax.jit(fn)(*[jnp.asarray(x[n]) for n in names])  # one device
        report["single_device_seconds"][name] = round(time.perf_counter() - start, 2)
        for axis_type in (AxisType.Explicit, AxisType.Auto):
            mesh = jax.make_mesh((DEVICES,), ("batch",), axis_types=(axis_type,))
            variants = [False, True] if axis_type == AxisType.Explicit else [False]
            for auto_axes in variants:
                if auto_axes and name != "refine_corners_vmap":
                    continue
                key = f"{name}/{axis_type.name}" + ("+auto_axes" if auto_axes else "")
                start = time.perf_counter()
                try:
                    result = _run_case(fn, names, x, reference, mesh, axis_type, auto_axes)
                except Exception as e:  # noqa: BLE001 - reported, the test decides
                    tb = traceback.extract_tb(e.__traceback__)
                    where = [f"{f.filename.split('site-packages/')[-1]}:{f.lineno} ({f.name})"
                             for f in tb if "persp_jax" in f.filename or "lineax" in f.filename]
                    where = where[:2] + where[-1:] if len(where) > 3 else where
                    result = {"ran": False, "error": f"{type(e).__name__}: {e}"[:600],
                              "where": where}
                result["seconds"] = round(time.perf_counter() - start, 2)
                report["cases"][key] = result
    return report


if __name__ == "__main__":
    print(MARKER + json.dumps(main(skip_refine="--skip-refine" in sys.argv)))
