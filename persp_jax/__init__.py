"""persp_jax: differentiable perspective transforms in JAX.

Closed-form homographies from four corner points, image warping through them, and photometric
corner refinement with optimistix. The unit square → quad map is the closed form of
G. A. Sitkarev, «Синтез матриц преобразования перспективы» (Synthesis of perspective
transformation matrices), Syktyvkar State University, Laboratory of Applied Mathematics and
Programming, with its misprints corrected; quad → quad is composed from it as
`square_to_quad(dst) @ adjugate(square_to_quad(src))` (Heckbert 1989).

Conventions: points are `(..., N, 2)` as `(x, y)`; homographies are `(..., 3, 3)` column-vector
matrices mapping source to destination; images are `(H, W)` or `(..., H, W, C)` (channels last)
with integer pixel centres.
"""

from __future__ import annotations

import ast
import importlib
from importlib import metadata as _metadata
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the public names; at run time each is imported on first use (`__getattr__`)
    from .dlt import check_correspondences as check_correspondences
    from .dlt import homography_from_points as homography_from_points
    from .levenberg_marquardt import (
        NormalEquationsLevenbergMarquardt as NormalEquationsLevenbergMarquardt,
    )
    from .losses import SSD as SSD
    from .losses import ZNCC as ZNCC
    from .losses import AbstractLoss as AbstractLoss
    from .losses import AbstractRobust as AbstractRobust
    from .losses import Charbonnier as Charbonnier
    from .losses import GemanMcClure as GemanMcClure
    from .losses import Huber as Huber
    from .losses import QuadraticZNCC as QuadraticZNCC
    from .losses import photometric_residuals as photometric_residuals
    from .pyramid import default_levels as default_levels
    from .pyramid import gaussian_pyramid as gaussian_pyramid
    from .pyramid import pyr_down as pyr_down
    from .ransac import RansacResult as RansacResult
    from .ransac import ransac_homography as ransac_homography
    from .refine import RefineResult as RefineResult
    from .refine import refine_corners as refine_corners
    from .sampling import sample as sample
    from .synthesis import adjugate as adjugate
    from .synthesis import check_quad as check_quad
    from .synthesis import get_perspective_transform as get_perspective_transform
    from .synthesis import is_convex as is_convex
    from .synthesis import is_degenerate as is_degenerate
    from .synthesis import paper_coefficients as paper_coefficients
    from .synthesis import paper_matrix as paper_matrix
    from .synthesis import quad_to_quad as quad_to_quad
    from .synthesis import quad_to_square as quad_to_square
    from .synthesis import square_to_quad as square_to_quad
    from .synthesis import template_corners as template_corners
    from .synthesis import transform_points as transform_points
    from .warp import rectify as rectify
    from .warp import warp_perspective as warp_perspective

try:
    __version__ = _metadata.version("persp_jax")
except _metadata.PackageNotFoundError:  # a source tree on the path, not installed
    __version__ = "0+unknown"

__all__ = [
    "SSD",
    "ZNCC",
    "AbstractLoss",
    "AbstractRobust",
    "Charbonnier",
    "GemanMcClure",
    "Huber",
    "NormalEquationsLevenbergMarquardt",
    "QuadraticZNCC",
    "RansacResult",
    "RefineResult",
    "adjugate",
    "check_correspondences",
    "check_quad",
    "default_levels",
    "gaussian_pyramid",
    "get_perspective_transform",
    "homography_from_points",
    "is_convex",
    "is_degenerate",
    "paper_coefficients",
    "paper_matrix",
    "photometric_residuals",
    "pyr_down",
    "quad_to_quad",
    "quad_to_square",
    "ransac_homography",
    "rectify",
    "refine_corners",
    "sample",
    "square_to_quad",
    "template_corners",
    "transform_points",
    "warp_perspective",
]



def _lazy_names() -> dict[str, str]:
    """Public name -> its submodule, read from the `TYPE_CHECKING` block above.

    `import persp_jax` thus does not import JAX (whose import is most of the package's), so the
    command line answers `--version` and `--help` at once, and a name is imported, with its
    submodule, when it is first used (PEP 562).
    """
    tree = ast.parse(Path(__file__).read_text(encoding="utf-8"))
    block = next(node for node in tree.body if isinstance(node, ast.If))
    return {alias.asname or alias.name: node.module
            for node in block.body if isinstance(node, ast.ImportFrom)
            for alias in node.names}


_LAZY = _lazy_names()


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # the next look-up does not come here
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
