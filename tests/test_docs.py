"""The documentation site (`mkdocs.yml`, `docs/`): every public name has an API entry, every
notebook and API page is in the navigation, the figures are up to date, the pages speak of the
product alone, and the site builds with `mkdocs build --strict` (no broken link, no missing
reference) with every public name rendered.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import persp_jax

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
API = DOCS / "api"
MKDOCS_YML = (ROOT / "mkdocs.yml").read_text(encoding="utf-8")
_ENTRY = re.compile(r"^:::\s*(\S+)\s*$", re.MULTILINE)


def api_entries() -> dict[str, str]:
    """`::: target` entries of the API pages: target -> the page it is on."""
    entries = {}
    for page in sorted(API.glob("*.md")):
        for target in _ENTRY.findall(page.read_text(encoding="utf-8")):
            assert target not in entries, f"{target}: on {entries[target]} and {page.name}"
            entries[target] = page.name
    return entries


def test_every_public_name_has_an_api_entry():
    entries = api_entries()
    missing = [name for name in persp_jax.__all__ if f"persp_jax.{name}" not in entries]
    pages = ", ".join(sorted({p.name for p in API.glob("*.md")} - {"index.md"}))
    assert not missing, (
        f"public names without an API entry: {', '.join(missing)}. Add a line "
        f"`::: persp_jax.NAME` for each to the page of docs/api/ where it belongs ({pages}), "
        "or a new page there listed under 'API reference' in mkdocs.yml"
    )


def test_api_entries_are_public_names():
    # by the name users import, `persp_jax.NAME`, so a name moving between modules moves nothing
    public = {f"persp_jax.{name}" for name in persp_jax.__all__}
    stale = {target: page for target, page in api_entries().items() if target not in public}
    assert not stale, (
        f"API entries that are not `persp_jax.NAME` for a NAME in persp_jax.__all__: {stale}"
    )


def test_every_api_page_and_notebook_is_in_the_navigation():
    pages = [f"api/{p.name}" for p in sorted(API.glob("*.md"))]
    notebooks = [f"notebooks/{p.name}" for p in sorted((ROOT / "notebooks").glob("*.ipynb"))]
    assert len(notebooks) >= 4
    missing = [p for p in pages + notebooks if not re.search(rf"[\s:]{re.escape(p)}\s*$",
                                                             MKDOCS_YML, re.MULTILINE)]
    assert not missing, (
        f"not in the `nav:` of mkdocs.yml: {missing}; add a line `- Title: {missing[0]}` under "
        "'Notebooks' (notebooks) or 'API reference' (API pages)"
    )


def test_docs_notebooks_is_the_notebooks_folder():
    # the site renders the committed notebooks themselves, with their outputs: no copies
    assert (DOCS / "notebooks").resolve() == (ROOT / "notebooks").resolve()


def test_figures_are_up_to_date(capsys):
    spec = importlib.util.spec_from_file_location("make_figures",
                                                  DOCS / "scripts" / "make_figures.py")
    make_figures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_figures)
    assert make_figures.main(["--check"]) == 0, capsys.readouterr().err
    shown = set()
    for page in DOCS.rglob("*.md"):
        for target in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", page.read_text(encoding="utf-8")):
            assert (page.parent / target).is_file(), f"{page.name}: no file {target}"
            shown.add((page.parent / target).resolve())
    for name in make_figures.sources():
        path = DOCS / "assets" / "figures" / name
        assert path.is_file() and path.resolve() in shown, f"{name}: written but on no page"


def test_pages_speak_of_the_product_alone():
    forbidden = re.compile(r"shared/|DESIGN\.md|design notes?|\bissues?\b|\bhelpers?\b", re.I)
    found = []
    for page in [*DOCS.rglob("*.md"), ROOT / "mkdocs.yml"]:
        for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1):
            if forbidden.search(line):
                found.append(f"{page.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not found, "\n".join(found)


def test_site_builds_strict(tmp_path):
    site = tmp_path / "site"
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                           str(site)], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    # every public name rendered (mkdocstrings found it), where its entry is
    for target, page in api_entries().items():
        html = (site / "api" / Path(page).stem / "index.html").read_text(encoding="utf-8")
        assert f'id="{target}"' in html, f"{target} not rendered on api/{page}"
    for notebook in (ROOT / "notebooks").glob("*.ipynb"):
        assert (site / "notebooks" / notebook.stem / "index.html").is_file(), notebook.name
    # the rendered text (docstrings, notebooks, bench/RESULTS.md included) names no internal file
    internal = re.compile(r"shared/|DESIGN\.md|design notes?", re.I)
    found = []
    for page in site.rglob("*.html"):
        text = re.sub(r"<(style|script)\b.*?</\1>|<[^>]+>", " ",
                      page.read_text(encoding="utf-8"), flags=re.S)
        found += [f"{page.relative_to(site)}: ...{text[max(m.start() - 60, 0):m.end() + 20]}..."
                  for m in internal.finditer(text)]
    assert not found, "\n".join(found)


def test_docstring_lists_are_loosened():
    spec = importlib.util.spec_from_file_location("griffe_docs", DOCS / "hooks" / "griffe_docs.py")
    griffe_docs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(griffe_docs)
    text = ("**Arguments:**\n- `a`: one,\n  two.\n- `b`.\n**Returns:** x.\n\n```\n- kept\n```\n"
            "- `c`.")
    assert griffe_docs.loosen_lists(text) == (
        "**Arguments:**\n\n- `a`: one,\n  two.\n- `b`.\n\n**Returns:** x.\n\n```\n- kept\n```\n\n"
        "- `c`.")
