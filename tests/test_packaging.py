"""Packaging: what `import persp_jax` needs is declared, and it imports nothing else."""

import ast
import importlib.metadata
import json
import pathlib
import subprocess
import sys
import tomllib

import persp_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
# Modules of the command line only: their third-party imports belong to the `cli` extra.
CLI_MODULES = {"cli.py", "io.py"}
CLI_PACKAGES = {"PIL": "pillow", "skimage": "scikit-image", "tqdm": "tqdm"}


def _requirement_name(requirement: str) -> str:
    for stop in "<>=!~[; ":
        requirement = requirement.split(stop)[0]
    return requirement.lower().replace("_", "-")


def _third_party_imports(path: pathlib.Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module.split(".")[0])
    return {n for n in names if n not in sys.stdlib_module_names and n != "persp_jax"}


def test_import_does_not_load_the_cli_extra():
    code = ("import json, sys; import persp_jax; "
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=ROOT)
    loaded = set(json.loads(out.stdout))
    assert not loaded & set(CLI_PACKAGES), loaded & set(CLI_PACKAGES)


def test_runtime_dependencies_are_the_library_imports():
    declared = {_requirement_name(r) for r in PYPROJECT["project"]["dependencies"]}
    library = set().union(*(_third_party_imports(p) for p in (ROOT / "persp_jax").glob("*.py")
                            if p.name not in CLI_MODULES))
    assert declared == library


def test_cli_extra_declares_the_cli_imports():
    cli = set().union(*(_third_party_imports(ROOT / "persp_jax" / m) for m in CLI_MODULES))
    declared = {_requirement_name(r) for r in PYPROJECT["project"]["optional-dependencies"]["cli"]}
    runtime = {_requirement_name(r) for r in PYPROJECT["project"]["dependencies"]}
    assert {CLI_PACKAGES.get(m, m) for m in cli} <= declared | runtime
    assert declared == set(CLI_PACKAGES.values())


def test_test_and_notebook_extras_include_the_cli_extra():
    extras = PYPROJECT["project"]["optional-dependencies"]
    for name in ("test", "notebooks"):
        assert "persp_jax[cli]" in extras[name], name
    assert "beartype" in {_requirement_name(r) for r in extras["test"]}
    assert "nbconvert" in {_requirement_name(r) for r in extras["notebooks"]}


def test_version_comes_from_the_metadata():
    assert "version" not in PYPROJECT["project"].get("dynamic", [])
    assert persp_jax.__version__ == importlib.metadata.version("persp_jax")
    assert persp_jax.__version__ == PYPROJECT["project"]["version"]
