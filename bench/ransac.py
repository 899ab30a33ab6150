"""Robust homography estimation: `ransac_homography` against OpenCV and kornia on the same matches.

Real matches: SIFT (OpenCV) between skimage.data photographs and perspective warps of them with
known homographies, with a gain change and noise; the matcher's own outliers (Lowe's ratio 0.85).
Synthetic matches: uniform points in a 640x480 image, a random homography, Gaussian noise, uniform
outliers. Every method sees the same matches. A trial succeeds when the mean error of the
image rectangle's four corners is under 2 px. Ours is also compared with `USAC_MAGSAC` trial by
trial: the geometric mean of the ratio of the two errors, the standard error of its log, and the
fraction of trials where ours is lower. Times: medians over the trials, one pair at a time
(ours jitted and compiled; each trial's time the least of REPEATS calls, for every method but
kornia), and ours in a vmapped batch of BATCH pairs padded to one N (the least of REPEATS calls
after the one that compiles it, as for the single calls).
kornia runs on the first KORNIA_TRIALS trials of each setting only (it is slow).

    python bench/ransac.py            # full
    python bench/ransac.py --quick    # a smoke run
"""

import argparse
import os
import time

# torch's OpenMP threads otherwise spin after each of kornia's calls, and XLA's calls made in the
# next second or so ran 1.5-2x slower beside them
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import cv2  # noqa: E402
import jax  # noqa: E402
import kornia  # noqa: E402
import numpy as np  # noqa: E402
import skimage.data  # noqa: E402
import torch  # noqa: E402

import persp_jax as pj  # noqa: E402

BATCH = 32
# Each method's time for a trial is the least of this many calls on it: on this shared machine a
# single call's time drifted by 1.5x or more between minutes, and the least is the call's cost
REPEATS = 5
KORNIA_TRIALS = 4  # kornia takes 0.5-1.5 s a pair here: its figures are from the first 4
THRESHOLD = 3.0


def corner_error(h, h_true, shape):
    if h is None or not np.all(np.isfinite(h)) or not np.any(h):
        return np.inf
    c = np.array([[0, 0], [shape[1] - 1, 0], [shape[1] - 1, shape[0] - 1], [0, shape[0] - 1]],
                 np.float64)[None]
    a = cv2.perspectiveTransform(c, np.asarray(h, np.float64))[0]
    b = cv2.perspectiveTransform(c, h_true)[0]
    return float(np.linalg.norm(a - b, axis=1).mean())


def random_homography(rng, shape, strength):
    h, w = shape
    src = np.float32([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]])
    dst = (src + rng.uniform(-strength, strength, (4, 2)) * [w, h]).astype(np.float32)
    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def synthetic(rng, n, outliers, noise, shape=(480, 640)):
    h_true = random_homography(rng, shape, 0.15)
    src = rng.uniform([0, 0], [shape[1] - 1, shape[0] - 1], (n, 2))
    dst = cv2.perspectiveTransform(src[None], h_true)[0] + rng.normal(0, noise, (n, 2))
    k = int(round(outliers * n))
    dst[:k] = rng.uniform([0, 0], [shape[1] - 1, shape[0] - 1], (k, 2))
    return src.astype(np.float32), dst.astype(np.float32), h_true, shape


def real_pairs(rng, per_image, strengths):
    sift = cv2.SIFT_create(nfeatures=1500)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    names = ["astronaut", "camera", "coffee", "chelsea", "rocket", "brick"]
    pairs = []
    for name in names:
        img = getattr(skimage.data, name)()
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
        shape = gray.shape
        k1, d1 = sift.detectAndCompute(gray, None)
        for i in range(per_image):
            strength = strengths[i % len(strengths)]
            h_true = random_homography(rng, shape, strength)
            warped = cv2.warpPerspective(gray, h_true, (shape[1], shape[0]))
            gain = rng.uniform(0.7, 1.3)
            warped = warped * gain + rng.normal(0, 4, warped.shape)
            warped = np.clip(warped, 0, 255).astype(np.uint8)
            k2, d2 = sift.detectAndCompute(warped, None)
            good = [m for m, n in matcher.knnMatch(d1, d2, k=2) if m.distance < 0.85 * n.distance]
            src = np.float32([k1[m.queryIdx].pt for m in good])
            dst = np.float32([k2[m.trainIdx].pt for m in good])
            if len(src) < 8:
                continue
            pairs.append((src, dst, h_true, shape, f"{name}/{strength}"))
    return pairs


def outlier_ratio(src, dst, h_true):
    proj = cv2.perspectiveTransform(src[None].astype(np.float64), h_true)[0]
    return float(np.mean(np.linalg.norm(proj - dst, axis=1) > THRESHOLD))


# Each method returns its homography and the seconds its own call took (inputs prepared first).


def fastest(call, repeats=REPEATS):
    """`call()`'s result and the least of `repeats` timings of it (the same work each time)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = call()
        times.append(time.perf_counter() - t)
    return out, min(times)


def opencv(method):
    def run(src, dst, _):
        return fastest(lambda: cv2.findHomography(src, dst, method, THRESHOLD, maxIters=10000,
                                                  confidence=0.999)[0])
    return run


_KORNIA = kornia.geometry.ransac.RANSAC("homography", inl_th=THRESHOLD, max_iter=10)


def kornia_ransac(src, dst, _):
    s, d = torch.from_numpy(src), torch.from_numpy(dst)
    h, t = fastest(lambda: _KORNIA(s, d)[0], repeats=1)  # 10-50 ms a call: once is enough
    return h.numpy(), t


_OURS = jax.jit(lambda s, d, k, v: pj.ransac_homography(s, d, k, valid=v).homography)
_OURS_BATCH = jax.jit(
    jax.vmap(lambda s, d, k, v: pj.ransac_homography(s, d, k, valid=v).homography))


def pad(src, dst, n):
    valid = np.arange(n) < len(src)
    s = np.zeros((n, 2), np.float32)
    d = np.zeros((n, 2), np.float32)
    s[: len(src)], d[: len(dst)] = src, dst
    return s, d, valid


def ours_factory(n_pad):
    def run(src, dst, seed):
        s, d, v = (jax.device_put(x) for x in pad(src, dst, n_pad))
        key = jax.random.key(seed)
        h, t = fastest(lambda: jax.block_until_ready(_OURS(s, d, key, v)))
        return np.asarray(h), t
    return run


def batched_time(trials, n_pad):
    """Seconds per pair of ours vmapped over BATCH trials padded to n_pad (repeated to fill)."""
    padded = [pad(s, d, n_pad) for s, d, _, _ in trials]
    padded = (padded * -(-BATCH // len(padded)))[:BATCH]
    s, d, v = (np.stack(x) for x in zip(*padded, strict=True))
    keys = jax.random.split(jax.random.key(1), BATCH)
    jax.block_until_ready(_OURS_BATCH(s, d, keys, v))
    return fastest(lambda: jax.block_until_ready(_OURS_BATCH(s, d, keys, v)))[1] / BATCH


def evaluate(trials, n_pad, label, rows):
    """trials: list of (src, dst, h_true, shape). Prints one line per method."""
    methods = {"ours": ours_factory(n_pad), "cv RANSAC": opencv(cv2.RANSAC),
               "cv MAGSAC": opencv(cv2.USAC_MAGSAC), "cv ACCURATE": opencv(cv2.USAC_ACCURATE),
               "kornia": kornia_ransac}
    methods["ours"](*trials[0][:2], 0)  # compile
    errors = {m: [] for m in methods}
    times = {m: [] for m in methods}
    # one method at a time over the trials, kornia last: torch's and OpenCV's idle worker threads
    # slowed the XLA calls made right after theirs by 3-5x when calls were interleaved
    for m, fn in methods.items():
        for i, (src, dst, h_true, shape) in enumerate(trials[: KORNIA_TRIALS if m == "kornia"
                                                              else None]):
            h, t = fn(src, dst, i)
            errors[m].append(corner_error(h, h_true, shape))
            times[m].append(t)
        if m == "ours":
            batch_t = batched_time(trials, n_pad)
    cv_ms = np.median(times["cv RANSAC"]) * 1e3
    for m in methods:
        e = np.array(errors[m])
        t_ms = np.median(times[m]) * 1e3
        extra = ""
        if m == "ours":
            # paired over the same trials: medians of a few dozen trials differ by several %
            # by chance, the per-trial ratio much less
            magsac = np.array(errors["cv MAGSAC"])
            both = np.isfinite(e) & np.isfinite(magsac) & (magsac > 0)
            log_ratio = np.log(e[both] / magsac[both])
            spread = log_ratio.std() / np.sqrt(max(len(log_ratio) - 1, 1))
            extra = (f"  batched {batch_t * 1e3:7.3f} ms/pair  err/MAGSAC "
                     f"{np.exp(log_ratio.mean()):5.3f} (±{spread:.3f} in log) "
                     f"lower in {np.mean(e[both] < magsac[both]):4.2f}")
        print(f"{label:28s} {m:12s} success {np.mean(e < 2):5.2f}  median err "
              f"{np.median(e):8.3f} px  single {t_ms:7.3f} ms ({t_ms / cv_ms:5.2f}x cv RANSAC)"
              + extra, flush=True)
        rows.append((label, m, float(np.mean(e < 2)), float(np.median(e)), t_ms))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--trials", type=int, default=20)
    args = parser.parse_args()
    trials = 4 if args.quick else args.trials
    torch.set_num_threads(1)  # idle torch/OpenCV threads spinning beside XLA's slowed ours 3-5x
    cv2.setNumThreads(1)
    print(f"jax {jax.__version__} ({jax.default_backend()}), kornia {kornia.__version__}, "
          f"torch {torch.__version__}, OpenCV {cv2.__version__}; threshold {THRESHOLD} px")
    rng = np.random.default_rng(0)
    rows = []

    pairs = real_pairs(rng, 2 if args.quick else 6, (0.05, 0.12, 0.2))
    ratios = np.array([outlier_ratio(s, d, h) for s, d, h, _, _ in pairs])
    counts = np.array([len(s) for s, *_ in pairs])
    print(f"real: {len(pairs)} pairs, {counts.min()}-{counts.max()} matches, outlier ratio "
          f"{ratios.min():.2f}-{ratios.max():.2f}")
    n_pad = int(2 ** np.ceil(np.log2(counts.max())))
    for lo, hi in ((0.0, 0.3), (0.3, 0.5), (0.5, 0.8)):
        sel = [p[:4] for p, r in zip(pairs, ratios, strict=True) if lo <= r < hi]
        if sel:
            evaluate(sel, n_pad, f"real {lo:.1f}-{hi:.1f} out ({len(sel)})", rows)

    settings = [(300, o, 1.0) for o in (0.1, 0.3, 0.5, 0.7, 0.8, 0.9)]
    settings += [(100, 0.5, 1.0), (1000, 0.5, 1.0), (2000, 0.5, 1.0), (300, 0.5, 0.5),
                 (300, 0.5, 2.0)]
    if args.quick:
        settings = settings[:3]
    for n, o, noise in settings:
        sel = [synthetic(rng, n, o, noise) for _ in range(trials)]
        evaluate(sel, n, f"syn N={n} out={o:.1f} noise={noise}", rows)


if __name__ == "__main__":
    main()
