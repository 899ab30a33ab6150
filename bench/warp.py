"""Benchmark: `warp_perspective` (bilinear, float32) against kornia and OpenCV, in one run.

Cases: a 512×512×3 image, a batch of 16 of them, and a 1920×1080×3 image. For each: the forward
warp (persp_jax jitted, kornia `warp_perspective` under `no_grad`, OpenCV `warpPerspective`, one
call per image), and value-and-gradient of a photometric loss w.r.t. the four corners (persp_jax
`jax.value_and_grad` through `quad_to_quad`; kornia forward + backward through
`get_perspective_transform` + `warp_perspective`). Steady state: compilation is excluded; medians
of repeated runs, wall clock and process CPU time, are printed with the ratios.

Run: `python bench/warp.py` (about two minutes on a 2-core CPU).
"""

from __future__ import annotations

import time

import cv2
import jax
import jax.numpy as jnp
import kornia
import numpy as np
import torch

import persp_jax as pj

torch.set_num_threads(2)
cv2.setNumThreads(2)

BUDGET_S = 1.5  # per measurement, after warm-up
MAX_REPEATS = 50
OURS_VG = "persp_jax value+grad (corners)"
KORNIA_FB = "kornia forward+backward (corners)"


def median_ms(fn, *args) -> tuple[float, float]:
    """Median wall-clock and median process CPU time (all threads) of one call, in ms.

    CPU time is printed too because this machine is shared: under contention the wall clock of a
    2-thread computation mostly measures the wait for a free core.
    """
    jax.block_until_ready(fn(*args))  # warm-up (and compilation)
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    repeats = int(np.clip(BUDGET_S / max(first, 1e-6), 5, MAX_REPEATS))
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def case(name: str, batch: int, height: int, width: int) -> list[tuple[str, tuple[float, float]]]:
    rng = np.random.default_rng(0)
    images = rng.random((batch, height, width, 3), dtype=np.float32)
    template = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]],
                        np.float32)
    shifts = rng.normal(0, 0.02 * min(height, width), (batch, 4, 2)).astype(np.float32)
    corners = template + shifts
    hs = np.array(pj.quad_to_quad(template, corners), np.float32)
    out_shape = (height, width)
    target = images[:, ::-1].copy()  # any fixed target image

    # persp_jax
    j_images, j_hs, j_corners, j_target = map(jnp.asarray, (images, hs, corners, target))
    fwd = jax.jit(lambda im, h: pj.warp_perspective(im, h, out_shape))

    @jax.jit
    def value_and_grad(corners, im, tgt):
        def loss(c):
            h = pj.quad_to_quad(template, c)
            return jnp.mean((pj.warp_perspective(im, h, out_shape) - tgt) ** 2)
        return jax.value_and_grad(loss)(corners)

    # kornia (BCHW)
    t_images = torch.from_numpy(images).permute(0, 3, 1, 2).contiguous()
    t_target = torch.from_numpy(target).permute(0, 3, 1, 2).contiguous()
    t_hs = torch.from_numpy(hs)
    t_template = torch.from_numpy(template)[None].expand(batch, 4, 2)

    def kornia_fwd():
        with torch.no_grad():
            return kornia.geometry.transform.warp_perspective(
                t_images, t_hs, out_shape, align_corners=True).numpy()

    def kornia_fwd_bwd():
        c = torch.from_numpy(corners).requires_grad_(True)
        h = kornia.geometry.transform.get_perspective_transform(t_template, c)
        out = kornia.geometry.transform.warp_perspective(t_images, h, out_shape, align_corners=True)
        loss = torch.mean((out - t_target) ** 2)
        loss.backward()
        return c.grad.numpy()

    def opencv_fwd():
        return [cv2.warpPerspective(images[b], hs[b], (width, height), flags=cv2.INTER_LINEAR)
                for b in range(batch)]

    squeeze = (lambda a: a[0]) if batch == 1 else (lambda a: a)
    results = [
        ("persp_jax forward", median_ms(fwd, squeeze(j_images), squeeze(j_hs))),
        ("kornia forward", median_ms(kornia_fwd)),
        ("OpenCV forward", median_ms(opencv_fwd)),
        (OURS_VG,
         median_ms(value_and_grad, squeeze(j_corners), squeeze(j_images), squeeze(j_target))),
        (KORNIA_FB, median_ms(kornia_fwd_bwd)),
    ]
    print(f"\n{name}{'':26s}   wall ms    cpu ms")
    for label, (wall, cpu) in results:
        print(f"  {label:36s} {wall:9.2f} {cpu:9.2f}")
    for clock, i in (("wall", 0), ("cpu", 1)):
        t = {label: times[i] for label, times in results}
        print(f"  ratios ({clock}): kornia/persp_jax forward "
              f"{t['kornia forward'] / t['persp_jax forward']:.2f}x, "
              f"persp_jax/OpenCV forward {t['persp_jax forward'] / t['OpenCV forward']:.2f}x, "
              f"kornia/persp_jax fwd+bwd {t[KORNIA_FB] / t[OURS_VG]:.2f}x")
    return results


def main() -> None:
    print(f"jax {jax.__version__} ({jax.default_backend()}), kornia {kornia.__version__}, "
          f"torch {torch.__version__}, OpenCV {cv2.__version__}; float32, bilinear, zeros")
    case("512x512x3, single image", 1, 512, 512)
    case("512x512x3, batch of 16", 16, 512, 512)
    case("1920x1080x3, single image", 1, 1080, 1920)


if __name__ == "__main__":
    main()
