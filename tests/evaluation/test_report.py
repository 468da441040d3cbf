"""`deepmvs report`: the static HTML page, its assets, completeness against GT, headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
import urllib.parse
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from test_preview import build_tiny_workspace

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.core.workspace import Workspace, write_npz
from deepmvs_cli.evaluation.report import ReportOptions, build_report
from deepmvs_cli.evaluation.report_stats import THRESHOLDS, depth_completeness, plot_curves

CHROMIUM = Path("/usr/bin/chromium")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Workspace, Path]:
    return build_tiny_workspace(tmp_path_factory.mktemp("tiny_report"))


@pytest.fixture(scope="module")
def report(tiny) -> Path:
    ws, gt = tiny
    r = CliRunner().invoke(cli, ["report", "-w", str(ws.root), "--gt", str(gt)])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(ws.report_index_path)
    return ws.report_index_path


def test_report_page_is_self_contained(report, tiny):
    ws, _ = tiny
    page = report.read_text()
    assert "<style>" in page and "<script" not in page
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", page), "no network resources"
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert len(srcs) >= 3 * 3 + 2 + 1  # 3 views x (image, disparity, confidence), 2 cloud renders, the plot
    for s in srcs:
        assert not s.startswith("/") and ".." not in s
        p = report.parent / urllib.parse.unquote(s)
        assert p.is_file() and p.stat().st_size > 100, s
        assert cv2.imread(str(p)) is not None, s
    for href in re.findall(r'<a href="([^"]+)"', page):  # links to the workspace's own files
        assert (report.parent / urllib.parse.unquote(href)).resolve().is_file(), href
    for name in ("view_000.png", "view_001.png", "view_002.png"):
        assert name in page
    assert "neighbours (viewing direction)" in page  # from views.json (pose rule: no sparse points)
    assert "Completeness against ground truth" in page
    assert "features" in page and "sfm" in page  # timings from logs/sfm.json
    assert ws.log_path("report").is_file()


def test_report_numbers(tiny, tmp_path):
    src, gt = tiny
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(src.root, ws.root)
    res = build_report(ws, ReportOptions(gt_dir=gt, cloud=False))
    # the depth maps are the exact GT: everything is complete at 1 %
    assert res.completeness["at"]["1%"] == pytest.approx(1.0)
    assert res.completeness["scale"] == pytest.approx(1.0, abs=1e-4)
    assert not res.cloud_rendered
    page = ws.report_index_path.read_text()
    assert "Cloud rendering skipped" in page
    assert "Is the confidence honest?" in page and ws.report_asset_path("sparsification.png").is_file()


def test_completeness_scale_and_missing_predictions(tmp_path, tiny):
    ws_src, gt = tiny
    ws = Workspace(tmp_path / "ws")
    name = "view_000.png"
    with np.load(ws_src.depth_path(name)) as z:
        arrays = {k: z[k] for k in z.files}
    disp = arrays["disparity"].copy()
    disp *= 0.5  # depth twice the GT (an SfM model at another scale)
    disp[:, :40] = 0.0  # a quarter of the pixels without a prediction
    write_npz(ws.depth_path(name), **{**arrays, "disparity": disp})
    valid_gt = np.load(gt / f"{name}.npy") > 0
    expect = float((valid_gt[:, 40:]).sum() / valid_gt.sum())
    c = depth_completeness(ws, [name], gt, "median")
    assert c["scale"] == pytest.approx(0.5, rel=1e-4)
    assert c["at"]["1%"] == pytest.approx(expect, abs=1e-6)
    assert c["all"][-1] == pytest.approx(expect, abs=1e-6)  # missing pixels never count
    raw = depth_completeness(ws, [name], gt, "none")
    assert raw["at"]["10%"] == 0.0  # 100 % error everywhere without alignment
    assert len(raw["all"]) == len(THRESHOLDS) and raw["all"] == sorted(raw["all"])
    with pytest.raises(InputError, match="no GT depth"):
        depth_completeness(ws, [name], tmp_path, "median")
    # sparsification: confident on the answered pixels only -> the most confident half has no missing
    # answers and a far lower error than all pixels (whose missing quarter counts as 100 %)
    conf = np.where(disp > 0, 0.9, 0.1).astype(np.float32)
    write_npz(ws.depth_path(name), **{**arrays, "disparity": disp, "confidence": conf})
    sp = depth_completeness(ws, [name], gt, "median")["sparsification"]
    assert sp[4] < 0.5 * sp[-1] and sp[-1] == pytest.approx(1 - expect, abs=0.02)


def test_report_on_a_bare_workspace(tmp_path, tiny):
    """Only images and a model: the page still builds and says what is missing."""
    ws_src, _ = tiny
    ws = Workspace(tmp_path / "bare")
    shutil.copytree(ws_src.images_dir, ws.images_dir)
    shutil.copytree(ws_src.sparse_dir, ws.sparse_dir)
    res = build_report(ws)
    page = Path(res.path).read_text()
    assert res.num_views == 3 and not res.cloud_rendered
    assert "No fused cloud yet" in page and "no depth map" in page and "views.json" in page
    r = CliRunner().invoke(cli, ["report", "-w", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "does not exist" in r.output


def test_plot_curves_draws_something():
    img = plot_curves(
        [float(t) for t in THRESHOLDS], [("all", list(np.linspace(0, 1, len(THRESHOLDS))), (0, 0, 0), 3)]
    )
    assert img.shape == (440, 900, 3) and (img < 128).any()


@pytest.mark.skipif(
    not CHROMIUM.is_file(), reason="headless check needs /usr/bin/chromium (make test-deps installs it)"
)
def test_report_renders_in_headless_chromium(report, tmp_path):
    shot = tmp_path / "shot.png"
    cmd = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,2000",
        report.resolve().as_uri(),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, timeout=120, capture_output=True)
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[:2] == (2000, 1280)
    assert img.std() > 20
    non_bg = (np.abs(img.astype(int) - img[-1, -1].astype(int)).sum(axis=2) > 30).mean()
    assert non_bg > 0.08, f"the page looks blank ({100 * non_bg:.1f} % of pixels differ from the background)"
    # the dark header bar and the rendered images are there
    assert img[:40].mean() < 80


def test_report_says_which_given_poses_the_pose_check_corrected_or_found_off():
    from deepmvs_cli.evaluation.report import _pose_check_rows

    rows = dict(
        _pose_check_rows(
            {
                "b.png": {"corrected": True, "given_px": 4.03, "fitted_px": 0.22, "inliers": 59},
                "c.png": {"corrected": False, "given_px": 3.6, "fitted_px": 0.4, "inliers": 29},
            }
        )
    )
    assert "4.03 px, 59 inliers → 0.22 px" in rows["pose of b.png"]
    assert "misses by 3.6 px" in rows["pose of c.png"] and "kept" in rows["pose of c.png"]


def test_report_shows_the_cloud_fuse_wrote_wherever_o_put_it(tmp_path, tiny, monkeypatch):
    """`fuse -o X` (relative, outside the workspace): the fusion log records X's absolute path and
    the report shows X's point count and renders it; once X is gone, the page says so."""
    from deepmvs_cli.evaluation.preview import ply_element_counts
    from deepmvs_cli.evaluation.report_page import fmt_num

    ws_src, _ = tiny
    ws = Workspace(tmp_path / "ws")
    for d in (ws_src.images_dir, ws_src.sparse_dir, ws_src.depth_dir):
        shutil.copytree(d, ws.root / d.relative_to(ws_src.root))
    shutil.copy(ws_src.views_path, ws.views_path)
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    r = CliRunner().invoke(cli, ["fuse", "-w", str(ws.root), "-o", "cloud.ply", "--min-views", "1"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "elsewhere" / "cloud.ply"
    assert out.is_file() and not ws.fused_path.exists()
    n = ply_element_counts(out)["vertex"]
    assert n > 100
    log = ws.log_path("fuse").read_text()
    assert f'"output": "{out.resolve()}"' in log
    monkeypatch.chdir(tmp_path)  # the report is read from anywhere
    res = build_report(ws)
    page = Path(res.path).read_text()
    assert res.cloud_rendered and "No fused cloud yet" not in page
    assert re.search(rf'<div class="v">{re.escape(fmt_num(n))}</div><div class="k">fused points', page), page
    assert str(out.resolve()) in page
    assert list(ws.report_dir.rglob("cloud_0.jpg"))
    out.unlink()
    page = Path(build_report(ws).path).read_text()
    assert "which is no longer there" in page and str(out.resolve()) in page
