"""The `persp-jax` command line and its image io: run in-process through `main(argv)` (so JAX
compiles each program once per test session), plus one run of the installed entry point.

The align and demo tests share one template size (96x192) and one image size (191x384, the size of
`skimage.data.page()`), so the refinement compiles once for all of them.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from PIL import Image
from skimage import data

from persp_jax import cli
from persp_jax import io as pio

TRUTH = "58,32 322,20 340,168 46,150"  # the demo's quad on the page (TL, TR, BR, BL)
TEMPLATE_SHAPE = (96, 192)


@pytest.fixture(autouse=True)
def _no_persistent_cache(monkeypatch):
    """The in-process runs must not turn on the persistent cache for the whole test session."""
    monkeypatch.setenv("PERSP_JAX_NO_CACHE", "1")


def _environment(**variables) -> dict[str, str]:
    """This process's environment for a subprocess of the CLI's, on the CPU, without the test
    session's compilation cache (`conftest.py`): the CLI's own cache is under test."""
    inherited = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    return {**inherited, "JAX_PLATFORMS": "cpu", **variables}


def _run(capsys, *argv):
    # As the `persp-jax` process runs: JAX's default float32 mode (the session enables x64).
    with jax.enable_x64(False):
        code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _assert_bad_input(code, err, directory):
    """Exit 2, exactly one line on stderr, no traceback, nothing written (no temp files either)."""
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("persp-jax: error: "), err
    assert "Traceback" not in err
    assert sorted(os.listdir(directory)) == ["inputs"], os.listdir(directory)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Input files: the page photograph in several forms, a template cut from it, a bad file."""
    d = tmp_path_factory.mktemp("cli")
    inputs = d / "inputs"
    inputs.mkdir()
    page = data.page()
    rgb = data.astronaut()[::4, ::4]  # 128x128x3
    paths = {
        "page": inputs / "page.png",
        "page_rgb": inputs / "page_rgb.jpg",
        "page_dim": inputs / "page_dim.png",
        "rgb": inputs / "astronaut.jpg",
        "rgba": inputs / "astronaut.png",
        "grey16": inputs / "page16.tif",
        "corrupt": inputs / "corrupt.png",
        "template": inputs / "template.png",
    }
    Image.fromarray(page).save(paths["page"])
    Image.fromarray(page).convert("RGB").save(paths["page_rgb"], quality=95)
    Image.fromarray((page * 0.9).astype(np.uint8)).save(paths["page_dim"])
    Image.fromarray(rgb).save(paths["rgb"], quality=95)
    Image.fromarray(rgb).convert("RGBA").save(paths["rgba"])
    Image.fromarray(page.astype(np.uint16) * 257).save(paths["grey16"])
    Image.fromarray(page[:6, :6]).save(inputs / "tiny.png")
    paths["corrupt"].write_bytes(b"\x89PNG\r\n\x1a\nthis is not really a png")
    template = cli._rectify(page.astype(np.float32) / 255, cli.parse_corners(TRUTH),
                            *TEMPLATE_SHAPE)
    pio.write_image(paths["template"], template)
    return paths


@pytest.fixture
def workdir(tmp_path, files):
    """An empty directory with a link to the inputs (so listdir shows what a run wrote)."""
    (tmp_path / "inputs").symlink_to(files["page"].parent)
    return tmp_path


# ---------------------------------------------------------------------------------------------
# Parsing
# ---------------------------------------------------------------------------------------------


def test_parse_corners():
    c = cli.parse_corners("1,2 3.5,4 -5,6e1 7,8")
    np.testing.assert_array_equal(c, [[1, 2], [3.5, 4], [-5, 60], [7, 8]])
    np.testing.assert_array_equal(cli.parse_corners(" 1,2; 3.5,4;-5,60 7,8 "), c)


@pytest.mark.parametrize("text", ["", "1,2 3,4 5,6", "1,2 3,4 5,6 7,8 9,10", "1,2 3,4 5,6 7",
                                  "1,2 3,4 5,6 7,8,9", "1,2 3,4 5,6 a,b", "1,2 3,4 5,6 nan,1",
                                  "1,2 3,4 5,6 inf,1", "1e39,1 2,2 3,3 4,4", "2e7,0 1,0 1,1 0,1"])
def test_parse_corners_malformed(text):
    with pytest.raises(cli.argparse.ArgumentTypeError):
        cli.parse_corners(text)


def test_parse_size():
    assert cli.parse_size("640x480") == (640, 480)
    assert cli.parse_size("2X3") == (2, 3)


@pytest.mark.parametrize("text", ["640", "640x", "x480", "1.5x3", "axb", "0x5", "5x1", "-4x4"])
def test_parse_size_bad(text):
    with pytest.raises(cli.argparse.ArgumentTypeError):
        cli.parse_size(text)


def test_infer_size_from_mean_edge_lengths():
    # a 100x50 rectangle between pixel centres spans 101x51 pixels
    assert cli.infer_size(np.array([[0, 0], [100, 0], [100, 50], [0, 50]], float)) == (101, 51)
    # trapezoid: top 80, bottom 120 -> width 101; sides both sqrt(20^2 + 60^2) -> height 64
    quad = np.array([[20, 0], [100, 0], [120, 60], [0, 60]], float)
    assert cli.infer_size(quad) == (101, round(np.hypot(20, 60)) + 1)


# ---------------------------------------------------------------------------------------------
# Image io
# ---------------------------------------------------------------------------------------------


def test_read_image_modes(files):
    grey = pio.read_image(files["page"])
    assert grey.shape == (191, 384) and grey.dtype == np.float32
    np.testing.assert_allclose(grey, data.page() / 255.0, atol=1e-7)
    np.testing.assert_allclose(pio.read_image(files["grey16"]), grey, atol=1e-6)
    assert pio.read_image(files["rgb"]).shape == (128, 128, 3)
    rgba = pio.read_image(files["rgba"])
    assert rgba.shape == (128, 128, 4) and np.all(rgba[..., 3] == 1)
    assert pio.to_grey(rgba).shape == (128, 128)


def test_read_image_palette_and_grey_alpha(tmp_path):
    rgb = data.astronaut()[::8, ::8]
    Image.fromarray(rgb).convert("P").save(tmp_path / "p.png")
    Image.fromarray(rgb).convert("LA").save(tmp_path / "la.png")
    assert pio.read_image(tmp_path / "p.png").shape == (64, 64, 3)
    assert pio.read_image(tmp_path / "la.png").shape == (64, 64, 4)


def test_write_image_round_trip(tmp_path):
    image = np.random.default_rng(0).uniform(size=(5, 7, 3)).astype(np.float32)
    pio.write_image(tmp_path / "x.png", image)
    np.testing.assert_allclose(pio.read_image(tmp_path / "x.png"), image, atol=0.5 / 255 + 1e-7)
    assert os.listdir(tmp_path) == ["x.png"]


def test_write_image_failure_leaves_nothing(tmp_path, monkeypatch):
    def broken_save(self, fp, *args, **kwargs):
        with open(fp, "wb") as f:
            f.write(b"half an image")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Image.Image, "save", broken_save)
    with pytest.raises(pio.InputError, match="No space left"):
        pio.write_image(tmp_path / "x.png", np.zeros((4, 4), np.float32))
    assert os.listdir(tmp_path) == []


# ---------------------------------------------------------------------------------------------
# rectify
# ---------------------------------------------------------------------------------------------


def test_rectify_axis_aligned_quad_is_a_crop(capsys, workdir, files):
    out = workdir / "crop.png"
    code, stdout, _ = _run(capsys, "rectify", files["page"], "--corners",
                           "10,20 109,20 109,69 10,69", "--size", "100x50", "-o", out)
    assert code == 0 and "100x50" in stdout
    np.testing.assert_array_equal(np.asarray(Image.open(out)), data.page()[20:70, 10:110])


@pytest.mark.parametrize("name, mode, channels", [("rgb", "RGB", 3), ("rgba", "RGBA", 4),
                                                  ("page", "L", None)])
def test_rectify_keeps_colour(capsys, workdir, files, name, mode, channels):
    out = workdir / "out.png"
    code, _, _ = _run(capsys, "rectify", files[name], "--corners", "20,10 100,15 110,100 10,90",
                      "-o", out)
    assert code == 0
    im = Image.open(out)
    assert im.mode == mode
    assert im.size == cli.infer_size(cli.parse_corners("20,10 100,15 110,100 10,90"))


def test_rectify_inferred_size_and_options(capsys, workdir, files):
    out = workdir / "page.jpg"
    code, stdout, _ = _run(capsys, "rectify", files["page_rgb"], "--corners", TRUTH, "-o", out,
                           "--mode", "bicubic", "--padding", "border")
    assert code == 0
    w, h = cli.infer_size(cli.parse_corners(TRUTH))
    assert Image.open(out).size == (w, h) and f"{w}x{h}" in stdout


CORNERS = "20,10 100,15 110,100 10,90"


@pytest.mark.parametrize("argv", [
    pytest.param(["inputs/missing.png", "--corners", CORNERS], id="missing-file"),
    pytest.param(["inputs/corrupt.png", "--corners", CORNERS], id="unreadable-file"),
    pytest.param(["inputs", "--corners", CORNERS], id="directory"),
    pytest.param(["inputs/page.png", "--corners", "20,10 100,15 110,100"], id="three-corners"),
    pytest.param(["inputs/page.png", "--corners", "20,10 100,15 110,100 x,90"], id="not-a-number"),
    pytest.param(["inputs/page.png", "--corners", "10,10 50,10 90,10 10,90"], id="collinear"),
    pytest.param(["inputs/page.png", "--corners", "10,10 10,10 90,90 10,90"], id="repeated"),
    pytest.param(["inputs/page.png", "--corners", "10,10 90,10 10,90 90,90"], id="bow-tie"),
    pytest.param(["inputs/page.png", "--corners", CORNERS, "--size", "0x10"], id="zero-size"),
    pytest.param(["inputs/page.png", "--corners", CORNERS, "--size", "10"], id="bad-size"),
    pytest.param(["inputs/page.png", "--corners", CORNERS, "--size", "99999x99999"],
                 id="huge-size"),
    pytest.param(["inputs/page.png", "--corners", "0,0 1e6,0 1e6,1e6 0,1e6"],
                 id="huge-inferred-size"),
    pytest.param(["inputs/page.png", "--corners", "0,0 1e-6,0 1e-6,1e-6 0,1e-6"],
                 id="sub-pixel-inferred-size"),
    pytest.param(["inputs/page.png", "--corners", CORNERS, "--mode", "lanczos"], id="bad-mode"),
    pytest.param(["inputs/page.png"], id="no-corners"),
    pytest.param(["inputs/page.png", "--corners", "1e39,1 2,2 3,3 4,4"], id="overflowing-corner"),
    pytest.param(["inputs/page.png", "--corners", "400,10 500,10 500,90 400,90"],
                 id="quad-outside-image"),
    pytest.param(["inputs/page.png", "--corners", CORNERS, "--size", "20000x20000"],
                 id="output-over-memory-limit"),
    pytest.param(["inputs/page.png", "--corners", CORNERS, "--max-memory", "100K"],
                 id="input-over-memory-limit"),
    pytest.param(["inputs/page.png", "--corners", CORNERS, "--max-memory", "lots"],
                 id="bad-memory-limit"),
])
def test_rectify_bad_input(capsys, workdir, monkeypatch, argv):
    monkeypatch.chdir(workdir)
    code, _, err = _run(capsys, "rectify", *argv, "-o", "out.png")
    _assert_bad_input(code, err, workdir)


@pytest.mark.parametrize("out", ["out.xyz", "no/such/dir/out.png", "inputs", "inputs/page.png"])
def test_rectify_bad_output(capsys, workdir, monkeypatch, out):
    monkeypatch.chdir(workdir)
    code, _, err = _run(capsys, "rectify", "inputs/page.png", "--corners", CORNERS, "-o", out)
    _assert_bad_input(code, err, workdir)


def test_help_and_version(capsys):
    assert _run(capsys, "--help")[0] == 0
    code, out, _ = _run(capsys, "--version")
    assert code == 0 and "persp-jax" in out
    code, _, err = _run(capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = _run(capsys, "frobnicate")
    assert code == 2 and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------------
# align and demo (one compiled refinement for all: same template and image sizes)
# ---------------------------------------------------------------------------------------------

START = "60,30 325,23 337,171 44,147"  # TRUTH moved by 2-3 px
LEVELS = ("--levels", str(cli.DEMO_LEVELS))  # the demo's options: one compilation for all


def test_align_skips_a_bad_image_and_writes_the_others(capsys, workdir, files):
    out = workdir / "results"
    code, stdout, err = _run(capsys, "align", files["template"], files["page"], files["corrupt"],
                             files["page_rgb"], files["page"], "--corners", START, "-o", out,
                             "--json", *LEVELS)
    assert code == 1  # one image failed
    assert "corrupt.png" in err and "Traceback" not in err
    records = json.loads(stdout)
    assert [r["image"] for r in records] == [str(files[k]) for k in
                                             ("page", "corrupt", "page_rgb", "page")]
    assert "error" in records[1]
    truth = cli.parse_corners(TRUTH)
    for r in records[:1] + records[2:]:
        assert r["success"], r
        assert np.abs(np.array(r["corners"]) - truth).max() < 0.3  # the jpeg one is lossy
        assert r["loss"] < r["initial_loss"]
        assert Image.open(r["rectified"]).size == TEMPLATE_SHAPE[::-1]
        overlay = np.asarray(Image.open(r["overlay"]))
        assert overlay.ndim == 3 and overlay.min() < 50  # the photograph, not a blank picture
        assert np.all(overlay == cli._AFTER, axis=-1).any()  # the refined quad is drawn
    # the two inputs called page.png get distinct outputs; nothing for the corrupt one
    assert sorted(os.listdir(out)) == ["page_0_overlay.png", "page_0_rectified.png",
                                       "page_1_overlay.png", "page_1_rectified.png",
                                       "page_rgb_overlay.png", "page_rgb_rectified.png"]
    assert Image.open(out / "page_0_rectified.png").size == TEMPLATE_SHAPE[::-1]


def test_align_text_output(capsys, workdir, files):
    code, stdout, _ = _run(capsys, "align", files["template"], files["page_dim"], "--corners",
                           START, "-o", workdir / "r", "--no-progress", *LEVELS)
    assert code == 0
    assert stdout.startswith(str(files["page_dim"])) and "steps" in stdout
    corners = cli.parse_corners(stdout.split(": ", 1)[1].split("  (")[0])
    assert np.abs(corners - cli.parse_corners(TRUTH)).max() < 0.1


@pytest.mark.parametrize("argv", [
    pytest.param(["inputs/missing.png", "inputs/page.png", "--corners", START], id="no-template"),
    pytest.param(["inputs/template.png", "inputs/corrupt.png", "--corners", START],
                 id="only-image-bad"),
    pytest.param(["inputs/template.png", "inputs/page.png", "--corners", "1,1 2,2 3,3 4,4"],
                 id="degenerate"),
    pytest.param(["inputs/template.png", "--corners", START], id="no-image"),
    pytest.param(["inputs/template.png", "inputs/page.png", "--corners", START, "--levels", "6"],
                 id="too-many-levels"),
    pytest.param(["inputs/tiny.png", "inputs/page.png", "--corners", START], id="tiny-template"),
    pytest.param(["inputs/tiny.png", "inputs/page.png", "inputs/page_dim.png", "--corners", START],
                 id="tiny-template-many-images"),
    pytest.param(["inputs/page.png", "inputs/page.png", "--corners", START, "--max-steps", "0"],
                 id="bad-max-steps"),
])
def test_align_bad_input(capsys, workdir, monkeypatch, argv):
    monkeypatch.chdir(workdir)
    code, _, err = _run(capsys, "align", *argv, "-o", "results")
    _assert_bad_input(code, err, workdir)


def test_demo_writes_pictures(capsys, tmp_path):
    out = tmp_path / "demo"
    code, stdout, _ = _run(capsys, "demo", "-o", out)
    assert code == 0, stdout
    assert sorted(os.listdir(out)) == ["demo.json", "overlay.png", "photo.png", "rectified.png",
                                       "template.png"]
    summary = json.loads((out / "demo.json").read_text())
    assert summary["corner_error_before_px"] > 1.0
    assert summary["corner_error_after_px"] < 0.05
    assert summary["success"]
    assert "corner error" in stdout


def test_demo_bad_output_dir(capsys, tmp_path):
    (tmp_path / "file").write_text("")
    code, _, err = _run(capsys, "demo", "-o", tmp_path / "file")
    assert code == 2 and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------------------------
# The installed entry point
# ---------------------------------------------------------------------------------------------


def test_installed_entry_point(workdir, files):
    # the script pip installed next to this interpreter (a venv need not be on PATH)
    beside = Path(sys.executable).with_name("persp-jax")
    exe = str(beside) if beside.exists() else shutil.which("persp-jax")
    assert exe, "the `persp-jax` entry point is not installed: pip install -e ."
    env = _environment()
    bad = subprocess.run([exe, "rectify", str(files["rgb"]), "--corners", "1,1 2,2 3,3 4,4", "-o",
                          str(workdir / "bad.png")], capture_output=True, text=True, env=env,
                         timeout=120)
    assert bad.returncode == 2
    assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr  # no JAX warnings either
    assert not (workdir / "bad.png").exists()


def test_runs_with_runtime_dependencies_only(workdir, files):
    """A fresh process rectifies an image without loading matplotlib, kornia, OpenCV or torch
    (`pip install -e .` does not install them)."""
    script = (
        "import sys; from persp_jax import cli; "
        f"code = cli.main(['rectify', {str(files['rgb'])!r}, '--corners', {CORNERS!r}, "
        f"'-o', {str(workdir / 'r.png')!r}]); "
        "print(sorted(m for m in ('matplotlib', 'kornia', 'cv2', 'torch') if m in sys.modules)); "
        "sys.exit(code)"
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=_environment(), timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "[]"
    assert Image.open(workdir / "r.png").mode == "RGB"


def test_readme_set_up_commands():
    """The README's two set-up commands, exactly as new users must type them."""
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    assert '\npip install -e ".[cli]" && persp-jax demo\n' in readme
    assert ('\npip install torch==2.13.0 && pip install -e ".[test]" && python -m pytest -q\n'
            in readme)


# ---------------------------------------------------------------------------------------------
# What the command line never loses: inputs, earlier outputs, valid JSON, one line
# ---------------------------------------------------------------------------------------------


def test_output_names_are_unique():
    names = cli.output_names(["a.png", "sub/a.png", "a_0.png", "b.jpg", "x/b.png", "c.png"])
    assert names == ["a_1", "a_2", "a_0", "b_0", "b_1", "c"]
    assert len(set(cli.output_names(["a.png", "a.jpg", "a_0.png", "a_1.png", "a_2.png"]))) == 5


def test_align_never_overwrites_an_input(capsys, workdir, monkeypatch, files):
    monkeypatch.chdir(workdir)
    shutil.copy(files["page"], workdir / "inputs_copy_rectified.png")
    (workdir / "inputs").unlink()  # listdir below: only what the run wrote
    before = sorted(os.listdir(workdir))
    code, _, err = _run(capsys, "align", files["template"], "inputs_copy_rectified.png",
                        "inputs_copy.png", "--corners", START, "-o", ".", *LEVELS)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "overwrite" in err, err
    assert sorted(os.listdir(workdir)) == before


def test_all_bad_align_says_one_line(capsys, workdir, monkeypatch):
    monkeypatch.chdir(workdir)
    code, _, err = _run(capsys, "align", "inputs/template.png", "inputs/corrupt.png",
                        "inputs/missing.png", "inputs", "--corners", START, "-o", "results")
    _assert_bad_input(code, err, workdir)
    assert "none of the 3 images could be aligned" in err


def test_json_is_strict():
    text = cli._json({"a": float("nan"), "b": [1.0, float("inf")], "c": "x"})
    assert json.loads(text, parse_constant=pytest.fail) == {"a": None, "b": [1.0, None], "c": "x"}


@pytest.mark.parametrize("argv", [["--sigma", "1e300"], ["--sigma", "nan"], ["--sigma", "-1"],
                                  ["--seed", "-1"], ["--seed", "x"]])
def test_demo_bad_options(capsys, tmp_path, argv):
    (tmp_path / "inputs").mkdir()
    code, _, err = _run(capsys, "demo", "-o", tmp_path / "demo", *argv)
    _assert_bad_input(code, err, tmp_path)


def test_cli_defaults_are_the_library_defaults(capsys):
    """Options the user does not give are left to `refine_corners`; its help says which."""
    import inspect

    from persp_jax import refine_corners

    defaults = inspect.signature(refine_corners).parameters
    _, out, _ = _run(capsys, "align", "--help")
    text = " ".join(out.split())
    assert f"(default: {defaults['max_steps'].default})" in text
    assert f"(default: {defaults['loss'].default})" in text
    args = cli.build_parser("align").parse_args(["align", "t.png", "i.png", "--corners", CORNERS])
    assert args.max_steps is None and args.loss is None  # not passed to the library
    assert args.robust is None and defaults["robust"].default == "auto"
    assert "(default: geman_mcclure)" in text  # what "auto" is for a loss named by a string
    parsed = cli.build_parser("align").parse_args(
        ["align", "t.png", "i.png", "--corners", CORNERS, "--robust", "none"])
    assert parsed.robust == "none"  # plain least squares: robust=None for the library


def test_overlay_shows_the_truth_and_keeps_the_legend_off_the_photo():
    photo = np.full((100, 200), 0.5, np.float32)
    quad = np.array([[20, 20], [180, 20], [180, 80], [20, 80]], float)
    overlay = cli.draw_overlay(photo, [("truth", quad, cli._TRUTH), ("refined", quad, cli._AFTER)],
                               wide=frozenset({"truth"}))
    scale = 4  # 768 / 200, rounded up
    assert overlay.shape[1] == 200 * scale and overlay.shape[0] > 100 * scale
    picture, band = overlay[: 100 * scale], overlay[100 * scale:]
    # the truth shows beside the refined quad drawn on top of it
    assert np.all(picture == cli._TRUTH, axis=-1).any()
    assert np.all(picture == cli._AFTER, axis=-1).any()
    # the legend is in the band below the photograph; the photograph's corner is untouched
    assert np.all(band == cli._TRUTH, axis=-1).any() and np.all(band == cli._AFTER, axis=-1).any()
    np.testing.assert_array_equal(picture[:15 * scale, :15 * scale], 128)


# ---------------------------------------------------------------------------------------------
# The process: start-up without JAX, signals, the compilation cache
# ---------------------------------------------------------------------------------------------

# `python -c` this, then the arguments: exactly what the `persp-jax` script runs
ENTRY = "import sys; from persp_jax.cli import main; sys.exit(main())"


def _start(*argv, env=None, **kwargs):
    env = _environment(**{"PERSP_JAX_NO_CACHE": "1", **(env or {})})
    return subprocess.Popen([sys.executable, "-c", ENTRY, *map(str, argv)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def _wait_for(predicate, proc, what, timeout=120.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert proc.poll() is None, f"the run ended ({proc.returncode}) before {what}"
        assert time.monotonic() < deadline, f"no {what} after {timeout} s"
        time.sleep(0.002)


def _assert_signal_exit(proc, code, word):
    """The exit status, and one line on stderr (besides a compile notice, if the run got so far)."""
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == code, (proc.returncode, err)
    lines = [line for line in err.strip().splitlines() if "compiling" not in line]
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[-1].startswith(f"persp-jax: {word}"), err


def test_version_and_help_do_not_import_jax():
    script = ("import sys; from persp_jax import cli; code = cli.main({argv}); "
              "print('loaded:', sorted(m for m in ('jax', 'numpy', 'PIL', 'skimage', 'tqdm') "
              "if m in sys.modules))")
    for argv in (["--version"], ["--help"]):
        run = subprocess.run([sys.executable, "-c", script.format(argv=argv)],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        assert run.stdout.strip().splitlines()[-1] == "loaded: []", run.stdout


def test_sigint_while_importing_jax(workdir, files):
    proc = _start("rectify", files["page"], "--corners", CORNERS, "-o", workdir / "out.png")

    def importing_jax():
        with open(f"/proc/{proc.pid}/maps") as f:
            return "jaxlib" in f.read()

    _wait_for(importing_jax, proc, "import of JAX")
    proc.send_signal(signal.SIGINT)
    _assert_signal_exit(proc, 130, "interrupted (SIGINT)")
    assert sorted(os.listdir(workdir)) == ["inputs"]


def test_sigint_while_compiling(tmp_path):
    proc = _start("demo", "-o", tmp_path / "demo")
    errors = []
    threading.Thread(target=lambda: errors.extend(iter(proc.stderr.readline, "")),
                     daemon=True).start()
    _wait_for(lambda: any("compiling" in e for e in errors), proc, "compile notice")
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    assert proc.returncode == 130
    assert "Traceback" not in "".join(errors) and len(errors) == 2, errors
    assert errors[-1].startswith("persp-jax: interrupted (SIGINT)")
    assert not (tmp_path / "demo").exists()


def test_sigterm_while_writing_leaves_no_file(workdir, files):
    out = workdir / "big.png"
    proc = _start("rectify", files["page"], "--corners", CORNERS, "--size", "4000x4000",
                  "-o", out)
    _wait_for(lambda: any(n.endswith(".tmp") for n in os.listdir(workdir)), proc,
              "temporary file")
    proc.send_signal(signal.SIGTERM)
    _assert_signal_exit(proc, 143, "terminated (SIGTERM)")
    assert sorted(os.listdir(workdir)) == ["inputs"]


def test_compilation_cache_keeps_the_warp(workdir, files, tmp_path):
    cache = tmp_path / "cache"
    argv = ("rectify", files["page"], "--corners", CORNERS, "-o", workdir / "out.png")
    proc = _start(*argv, env={"PERSP_JAX_NO_CACHE": "", "PERSP_JAX_CACHE_DIR": str(cache)})
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert any("rectify" in name for name in os.listdir(cache)), os.listdir(cache)
    # --no-cache: a run that compiles only the quad checks (its quad is outside the image)
    proc = _start("rectify", files["page"], "--corners", "400,10 500,10 500,90 400,90", "-o",
                  workdir / "out2.png", "--no-cache",
                  env={"PERSP_JAX_NO_CACHE": "", "PERSP_JAX_CACHE_DIR": str(tmp_path / "none")})
    assert proc.communicate(timeout=120) and proc.returncode == 2
    assert not (tmp_path / "none").exists()  # with the cache on, those programs are kept


def test_package_names_are_imported_on_first_use():
    """`import persp_jax` imports no submodule (nor JAX); each public name loads on first use."""
    script = ("import sys, persp_jax as pj; print('jax' in sys.modules); "
              "assert set(pj.__all__) == set(pj._LAZY), set(pj.__all__) ^ set(pj._LAZY); "
              "assert set(pj.__all__) <= set(dir(pj)); "
              "print(pj.quad_to_quad.__module__, 'jax' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False", "persp_jax.synthesis", "True"]
