"""An mkdocs hook: `<!-- persp-jax ARGS --help -->` in a page becomes that command's help text.

The help is produced by running the checkout's command line (`python -m persp_jax.cli ARGS
--help`, with this repository first on the path) when the site is built, so the page always
shows the options the code has. The commands run in parallel, once per build.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
_MARKER = re.compile(r"<!-- persp-jax ((?:[\w-]+ )*)--help -->")


def _help(args: str) -> str:
    env = dict(os.environ, COLUMNS="90",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run([sys.executable, "-m", "persp_jax.cli", *args.split(), "--help"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"persp-jax {args}--help failed ({proc.returncode}): {proc.stderr}")
    return proc.stdout.rstrip()


def on_page_markdown(markdown: str, page, **kwargs) -> str:
    found = sorted(set(_MARKER.findall(markdown)))
    if not found:
        return markdown
    with ThreadPoolExecutor() as pool:
        helps = dict(zip(found, pool.map(_help, found), strict=True))
    return _MARKER.sub(lambda m: f"```text\n{helps[m.group(1)]}\n```", markdown)
