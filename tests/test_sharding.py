"""Batches sharded across 8 devices with JAX's own machinery (jax.sharding, NamedSharding).

The device count is fixed when JAX starts, and this process started it with one CPU device, so
the checks run in a subprocess (`tests/sharding_check.py`, 8 simulated CPU devices) that prints a
JSON report; each test here reads one case of it. A case passes when the sharded run equals the
single-device run, its output is still split over the 8 devices (one batch slice each: nothing
gathered to one device), and the compiled program moves no data between devices.
"""

import json
import pathlib
import subprocess
import sys

import pytest

SCRIPT = pathlib.Path(__file__).with_name("sharding_check.py")
MARKER = "SHARDING_REPORT "

# largest |sharded - single-device| (float32): the same arithmetic, but XLA may fuse the smaller
# per-device batch differently, so allow a few ulps
TOLERANCE = {
    "quad_to_quad": 1e-5,
    "homography_from_points": 1e-5,
    "warp_perspective": 1e-5,
    "warp_perspective_vmap": 1e-5,
    "refine_corners_vmap": 1e-4,  # pixels
}

WORKING = [
    "quad_to_quad/Explicit",
    "quad_to_quad/Auto",
    "homography_from_points/Explicit",
    "homography_from_points/Auto",
    "warp_perspective/Explicit",
    "warp_perspective/Auto",
    "warp_perspective_vmap/Explicit",
    "warp_perspective_vmap/Auto",
    "refine_corners_vmap/Explicit+auto_axes",
    "refine_corners_vmap/Auto",
]

KNOWN_BROKEN = {
    # optimistix 0.1.0 / lineax 0.1.1 compare operator structures that, under Explicit axes, carry
    # shardings that differ ("Incompatible linear operator structures"; cf. lineax#185). Use
    # jax.sharding.auto_axes around the vmapped refinement (the +auto_axes case).
    "refine_corners_vmap/Explicit": "lineax under Explicit sharding: use jax.sharding.auto_axes",
}


@pytest.fixture(scope="module")
def report():
    proc = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True,
                          timeout=600)
    lines = [line for line in proc.stdout.splitlines() if line.startswith(MARKER)]
    assert proc.returncode == 0 and lines, (proc.returncode, proc.stdout[-2000:],
                                             proc.stderr[-4000:])
    return json.loads(lines[-1][len(MARKER):])


def test_eight_devices(report):
    assert report["devices"] == 8
    assert set(report["cases"]) == set(WORKING) | set(KNOWN_BROKEN)


def _check(case: str, result: dict) -> None:
    assert result["ran"], result
    assert result["max_abs_diff"] <= TOLERANCE[case.split("/")[0]], result
    # older JAX (0.8.0) writes the spec as PartitionSpec(...), newer as P(...)
    assert result["spec"].startswith(("P('batch'", "PartitionSpec('batch'")), result
    assert result["split"], result
    # refine's vmapped while loops stop when every element has converged: one all-reduce of the
    # "still running" flag per iteration; the warp asks once whether every image of the batch is
    # finite (to take the sampler's NaN-guarded path only then): one all-reduce of one flag. No
    # data moved.
    allowed = {"all-reduce"} if case.startswith(("refine", "warp_perspective")) else set()
    assert set(result["collectives"]) <= allowed, result


@pytest.mark.parametrize("case", WORKING)
def test_sharded_equals_single_device_and_stays_sharded(report, case):
    _check(case, report["cases"][case])


@pytest.mark.parametrize(
    "case", [pytest.param(c, marks=pytest.mark.xfail(reason=why, strict=True))
             for c, why in KNOWN_BROKEN.items()])
def test_known_broken_under_explicit_axes(report, case):
    _check(case, report["cases"][case])
