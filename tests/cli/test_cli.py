"""CLI behaviour: error paths (one line, exit code, nothing damaged) and stdout hygiene."""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from helpers import one_error_line


def _run(*args, input=None):
    return CliRunner().invoke(cli, list(args), input=input)


_one_error_line = one_error_line


def test_missing_workspace(tmp_path):
    res = _run("select", "-w", str(tmp_path / "nope"))
    _one_error_line(res, 2, "does not exist")
    assert not (tmp_path / "nope").exists()


def test_depth_before_select(posed_ws):
    _one_error_line(_run("depth", "--all", "-w", str(posed_ws.root)), 2, "deepmvs select")


def test_sfm_missing_and_empty_folder(tmp_path):
    _one_error_line(_run("sfm", str(tmp_path / "none"), "-w", str(tmp_path / "ws")), 2, "none")
    (tmp_path / "empty").mkdir()
    _one_error_line(_run("sfm", str(tmp_path / "empty"), "-w", str(tmp_path / "ws")), 2, "empty")
    assert not (tmp_path / "ws" / "sparse").exists()


def test_sfm_corrupt_images(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    (d / "a.jpg").write_bytes(b"not a jpeg")
    cv2.imwrite(str(d / "b.png"), np.zeros((40, 40, 3), np.uint8))
    res = _run("sfm", str(d), "-w", str(tmp_path / "ws"))
    assert res.exit_code == 2
    assert "a.jpg" in res.stderr


def test_bad_ref_and_range_error(posed_ws):
    assert _run("select", "-w", str(posed_ws.root)).exit_code == 0
    _one_error_line(_run("depth", "--ref", "42", "-w", str(posed_ws.root)), 2, "--ref '42'")
    _one_error_line(_run("depth", "-w", str(posed_ws.root)), 2, "--ref")
    # the posed workspace has no sparse points: the range comes from the images' own matches, with a
    # warning
    res = _run("depth", "--ref", "a.png", "-w", str(posed_ws.root), "--num-disparities", "16")
    assert res.exit_code == 0, res.output
    err = " ".join(res.stderr.split())
    assert "SIFT matches with the neighbours" in err and "--max-disparity" in err
    assert posed_ws.depth_path("a.png").exists()


def test_pose_fallback_then_depth_with_override_and_stdin_refs(posed_ws):
    res = _run("select", "-w", str(posed_ws.root), "--json")
    doc = json.loads(res.stdout)
    assert all(v["neighbor_rule"] == "viewing_direction" and v["neighbors"] for v in doc["views"])
    res = _run(
        "depth",
        "--ref",
        "-",
        "-w",
        str(posed_ws.root),
        "--max-disparity",
        "0.6",
        "--image-height",
        "0",
        "--num-disparities",
        "48",
        input="1\nb.png\n",
    )
    assert res.exit_code == 0, res.output
    assert res.stdout.split() == [str(posed_ws.depth_path("a.png")), str(posed_ws.depth_path("b.png"))]
    z = np.load(posed_ws.depth_path("a.png"))
    inner = z["disparity"][20:-20, 20:-20]
    assert np.median(np.abs(inner - 1 / 3.0)) < 0.6 / 47  # within a plane step of the truth


def test_staged_commands_chain(posed_ws):
    ws = str(posed_ws.root)
    assert _run("select", "-w", ws).exit_code == 0
    common = [
        "--ref",
        "a.png",
        "-w",
        ws,
        "--max-disparity",
        "0.6",
        "--image-height",
        "0",
        "--num-disparities",
        "32",
    ]
    _one_error_line(_run("refine", *common), 2, "deepmvs infer")
    for step in ("sweep", "infer", "refine"):
        res = _run(step, *common)
        assert res.exit_code == 0, (step, res.output)
    assert posed_ws.sweep_path("a.png").exists() and posed_ws.probs_path("a.png").exists()
    z = np.load(posed_ws.depth_path("a.png"))
    staged = z["disparity"][20:-20, 20:-20]
    assert np.median(np.abs(staged - 1 / 3.0)) < 0.6 / 31
    # the default network on the stored sweep's volumes answers as `depth` does on the fly (its
    # evidence comes from the warped volumes there: within float rounding of the OpenCV kernel)
    assert _run("depth", *common, "--overwrite").exit_code == 0
    direct = np.load(posed_ws.depth_path("a.png"))["disparity"][20:-20, 20:-20]
    assert np.median(np.abs(staged - direct)) < 0.6 / 31 / 4


def test_stdout_is_data_only(posed_ws):
    env = {**os.environ, "DEEPMVS_WORKSPACE": str(posed_ws.root)}
    p = subprocess.run(
        [sys.executable, "-m", "deepmvs_cli", "select"], capture_output=True, text=True, env=env
    )
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == str(posed_ws.views_path)
    p = subprocess.run(
        [sys.executable, "-m", "deepmvs_cli", "depth", "--ref", "nope"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert p.returncode == 2 and p.stdout == "" and "error:" in p.stderr


def test_max_megapixels_caps_the_map_and_an_explicit_image_height_wins(posed_ws):
    """`--max-megapixels` sizes the maps (160 x 120 images: 0.005 MP gives 81 x 61); `--image-height`,
    given, wins; a cap below 16 x 16 pixels is one error line."""
    ws = str(posed_ws.root)
    assert _run("select", "-w", ws).exit_code == 0
    common = ["--ref", "a.png", "-w", ws, "--max-disparity", "0.6", "--num-disparities", "8", "--overwrite"]
    res = _run("depth", *common, "--max-megapixels", "0.005")
    assert res.exit_code == 0, res.output
    assert np.load(posed_ws.depth_path("a.png"))["disparity"].shape == (61, 81)
    res = _run("depth", *common, "--max-megapixels", "0.005", "--image-height", "60")
    assert res.exit_code == 0, res.output
    assert np.load(posed_ws.depth_path("a.png"))["disparity"].shape == (60, 80)
    res = _run("depth", *common)  # the default cap is above 160 x 120: the images' size
    assert res.exit_code == 0, res.output
    assert np.load(posed_ws.depth_path("a.png"))["disparity"].shape == (120, 160)
    _one_error_line(
        _run("depth", *common, "--max-megapixels", "0.0001"), 2, "--max-megapixels 0.0001 is too small"
    )
