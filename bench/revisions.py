"""Benchmark: the refinement of this checkout against an older revision of persp_jax, in one
process, timed alternately.

The revision's `persp_jax` is extracted with `git archive` into a temporary folder, renamed
`persp_jax_rev` (the package imports itself relatively) and imported beside this one. Cells as
`bench/refine.py`'s: a template cut from a photograph, the initial corners the true ones plus
Gaussian noise of σ px, default options but for `loss`, float32. Every round runs the same trials
through both versions, in alternating order, and records each version's median time per
refinement; the table gives the medians over the rounds, the median and quartiles of the
per-round ratios (a round's two versions ran seconds apart, so that ratio is the least disturbed
by other jobs), and the largest difference between the two versions' corners.

Run: python bench/revisions.py --rev 341faac [--rounds 12] [--trials 8]
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from refine import Trial, photographs  # noqa: E402

import persp_jax as pj  # noqa: E402


def import_revision(rev: str, folder: str):
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                          check=True, cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip()
    archive = subprocess.run(["git", "-C", root, "archive", rev, "persp_jax"], capture_output=True,
                             check=True).stdout
    subprocess.run(["tar", "-x", "-C", folder], input=archive, check=True)
    os.rename(os.path.join(folder, "persp_jax"), os.path.join(folder, "persp_jax_rev"))
    sys.path.insert(0, folder)
    return importlib.import_module("persp_jax_rev")


def time_calls(package, trials, options) -> tuple[float, list[np.ndarray]]:
    times, corners = [], []
    for trial in trials:
        t = time.perf_counter()
        r = package.refine_corners(trial.template, trial.image, trial.start, **options)
        corners.append(np.asarray(r.corners))  # blocks
        times.append(time.perf_counter() - t)
    return float(np.median(times)), corners


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rev", required=True, help="the git revision to compare against")
    parser.add_argument("--rounds", type=int, default=12)
    parser.add_argument("--trials", type=int, default=8, help="refinements per cell and round")
    parser.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--sigma", type=float, default=4.0)
    parser.add_argument("--losses", nargs="+", default=["ssd", "zncc"])
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as folder:
        old = import_revision(args.rev, folder)
        versions = {"this": pj, args.rev: old}
        rng = np.random.default_rng(0)
        images = photographs()
        cells = [(size, loss) for size in args.sizes for loss in args.losses]
        trials = {cell: [Trial(rng, images, cell[0], args.sigma, "clean")
                         for _ in range(args.trials)] for cell in cells}
        for cell in cells:  # compile
            for package in versions.values():
                time_calls(package, trials[cell][:1], {"loss": cell[1]})
        medians = {(cell, name): [] for cell in cells for name in versions}
        difference = dict.fromkeys(cells, 0.0)
        for k in range(args.rounds):
            for cell in cells:
                order = list(versions.items())
                if k % 2:
                    order.reverse()
                corners = {}
                for name, package in order:
                    t, corners[name] = time_calls(package, trials[cell], {"loss": cell[1]})
                    medians[(cell, name)].append(t)
                difference[cell] = max(difference[cell], max(
                    float(np.max(np.abs(a - b))) for a, b in zip(*corners.values(), strict=True)))

    print(f"# bench/revisions.py --rev {args.rev}: jax {jax.__version__} "
          f"({jax.default_backend()}), float32, σ = {args.sigma:g}, {args.rounds} rounds x "
          f"{args.trials} refinements, alternating")
    print(f"| size | loss | this ms | {args.rev} ms | per-round ratio this/{args.rev}: median "
          "(quartiles) | max corner diff px |")
    print("|---|---|---|---|---|---|")
    for cell in cells:
        new, ref = (np.asarray(medians[(cell, name)]) for name in versions)
        q1, q2, q3 = np.percentile(new / ref, [25, 50, 75])
        print(f"| {cell[0]} | {cell[1]} | {1e3 * np.median(new):.2f} | {1e3 * np.median(ref):.2f} "
              f"| {q2:.3f} ({q1:.3f}–{q3:.3f}) | {difference[cell]:.2e} |")


if __name__ == "__main__":
    main()
