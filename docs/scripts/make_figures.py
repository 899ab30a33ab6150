"""Write the documentation's figures into `docs/assets/figures/` (committed with the site's pages).

    python docs/scripts/make_figures.py          # write them
    python docs/scripts/make_figures.py --check  # exit 1 if a committed figure is out of date

Two sources, both committed in the repository, so this runs in a second or two on a CPU and
needs no JAX computation:

- pictures that the notebooks already drew: each is the first image output after a given
  heading of a notebook, copied byte for byte from the notebook's committed outputs (rerun the
  script after re-executing a notebook);
- the basin of convergence against OpenCV's ECC, drawn with matplotlib from the convergence table
  of `bench/RESULTS.md` (rerun the script after re-running `bench/refine.py`).

A figure is rewritten only when what it is made from has changed.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "assets" / "figures"

# name -> (notebook, heading the picture follows)
NOTEBOOK_FIGURES = {
    "unit_square_to_quad": ("01_paper_worked", "## 3. The unit square mapped to a quad"),
    "warp": ("02_differentiable_warping", "## 1. Warping a photograph"),
    "refinement_overlay": ("03_corner_refinement", "## Before and after"),
    "refinement_levels": ("03_corner_refinement", "## The solve, level by level"),
    "training_curve": ("04_homography_layer_training", "## Training"),
}
_EXTENSIONS = {"image/png": "png", "image/jpeg": "jpg"}


def notebook_figure(notebook: str, heading: str) -> tuple[bytes, str]:
    """The first image output after the markdown cell that starts with `heading`, and its file
    extension."""
    path = ROOT / "notebooks" / f"{notebook}.ipynb"
    cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
    starts = [i for i, c in enumerate(cells) if c["cell_type"] == "markdown"
              and "".join(c["source"]).splitlines()[:1] == [heading]]
    if not starts:
        raise LookupError(f"{path.name}: no markdown cell starts with {heading!r}")
    for cell in cells[starts[0] + 1:]:
        for output in cell.get("outputs", []):
            for mime, ext in _EXTENSIONS.items():
                if mime in output.get("data", {}):
                    return base64.b64decode(output["data"][mime]), ext
    raise LookupError(f"{path.name}: no image output after {heading!r}")


def convergence_table() -> list[dict]:
    """The rows of `bench/RESULTS.md`'s refinement convergence table."""
    rows = []
    text = (ROOT / "bench" / "RESULTS.md").read_text(encoding="utf-8")
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 10 and re.fullmatch(r"\d+", cells[0]):
            rows.append({"size": int(cells[0]), "variant": cells[1], "sigma": float(cells[2]),
                         "ours": float(cells[3]), "ecc": float(cells[4])})
    if not rows:
        raise LookupError("bench/RESULTS.md: no convergence table found")
    return rows


BASIN = "basin_of_convergence.png"


def basin_source() -> str:
    """What the basin figure is drawn from: the clean rows of the convergence table, as JSON."""
    return json.dumps([r for r in convergence_table() if r["variant"] == "clean"])


def basin_figure(source: str) -> bytes:
    """Convergence rate against the start's noise σ, persp_jax and ECC, clean images. `source`
    goes into the PNG's `Source` text field, so that `--check` compares data, not pixels (which
    differ between matplotlib versions)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = json.loads(source)
    sizes = sorted({r["size"] for r in rows})
    fig, axs = plt.subplots(1, len(sizes), figsize=(5 * len(sizes), 3.4), sharey=True,
                            squeeze=False)
    for ax, size in zip(axs[0], sizes, strict=True):
        sel = sorted((r for r in rows if r["size"] == size), key=lambda r: r["sigma"])
        sigma = [r["sigma"] for r in sel]
        ax.plot(sigma, [r["ours"] for r in sel], "o-", label="persp_jax refine_corners")
        ax.plot(sigma, [r["ecc"] for r in sel], "s--", label="OpenCV findTransformECC")
        ax.set_title(f"{size}-px template, clean image")
        ax.set_xlabel("start noise σ (px per corner coordinate)")
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
    axs[0, 0].set_ylabel("converged trials (%)")
    axs[0, 0].legend(loc="lower left")
    fig.suptitle("Basin of convergence (100 trials per point; converged: mean corner error < 1 px)",
                 fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None, "Source": source})
    plt.close(fig)
    return buf.getvalue()


def sources() -> dict[str, bytes | str]:
    """File name -> what the figure is made from: a notebook figure's own bytes, the basin
    figure's data."""
    out: dict[str, bytes | str] = {}
    for name, (notebook, heading) in NOTEBOOK_FIGURES.items():
        data, ext = notebook_figure(notebook, heading)
        out[f"{name}.{ext}"] = data
    out[BASIN] = basin_source()
    return out


def committed_source(name: str) -> bytes | str | None:
    """What the committed figure `name` was made from, or None if there is none."""
    path = OUT / name
    if not path.is_file():
        return None
    if name == BASIN:
        from PIL import Image

        with Image.open(path) as image:
            return image.text.get("Source")
    return path.read_bytes()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="only report figures whose sources changed since they were written")
    args = parser.parse_args(argv)
    stale = [name for name, source in sources().items() if committed_source(name) != source]
    if args.check:
        if stale:
            print(f"out of date: {', '.join(stale)}; run python docs/scripts/make_figures.py",
                  file=sys.stderr)
            return 1
        print("all figures up to date")
        return 0
    OUT.mkdir(parents=True, exist_ok=True)
    for name, source in sources().items():
        if name in stale:
            (OUT / name).write_bytes(basin_figure(source) if name == BASIN else source)
    print(f"written: {', '.join(stale) or 'none (all up to date)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
