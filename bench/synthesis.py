"""Benchmark: `quad_to_quad` (float32, batched) against kornia, OpenCV and a batched 8x8 solve.

    python bench/synthesis.py [--quick]

Times are medians of repeated calls after a warm-up (compile excluded), inputs already in each
library's own arrays. Then the float32 precision table: per family of quads (size, offset in px),
the max reprojection error of each float32 matrix, evaluated in float64, over that of the floor
(the exact matrix rounded to float32).
"""

from __future__ import annotations

import argparse
import os
import time

import cv2
import jax
import jax.numpy as jnp
import kornia
import numpy as np
import torch

import persp_jax as pj

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def random_quads(rng, n, size=100.0, offset=0.0, jitter=0.25):
    """Squares of `size` px with corners moved by up to `jitter·size`, `offset` px out."""
    q = (SQUARE + rng.uniform(-jitter, jitter, (n, 4, 2))) * size
    angle = rng.uniform(0, np.pi / 2, (n, 1))
    return q + offset * np.concatenate([np.cos(angle), np.sin(angle)], -1)[:, None, :]


def median_ms(f, *args, repeats: int) -> float:
    jax.block_until_ready(f(*args))  # warm-up: compile, caches
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def system_13(src, dst, xp=jnp):
    """The paper's 8x8 system (13) for `(..., 4, 2)` quads, as batched `xp` arrays."""
    u, v, x, y = src[..., 0], src[..., 1], dst[..., 0], dst[..., 1]
    zero, one = xp.zeros_like(u), xp.ones_like(u)
    rows_x = xp.stack([u, v, one, zero, zero, zero, -u * x, -v * x], -1)
    rows_y = xp.stack([zero, zero, zero, u, v, one, -u * y, -v * y], -1)
    return xp.concatenate([rows_x, rows_y], -2), xp.concatenate([x, y], -1)


@jax.jit
def solve_8x8(src, dst):
    a, b = system_13(src, dst)
    h = jnp.linalg.solve(a, b[..., None])[..., 0]
    return jnp.concatenate([h, jnp.ones_like(h[..., :1])], -1).reshape(h.shape[:-1] + (3, 3))


def opencv_loop(src, dst):
    return np.stack([cv2.getPerspectiveTransform(s, d) for s, d in zip(src, dst, strict=True)])


def timings(batches, quick: bool) -> None:
    rng = np.random.default_rng(0)
    ours = jax.jit(pj.quad_to_quad)
    kornia_fn = kornia.geometry.transform.get_perspective_transform
    print(f"{'B':>8} {'ours ms':>9} {'kornia ms':>10} {'OpenCV ms':>10} {'solve ms':>9}"
          f" {'kornia/ours':>12} {'OpenCV/ours':>12} {'solve/ours':>11}")
    for batch in batches:
        src = random_quads(rng, batch, 200.0, 100.0).astype(np.float32)
        dst = random_quads(rng, batch, 300.0, 50.0).astype(np.float32)
        repeats = max(3, min(300, int(2e6 / batch))) // (3 if quick else 1)
        s_j, d_j = jnp.asarray(src), jnp.asarray(dst)
        s_t, d_t = torch.from_numpy(src), torch.from_numpy(dst)
        t_ours = median_ms(ours, s_j, d_j, repeats=repeats)
        t_kornia = median_ms(lambda a, b: kornia_fn(a, b), s_t, d_t, repeats=repeats)
        t_solve = median_ms(solve_8x8, s_j, d_j, repeats=max(3, repeats // 4))
        if batch == 1:
            t_cv = median_ms(cv2.getPerspectiveTransform, src[0], dst[0], repeats=repeats)
        elif batch <= 1000:
            t_cv = median_ms(opencv_loop, src, dst, repeats=max(3, repeats // 10))
        else:
            t_cv = float("nan")  # a Python loop of 65536+ calls says nothing new
        print(f"{batch:>8} {t_ours:>9.4f} {t_kornia:>10.4f} {t_cv:>10.4f} {t_solve:>9.4f}"
              f" {t_kornia / t_ours:>12.1f} {t_cv / t_ours:>12.1f} {t_solve / t_ours:>11.1f}")
        if batch == 1:
            # what any jitted call costs here: the ceiling on a speed-up at B = 1
            t_floor = median_ms(jax.jit(lambda a, b: a + b), s_j, d_j, repeats=repeats)
            floor_line = (f"JAX per-call floor (a jitted `src + dst` at B = 1): {t_floor:.4f} ms;"
                          f" kornia/floor {t_kornia / t_floor:.1f}x")
    print(floor_line)


def exact_homography(src, dst):
    """The paper's §3 system (13) in float64 numpy, for `(n, 4, 2)` quads: rows
    `X = [u, v, 1, 0, 0, 0, -u x, -v x]·a`, `Y = [0, 0, 0, u, v, 1, -u y, -v y]·a` for
    `a = [a11, a21, a31, a12, a22, a32, a13, a23]`, solved on corners centred and scaled to unit
    size (Hartley), then mapped back and scaled so `H[2, 2] = 1`. The tests' reference too."""
    def normalise(p):
        centre = p.mean(-2)
        scale = np.abs(p - centre[:, None]).max((-2, -1))
        n = np.zeros((len(p), 3, 3))
        n[:, 0, 0] = n[:, 1, 1] = 1 / scale
        n[:, :2, 2] = -centre / scale[:, None]
        n[:, 2, 2] = 1
        return (p - centre[:, None]) / scale[:, None, None], n

    (uv, n_src), (xy, n_dst) = normalise(src), normalise(dst)
    a, b = system_13(uv, xy, xp=np)
    h = np.linalg.solve(a, b[..., None])[..., 0]
    t = np.concatenate([h, np.ones((len(h), 1))], -1).reshape(-1, 3, 3)
    h = np.linalg.inv(n_dst) @ t @ n_src
    return h / h[:, 2:, 2:]


def reprojection_error(h, src, dst):
    """Largest corner error, in float64; inf where `h` is not finite (the raw solve can fail)."""
    if not np.all(np.isfinite(h)):
        return float("inf")
    src = np.concatenate([src, np.ones(src.shape[:-1] + (1,))], -1).astype(np.float64)
    p = src @ np.swapaxes(np.asarray(h, np.float64), -1, -2)
    return np.abs(p[..., :2] / p[..., 2:] - dst).max()


def precision_table(n: int) -> None:
    rng = np.random.default_rng(1)
    ours_fn = jax.jit(pj.quad_to_quad)
    print(f"\nfloat32 precision, {n} quad pairs per family: max reprojection error / floor's")
    print(f"{'size px':>8} {'offset px':>10} {'floor px':>10} {'ours':>6} {'kornia':>7}"
          f" {'solve':>7}")
    for size in (1.0, 30.0, 1000.0, 4000.0):
        for offset in (0.0, 1e3, 1e4):
            src = random_quads(rng, n, size, offset).astype(np.float32)
            dst = random_quads(rng, n, size, offset).astype(np.float32)
            s64, d64 = src.astype(np.float64), dst.astype(np.float64)
            floor = reprojection_error(exact_homography(s64, d64).astype(np.float32), s64, d64)
            ours = reprojection_error(ours_fn(jnp.asarray(src), jnp.asarray(dst)), s64, d64)
            theirs = kornia.geometry.transform.get_perspective_transform(
                torch.from_numpy(src), torch.from_numpy(dst)).numpy()
            solve = solve_8x8(jnp.asarray(src), jnp.asarray(dst))
            print(f"{size:>8.0f} {offset:>10.0f} {floor:>10.2e} {ours / floor:>6.2f}"
                  f" {reprojection_error(theirs, s64, d64) / floor:>7.2f}"
                  f" {reprojection_error(solve, s64, d64) / floor:>7.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, B up to 65536")
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    print(f"jax {jax.__version__} ({jax.default_backend()}), kornia {kornia.__version__}, torch "
          f"{torch.__version__} ({torch.get_num_threads()} threads), OpenCV {cv2.__version__}")
    batches = [1, 1000, 65536] + ([] if args.quick else [1_000_000])
    timings(batches, args.quick)
    precision_table(100 if args.quick else 500)


if __name__ == "__main__":
    main()
