"""Scaling of a sharded batch over 1, 2, 4 and 8 devices: `python bench/sharding.py [--quick]`.

One subprocess per device count (the count is fixed when JAX starts; here simulated CPU devices,
`jax_num_cpu_devices`). Each shards the batch over a `jax.make_mesh((n,), ("batch",))` mesh with
`NamedSharding(mesh, P("batch"))` and times, float32, median of repeated calls after compiling:

- `quad_to_quad` on B = 262,144 corner pairs;
- `warp_perspective` of B = 64 images, 128×128×3 -> 128×128, one homography each (vmapped, which
  works under both mesh axis types).

kornia (`get_perspective_transform`, `warp_perspective`) runs the same batches once, in this
process, as the reference. On this 2-core CPU the simulated devices share the same two cores, so
no speed-up is expected: the figures show the overhead of splitting, not a gain.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

DEVICE_COUNTS = (1, 2, 4, 8)
MARKER = "BENCH "


def _batches(quick: bool):
    rng = np.random.default_rng(0)
    b_quad, b_warp = (65_536, 16) if quick else (262_144, 64)
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    src = (square * 100 + rng.normal(0, 5, (b_quad, 4, 2))).astype(np.float32)
    dst = (square * 120 + 7 + rng.normal(0, 5, (b_quad, 4, 2))).astype(np.float32)
    images = rng.uniform(0, 1, (b_warp, 128, 128, 3)).astype(np.float32)
    corners = (square * 127 + rng.normal(0, 4, (b_warp, 4, 2))).astype(np.float32)
    return src, dst, images, corners


def _median_ms(fn, repeats: int) -> float:
    fn()  # compile / warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def worker(devices: int, quick: bool) -> dict:
    import jax

    jax.config.update("jax_num_cpu_devices", devices)
    jax.config.update("jax_platforms", "cpu")
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    import persp_jax as pj

    src, dst, images, corners = _batches(quick)
    mesh = jax.make_mesh((devices,), ("batch",))  # AxisType.Explicit, the default
    shard = NamedSharding(mesh, P("batch"))
    square = pj.template_corners((128, 128), np.float32)
    with jax.set_mesh(mesh):
        src_s, dst_s, img_s, corners_s = (jax.device_put(a, shard)
                                          for a in (src, dst, images, corners))
        quad = jax.jit(pj.quad_to_quad)
        homographies = jax.jit(jax.vmap(lambda c: pj.quad_to_quad(square, c)))(corners_s)
        warp = jax.jit(jax.vmap(lambda i, h: pj.warp_perspective(i, h, (128, 128))))
        repeats = 5 if quick else 15
        out = {
            "devices": jax.device_count(),
            "quad_to_quad_ms": _median_ms(lambda: quad(src_s, dst_s).block_until_ready(),
                                          repeats),
            "warp_ms": _median_ms(lambda: warp(img_s, homographies).block_until_ready(),
                                  max(3, repeats // 3)),
            "output_spec": str(jax.typeof(quad(src_s, dst_s)).sharding.spec),
        }
    return out


def _kornia(quick: bool) -> dict:
    import kornia
    import torch

    torch.set_num_threads(2)
    src, dst, images, corners = _batches(quick)
    s, d = torch.from_numpy(src), torch.from_numpy(dst)
    img = torch.from_numpy(images).permute(0, 3, 1, 2).contiguous()
    square = torch.tensor([[0, 0], [127, 0], [127, 127], [0, 127.0]]).expand(len(corners), 4, 2)
    h = kornia.geometry.get_perspective_transform(square, torch.from_numpy(corners))
    repeats = 3 if quick else 7
    return {
        "quad_to_quad_ms": _median_ms(lambda: kornia.geometry.get_perspective_transform(s, d),
                                      repeats),
        "warp_ms": _median_ms(lambda: kornia.geometry.warp_perspective(
            img, h, (128, 128), align_corners=True), repeats),
    }


def main(quick: bool) -> None:
    rows = []
    for n in DEVICE_COUNTS:
        cmd = [sys.executable, __file__, "--worker", str(n)] + (["--quick"] if quick else [])
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        lines = [line for line in proc.stdout.splitlines() if line.startswith(MARKER)]
        if proc.returncode or not lines:
            sys.exit(f"worker with {n} devices failed:\n{proc.stderr[-3000:]}")
        rows.append(json.loads(lines[-1][len(MARKER):]))
    ref = _kornia(quick)
    src, _, images, _ = _batches(quick)
    print(f"float32; quad_to_quad B={len(src)}, warp B={len(images)} x 128x128x3 -> 128x128; "
          "medians; simulated CPU devices share this machine's cores")
    print(f"{'devices':>7} {'quad_to_quad ms':>16} {'speed-up':>9} {'warp ms':>9} {'speed-up':>9}"
          f"  output sharding")
    base = rows[0]
    for r in rows:
        print(f"{r['devices']:>7} {r['quad_to_quad_ms']:>16.2f} "
              f"{base['quad_to_quad_ms'] / r['quad_to_quad_ms']:>8.2f}x {r['warp_ms']:>9.2f} "
              f"{base['warp_ms'] / r['warp_ms']:>8.2f}x  {r['output_spec']}")
    print(f"{'kornia':>7} {ref['quad_to_quad_ms']:>16.2f} {'':>9} {ref['warp_ms']:>9.2f}")
    print(f"kornia / persp_jax on 1 device: quad_to_quad "
          f"{ref['quad_to_quad_ms'] / base['quad_to_quad_ms']:.1f}x, "
          f"warp {ref['warp_ms'] / base['warp_ms']:.1f}x (kornia: torch CPU, 2 threads, BCHW)")


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    if "--worker" in sys.argv:
        n = int(sys.argv[sys.argv.index("--worker") + 1])
        print(MARKER + json.dumps(worker(n, quick)))
    else:
        main(quick)
