"""Peak memory of `warp_perspective` per output pixel, against the estimate its size check uses.

Each configuration runs in a fresh subprocess: after a small warm-up warp, the growth of the peak
resident set (`ru_maxrss`) over one warp to n x n pixels, for two sizes n; the difference over the
difference in pixels removes the fixed cost (compilation, the runtime). Op by op ("eager") and
under `jax.jit`; for `jit` also XLA's own account of the compiled program (output + temporaries).
Prints bytes per output pixel, measured and estimated (`persp_jax._checks.warp_bytes`).

    python bench/warp_memory.py
"""

import subprocess
import sys

import numpy as np

CHILD = r"""
import resource, sys
import jax, jax.numpy as jnp, numpy as np
import persp_jax as pj
n, channels, mode, how = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
h = jnp.asarray([[1, 0.01, 2], [0.02, 1, 3], [1e-4, 2e-4, 1]], jnp.float32)
img = jnp.ones((64, 64, channels) if channels else (64, 64), jnp.float32)
def warp(i, m, size):
    return pj.warp_perspective(i, m, (size, size), mode=mode, return_mask=True)
if how == "jit":
    warp = jax.jit(warp, static_argnums=2)
jax.block_until_ready(warp(img, h, 32))
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
jax.block_until_ready(warp(img, h, n))
print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) * 1024)
"""


def rss_growth(n, channels, mode, how):
    out = subprocess.run([sys.executable, "-c", CHILD, str(n), str(channels), mode, how],
                         check=True, capture_output=True, text=True).stdout
    return int(out.split()[-1])


def main():
    import jax
    import jax.numpy as jnp

    import persp_jax as pj
    from persp_jax._checks import warp_bytes

    small, large = 1024, 3072
    print(f"{'mode':9} {'C':>2} {'how':5} {'measured B/px':>13} {'XLA B/px':>9} {'estimate':>9}")
    for how in ("eager", "jit"):
        for mode in ("nearest", "bilinear", "bicubic"):
            for channels in (0, 3):
                grown = rss_growth(large, channels, mode, how) - rss_growth(small, channels,
                                                                             mode, how)
                per_px = grown / (large**2 - small**2)
                xla = ""
                if how == "jit":
                    img = jnp.ones((64, 64, channels) if channels else (64, 64), jnp.float32)
                    f = jax.jit(lambda i, m, mode=mode: pj.warp_perspective(
                        i, m, (512, 512), mode=mode, return_mask=True))
                    stats = f.lower(img, jnp.eye(3, dtype=jnp.float32)).compile()
                    stats = stats.memory_analysis()
                    xla = f"{(stats.output_size_in_bytes + stats.temp_size_in_bytes) / 512**2:.1f}"
                est = warp_bytes((1, 1), (), max(channels, 1), mode, np.float32, how == "jit")
                print(f"{mode:9} {max(channels, 1):>2} {how:5} {per_px:13.1f} {xla:>9} {est:9.1f}")


if __name__ == "__main__":
    main()
