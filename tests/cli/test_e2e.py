"""End to end through the CLI on a synthetic scene: sfm -> select -> depth -> fuse, against GT."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import evaluate_against_synth

pytestmark = pytest.mark.slow


def _ok(result):
    assert result.exit_code == 0, result.output + (result.stderr if hasattr(result, "stderr") else "")
    return result


@pytest.fixture(scope="module")
def e2e(synth_scene, tmp_path_factory):
    ws = tmp_path_factory.mktemp("ws")
    r = CliRunner()
    _ok(
        r.invoke(
            cli,
            [
                "sfm",
                str(synth_scene / "images"),
                "-w",
                str(ws),
                "--camera-model",
                "PINHOLE",
                "--single-camera",
            ],
        )
    )
    sel = _ok(r.invoke(cli, ["select", "-w", str(ws), "--json"]))
    dep = _ok(r.invoke(cli, ["depth", "--all", "-w", str(ws), "--image-height", "240", "--json"]))
    fus = _ok(r.invoke(cli, ["fuse", "-w", str(ws), "-o", str(ws / "cloud.ply")]))
    return ws, json.loads(sel.stdout), json.loads(dep.stdout), fus.stdout


def test_every_view_gets_neighbours_and_a_range(e2e):
    _, views, _, _ = e2e
    assert len(views["views"]) == 6
    for v in views["views"]:
        assert v["neighbor_rule"] == "shared_points" and len(v["neighbors"]) >= 3
        assert v["max_disparity"] > 0


def test_depth_outputs_follow_the_format(e2e):
    ws, _, dep, _ = e2e
    assert len(dep["done"]) == 6
    z = np.load(Workspace(ws).depth_path("view_000.png"))
    assert z["disparity"].dtype == np.float32 and z["disparity"].shape == (240, 320)
    assert z["confidence"].min() >= 0 and z["confidence"].max() <= 1
    assert z["K"].shape == (3, 3) and z["cam_from_world"].shape == (3, 4)
    assert Workspace(ws).depth_preview_path("view_000.png").exists()


def test_depth_is_skipped_when_done_and_ref_takes_ids_and_names(e2e):
    ws, views, _, _ = e2e
    vid = next(v["id"] for v in views["views"] if v["name"] == "view_002.png")
    for ref in (str(vid), "view_002.png"):
        r = CliRunner().invoke(cli, ["depth", "--ref", ref, "-w", str(ws), "--image-height", "240", "--json"])
        assert json.loads(_ok(r).stdout)["skipped"] == ["view_002.png"]


def test_fused_cloud_matches_the_ground_truth_surface(e2e, synth_scene):
    ws, _, _, out = e2e
    assert out.strip().endswith("cloud.ply")
    ev = evaluate_against_synth(Workspace(ws), synth_scene, ws / "cloud.ply", tolerance_rel=0.01)
    # Tolerance: 1 % of the scene's extent (GT bounding-box diagonal) after a Sim3 alignment of the
    # SfM cameras to the true ones. Measured with the classical matcher: see docs/benchmarks.md.
    assert ev["registered"] == 6
    # measured 2026-12-17 (fresh set-up): accuracy 0.744, completeness 0.765 with the defaults (the
    # unrefined maps, 2 % depth tolerance); 0.78 / 0.78 with --disparity refined (0.82 / 0.82 when
    # the refined maps at 1 % were the default): on exact texture the CRF's maps are the more
    # accurate, on real photos the unrefined ones (docs/benchmarks.md, floating points)
    assert ev["accuracy"] > 0.7, ev
    assert ev["completeness"] > 0.7, ev
