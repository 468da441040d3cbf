"""The headless renderer, viewpoints, contact sheets and `deepmvs preview`."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.workspace import Workspace, write_npz
from deepmvs_cli.evaluation.contact_sheet import contact_sheet
from deepmvs_cli.evaluation.preview import ViewRequest, camera_for, load_geometry, orbit_camera, orbit_frame
from deepmvs_cli.evaluation.render import Geometry, RenderOptions, point_spacing, render
from helpers import pinhole


def build_tiny_workspace(root: Path, seed: int = 1, num_views: int = 3) -> tuple[Workspace, Path]:
    """A posed synthetic workspace (160 x 120): images, model, views.json, exact depth maps with a
    varying confidence, a fused cloud, an sfm log; plus a GT folder of ``<name>.npy``. Returns (ws, gt)."""
    from deepmvs_cli.core.settings import FuseOptions
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from deepmvs_cli.evaluation.synthetic import make_scene
    from deepmvs_cli.fusion.fuse import run_fuse
    from deepmvs_cli.sfm.select import run_select

    scene = make_scene(seed=seed, num_views=num_views, width=160, height=120)
    ws = Workspace(root / "ws")
    views = scene.views
    write_posed_workspace(
        ws,
        PosedSample(
            [v.name for v in views],
            [v.image for v in views],
            [v.camera for v in views],
            [v.depth for v in views],
        ),
    )
    run_select(ws)
    gt = root / "gt"
    gt.mkdir(parents=True, exist_ok=True)
    for i, v in enumerate(views):
        disp = np.where(v.depth > 0, 1.0 / np.maximum(v.depth, 1e-9), 0.0).astype(np.float32)
        conf = np.tile(np.linspace(0.2, 1.0, 160, dtype=np.float32), (120, 1))
        meta = {"max_disparity": float(disp.max()) * 1.1, "method": "gt", "image_name": v.name}
        write_npz(
            ws.depth_path(v.name),
            disparity=disp,
            disparity_label=disp,
            confidence=conf,
            K=v.camera.K,
            cam_from_world=v.camera.cam_from_world,
            image_id=np.int64(i + 1),
            image_name=np.str_(v.name),
            meta=np.str_(json.dumps(meta)),
        )
        np.save(gt / f"{v.name}.npy", v.depth.astype(np.float32))
    run_fuse(ws, options=FuseOptions(min_views=1))
    ws.write_log(
        "sfm",
        {"matcher": "exhaustive", "camera_model": "SIMPLE_RADIAL"},
        {"features": 0.5, "matching": 0.7, "mapping": 2.0},
        result={
            "num_input_images": num_views,
            "num_registered": num_views,
            "num_points3D": 0,
            "skipped_images": [],
            "mean_reproj_error": 0.5,
        },
    )
    return ws, gt


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Workspace, Path]:
    return build_tiny_workspace(tmp_path_factory.mktemp("tiny"))


def _plane(z: float, half: float, n: int, color, normal=(0.0, 0.0, -1.0)) -> Geometry:  # noqa: ANN001
    """An n x n grid of points on the square |x|, |y| <= half at depth z (facing the origin camera)."""
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    P = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    C = np.tile(np.asarray(color, np.float32), (len(P), 1))
    N = np.tile(np.asarray(normal, np.float32), (len(P), 1))
    return Geometry(P, C, N)


def _cam(width: int = 160, height: int = 120, f: float = 150.0) -> Camera:
    return Camera(pinhole(width, height, f), np.c_[np.eye(3), np.zeros(3)], width, height)


def _merge(*gs: Geometry) -> Geometry:
    return Geometry(
        np.concatenate([g.points for g in gs]),
        np.concatenate([g.colors for g in gs]),
        np.concatenate([g.normals for g in gs]),
    )


def test_point_spacing_of_a_grid():
    g = _plane(4.0, 1.0, 201, (1, 0, 0))  # spacing 0.01
    assert point_spacing(g.points) == pytest.approx(0.01, rel=0.15)


def test_plane_covers_its_projection_without_holes():
    cam = _cam()
    res = render(_plane(4.0, 1.0, 301, (1.0, 0.0, 0.0)), cam, RenderOptions(edl_strength=0))
    # the square projects to |u - cx| <= 150 * 1 / 4 = 37.5 px
    cx, cy = cam.K[0, 2], cam.K[1, 2]
    inner = res.image[int(cy - 34) : int(cy + 34), int(cx - 34) : int(cx + 34)]
    assert (inner[..., 0] > 100).all() and (inner[..., 1] < 40).all()  # red (shaded), no holes
    outer = res.image[:, : int(cx - 42)]
    assert (outer == 255).all()  # white background
    assert np.isfinite(res.depth[int(cy), int(cx)]) and res.depth[int(cy), int(cx)] == pytest.approx(
        4.0, 1e-3
    )
    assert 0.28 < res.coverage < 0.33  # 75 x 75 px of 160 x 120, plus half a splat around


def test_z_test_keeps_the_nearer_surface():
    near = _plane(3.0, 0.5, 151, (0.0, 1.0, 0.0))  # green, covers |u - cx| <= 25 px
    far = _plane(6.0, 3.0, 401, (1.0, 0.0, 0.0))  # red, fills the view
    cam = _cam()
    # the far plane is drawn first in the array or last: the result must not depend on it
    for geom in (_merge(near, far), _merge(far, near)):
        img = render(geom, cam, RenderOptions(edl_strength=0)).image
        c = img[60, 80]
        assert c[1] > 150 and c[0] < 30, c  # green in the middle
        e = img[60, 150]
        assert e[0] > 150 and e[1] < 30, e  # red around it


def test_mesh_is_rasterised_solid():
    V = np.array([[-1, -1, 4], [1, -1, 4], [1, 1, 4], [-1, 1, 4]], np.float64)
    T = np.array([[0, 1, 2], [0, 2, 3]])
    cam = _cam()
    res = render(Geometry(V, None, None, T), cam, RenderOptions(edl_strength=0))
    cx, cy = int(cam.K[0, 2]), int(cam.K[1, 2])
    inner = res.image[cy - 33 : cy + 33, cx - 33 : cx + 33]
    assert (inner < 250).all(axis=2).mean() > 0.995  # grey albedo everywhere: no holes
    assert (res.image[:, :30] == 255).all()


def test_mesh_crossing_the_camera_plane_renders(tmp_path):
    """A ground plane much larger than the view, partly behind the camera: split, sampled, drawn."""
    V = np.array([[-100, 2, -50], [100, 2, -50], [100, 2, 150], [-100, 2, 150]], np.float64)
    T = np.array([[0, 1, 2], [0, 2, 3]])
    res = render(Geometry(V, None, None, T), _cam())
    assert (res.image[:55] == 255).all()  # above the horizon (y < cy): nothing
    assert (res.image[70:] < 250).all(axis=2).mean() > 0.99  # the ground below it: covered


def test_pca_frame_looks_at_the_side_the_normals_face():
    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-5, 5, (20000, 2)), np.zeros(20000)]
    boxes = np.c_[rng.uniform(-1, 1, (3000, 2)), rng.uniform(0, 2, 3000)]
    P = np.concatenate([ground, boxes])
    N = np.tile([0.0, 0.0, 1.0], (len(P), 1)).astype(np.float32)
    f = orbit_frame(Geometry(P, None, N))
    assert f.up @ [0, 0, 1] > 0.99
    assert orbit_frame(Geometry(P)).up @ [0, 0, 1] > 0.99  # without normals: the longer tail is up
    assert orbit_frame(Geometry(P, None, -N)).up @ [0, 0, 1] < -0.99
    cam = orbit_camera(Geometry(P), f, elevation=30)
    assert cam.center[2] > 0  # above the ground, looking down at it
    assert cam.viewing_direction[2] < -0.4


def test_workspace_frame_and_view_camera(tiny):
    ws, _ = tiny
    from deepmvs_cli.evaluation.preview import workspace_cameras

    cams = workspace_cameras(ws)
    geom = load_geometry(ws.fused_path)
    frame = orbit_frame(geom, list(cams.values()))
    assert frame.source == "cameras"
    assert frame.up @ [0, 0, 1] > 0.95  # synthetic worlds are z-up
    mean_dir = np.mean([c.viewing_direction for c in cams.values()], axis=0)
    assert frame.forward @ mean_dir > 0.5
    cam, desc = camera_for(geom, ViewRequest(), cams)
    assert desc["frame"] == "cameras" and (cam.width, cam.height) == (1024, 768)
    avg_centre = np.mean([c.center for c in cams.values()], axis=0)
    assert cam.center[2] > avg_centre[2]  # above the cameras ...
    assert (cam.center - avg_centre) @ mean_dir < 0  # ... and behind them


def test_render_from_a_workspace_camera_reproduces_its_image(tiny):
    """Pose, intrinsics and the pixel convention agree with the model: the fused cloud seen from
    view 0 looks like image 0 (the colours came from it)."""
    ws, _ = tiny
    from deepmvs_cli.evaluation.preview import workspace_cameras

    cams = workspace_cameras(ws)
    cam, _ = camera_for(load_geometry(ws.fused_path), ViewRequest(view="view_000.png", width=160), cams)
    assert (cam.width, cam.height) == (160, 120)
    res = render(load_geometry(ws.fused_path), cam, RenderOptions(edl_strength=0))
    img = cv2.cvtColor(cv2.imread(str(ws.image_path("view_000.png"))), cv2.COLOR_BGR2RGB)
    drawn = np.isfinite(res.depth)
    assert drawn.mean() > 0.4
    diff = np.abs(res.image.astype(float) - img.astype(float)).mean(axis=2)[drawn]
    # normals shading darkens (factor >= 0.38), so compare structure: correlation of the grey levels
    a = res.image.mean(axis=2)[drawn]
    b = img.mean(axis=2)[drawn]
    assert np.corrcoef(a, b)[0, 1] > 0.6, np.median(diff)


def test_500k_points_render_quickly():
    rng = np.random.default_rng(0)
    n = 500_000
    P = np.c_[rng.uniform(-3, 3, (n, 2)), rng.normal(0, 0.01, n) + 6.0]
    g = Geometry(P, rng.random((n, 3)).astype(np.float32), np.tile([0, 0, -1.0], (n, 1)).astype(np.float32))
    cam = _cam(1024, 768, 800.0)
    t0 = time.perf_counter()
    res = render(g, cam)
    dt = time.perf_counter() - t0
    assert np.isfinite(res.depth[:, 120:904]).all()  # the square spans u in [112, 912]: no holes
    assert dt < 12.0, f"{dt:.1f} s for 500k points at 1024x768 (about 1 s on an idle core)"


def test_contact_sheet_rows_and_limit(tiny):
    ws, _ = tiny
    sheet, shown = contact_sheet(ws, max_views=2, width=600)
    assert shown == ["view_000.png", "view_001.png"]
    assert sheet.shape[1] == 600 and sheet.dtype == np.uint8
    full, shown3 = contact_sheet(ws, max_views=10, width=600)
    assert len(shown3) == 3 and full.shape[0] > sheet.shape[0]


def test_cli_preview_render_sheet_and_errors(tiny, tmp_path):
    ws, _ = tiny
    runner = CliRunner()
    out = tmp_path / "cloud.png"
    r = runner.invoke(cli, ["preview", "-w", str(ws.root), "-o", str(out), "--cameras", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["output"] == str(out) and doc["viewpoint"]["frame"] == "cameras"
    img = cv2.imread(str(out))
    assert img.shape == (768, 1024, 3) and img.std() > 10

    out2 = tmp_path / "view.png"
    r = runner.invoke(
        cli,
        [
            "preview",
            str(ws.fused_path),
            "-w",
            str(ws.root),
            "--view",
            "view_001.png",
            "--width",
            "320",
            "-o",
            str(out2),
        ],
    )
    assert r.exit_code == 0, r.output
    assert r.stdout.strip() == str(out2) and cv2.imread(str(out2)).shape == (240, 320, 3)

    out3 = tmp_path / "orbit.png"
    r = runner.invoke(
        cli,
        [
            "preview",
            str(ws.fused_path),
            "-o",
            str(out3),
            "--azimuth",
            "90",
            "--elevation",
            "10",
            "--width",
            "200",
            "--height",
            "100",
            "--background",
            "#202020",
        ],
    )
    assert r.exit_code == 0, r.output
    img3 = cv2.imread(str(out3))
    assert img3.shape == (100, 200, 3) and tuple(img3[0, 0]) == (32, 32, 32)

    sheet = tmp_path / "sheet.png"
    r = runner.invoke(cli, ["preview", "--sheet", "-w", str(ws.root), "-o", str(sheet), "--max-views", "2"])
    assert r.exit_code == 0, r.output
    assert cv2.imread(str(sheet)).shape[1] == 1024

    for args, msg in [
        (["preview", "-w", str(ws.root), "--view", "nope.png", "-o", str(tmp_path / "x.png")], "nope.png"),
        (["preview", "--sheet", "-o", str(tmp_path / "x.png")], "needs a workspace"),
        (["preview", str(tmp_path / "missing.ply"), "-o", str(tmp_path / "x.png")], "does not exist"),
        (["preview", "-o", str(tmp_path / "x.png")], "name the PLY"),
        (
            ["preview", str(ws.fused_path), "-o", str(tmp_path / "x.png"), "--background", "pink"],
            "background",
        ),
    ]:
        r = runner.invoke(cli, args, env={"DEEPMVS_WORKSPACE": None})
        assert r.exit_code == 2, (args, r.output)
        assert msg in r.output
    assert not (tmp_path / "x.png").exists()
