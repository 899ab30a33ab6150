"""An mkdocs hook: `<!-- persp-jax ARGS --help -->` in a page becomes that command's help text.

The help comes from the checkout's command line itself, `persp_jax.cli.main([*ARGS, "--help"])`
run in the build's process (this repository first on the path), so the page always shows the
options the code has. Wrapped at 88 columns, the width of the page's code blocks.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_MARKER = re.compile(r"<!-- persp-jax ((?:[\w-]+ )*)--help -->")


def _help(args: str) -> str:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from persp_jax.cli import main

    out, columns = io.StringIO(), os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "90"  # argparse wraps at COLUMNS - 2
    try:
        with contextlib.redirect_stdout(out):
            status = main([*args.split(), "--help"])
    finally:
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    if status != 0:
        raise RuntimeError(f"persp-jax {args}--help exited with {status}")
    return out.getvalue().rstrip()


def on_page_markdown(markdown: str, page, **kwargs) -> str:
    return _MARKER.sub(lambda m: f"```text\n{_help(m.group(1))}\n```", markdown)
