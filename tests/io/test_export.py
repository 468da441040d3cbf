"""Exports (COLMAP dense, PFM, PNG16, NPY, MVSNet) and COLMAP's fusion on our maps, with known answers."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.camera import Camera, K_to_colmap
from deepmvs_cli.core.settings import ExportOptions, FuseOptions
from deepmvs_cli.core.workspace import Workspace, write_npz
from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
from deepmvs_cli.fusion.colmap_backend import fuse_colmap
from deepmvs_cli.fusion.fuse import run_fuse
from deepmvs_cli.io.export import (
    normals_from_depth,
    parse_formats,
    read_colmap_array,
    read_pfm,
    read_png16_depth,
    resample_maps,
    run_export,
    write_colmap_array,
    write_pfm,
)
from helpers import pinhole, rot_y


def _store_depth(ws, image_id, name, cam, depth, confidence=None):
    disp = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-12), 0).astype(np.float32)
    conf = np.ones_like(disp) if confidence is None else confidence.astype(np.float32)
    write_npz(
        ws.depth_path(name),
        disparity=disp,
        confidence=conf,
        K=cam.K,
        cam_from_world=cam.cam_from_world,
        image_id=np.int64(image_id),
        image_name=np.str_(name),
        meta=np.str_(json.dumps({"max_disparity": float(disp.max())})),
    )


def _mesh_distance(mesh, pts):
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return rc.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


@pytest.fixture(scope="module")
def synth_ws(tmp_path_factory):
    """5 synthetic views at 160 x 120; exact depth maps at half that size (80 x 60) in depth/."""
    from deepmvs_cli.core.settings import SelectOptions
    from deepmvs_cli.evaluation.synthetic import make_scene
    from deepmvs_cli.sfm.select import run_select

    scene = make_scene(seed=3, num_views=5, width=160, height=120)
    ws = Workspace(tmp_path_factory.mktemp("ws"))
    sample = PosedSample(
        [v.name for v in scene.views],
        [v.image for v in scene.views],
        [v.camera for v in scene.views],
        [None] * 5,
    )
    write_posed_workspace(ws, sample)
    for i, v in enumerate(scene.views):
        cam = v.camera.resized(80, 60)
        _store_depth(ws, i + 1, v.name, cam, scene.renderer.render(cam)[1])
    run_select(ws, SelectOptions())
    return scene, ws


# ------------------------------------------------------------------------------------------------
# File formats
# ------------------------------------------------------------------------------------------------
def test_colmap_array_layout_matches_colmap_readers(tmp_path):
    import pycolmap

    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 5, (7, 11)).astype(np.float32)
    write_colmap_array(tmp_path / "d.bin", depth)
    raw = (tmp_path / "d.bin").read_bytes()
    assert raw.startswith(b"11&7&1&")
    dm = pycolmap.DepthMap()
    dm.read(str(tmp_path / "d.bin"))  # COLMAP's own reader
    assert (dm.width, dm.height) == (11, 7)
    np.testing.assert_array_equal(dm.to_array(), depth)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d.bin"), depth)

    normals = rng.normal(size=(7, 11, 3)).astype(np.float32)
    write_colmap_array(tmp_path / "n.bin", normals)
    # COLMAP's scripts/python/read_write_dense.py: reshape((width, height, channels), order="F")
    body = raw_n = (tmp_path / "n.bin").read_bytes()
    body = np.frombuffer(raw_n[len(b"11&7&3&") :], np.float32)
    ref = body.reshape((11, 7, 3), order="F").transpose(1, 0, 2)
    np.testing.assert_array_equal(ref, normals)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "n.bin"), normals)
    nm = pycolmap.NormalMap()
    nm.read(str(tmp_path / "n.bin"))  # (its to_array() memcpys the channel-major buffer: not a layout check)
    assert (nm.width, nm.height) == (11, 7)


def test_pfm_is_standard_and_round_trips(tmp_path):
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_pfm(tmp_path / "a.pfm", a)
    raw = (tmp_path / "a.pfm").read_bytes()
    assert raw.startswith(b"Pf\n4 3\n-1.0\n")  # negative scale: little-endian
    body = np.frombuffer(raw[len(b"Pf\n4 3\n-1.0\n") :], "<f4").reshape(3, 4)
    np.testing.assert_array_equal(body[0], a[-1])  # bottom row first
    np.testing.assert_array_equal(read_pfm(tmp_path / "a.pfm"), a)
    # a big-endian file (positive scale) written by another tool reads the same
    (tmp_path / "b.pfm").write_bytes(b"Pf\n4 3\n1.0\n" + a[::-1].astype(">f4").tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "b.pfm"), a)
    rgb = np.random.default_rng(1).random((3, 4, 3)).astype(np.float32)
    write_pfm(tmp_path / "c.pfm", rgb)
    assert (tmp_path / "c.pfm").read_bytes().startswith(b"PF\n")
    np.testing.assert_array_equal(read_pfm(tmp_path / "c.pfm"), rgb)


def test_normals_of_a_tilted_plane():
    K = pinhole(80, 60, 70.0)
    n_true = np.array([np.sin(0.4), 0.2, -np.cos(0.4)])
    n_true /= np.linalg.norm(n_true)  # camera frame, facing the camera (n . X < 0 in front)
    d0 = 3.0  # plane n . X = -d0
    v, u = np.mgrid[0:60, 0:80].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    depth = (-d0 / (rays @ n_true)).astype(np.float32)
    depth[:10] = 0  # no depth: zero normal
    n = normals_from_depth(depth, K)
    ok = depth > 0
    cos = n[ok] @ n_true
    assert np.degrees(np.arccos(np.clip(cos.min(), -1, 1))) < 0.05
    assert np.all(n[~ok] == 0)


def test_resample_lands_on_the_rays_colmap_uses():
    """Upsampling x2 with the COLMAP shift: depth at COLMAP pixel (r, c) is the plane's depth on the ray
    K_colmap^-1 [c, r, 1] -- the ray COLMAP's fusion back-projects that pixel along."""
    src = Camera(pinhole(40, 30, 35.0), np.c_[np.eye(3), np.zeros(3)], 40, 30)
    dst = src.resized(80, 60)
    n_true, d0 = np.array([0.3, 0.1, -1.0]) / np.linalg.norm([0.3, 0.1, -1.0]), 4.0

    def plane_depth(K, x, y):
        r = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(K).T
        return -d0 / (r @ n_true)

    v, u = np.mgrid[0:30, 0:40].astype(np.float64)
    depth = plane_depth(src.K, u, v).astype(np.float32)
    out, _ = resample_maps(depth, [], src, dst, "linear", shift=0.5)
    r, c = np.mgrid[0:60, 0:80].astype(np.float64)
    want = plane_depth(K_to_colmap(dst.K), c, r)  # COLMAP: integer pixel coordinates with its own K
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(out[inner] / want[inner] - 1).max() < 2e-3  # bilinear in disparity on a plane
    near, _ = resample_maps(depth, [], src, dst, "nearest", shift=0.5)
    assert np.median(np.abs(near[inner] / want[inner] - 1)) < 0.02


def test_parse_formats():
    assert parse_formats(["colmap,pfm", "npy", "pfm"]) == ["colmap", "pfm", "npy"]
    from deepmvs_cli.core.errors import InputError

    with pytest.raises(InputError, match="unknown export format"):
        parse_formats(["ply"])


# ------------------------------------------------------------------------------------------------
# Workspace exports
# ------------------------------------------------------------------------------------------------
def test_colmap_export_at_image_size_round_trips(synth_ws):
    import pycolmap

    scene, ws = synth_ws
    run_export(ws, ["colmap"])
    names = [v.name for v in scene.views]
    assert ws.colmap_fusion_cfg_path.read_text().split() == names
    pm = ws.colmap_patch_match_cfg_path.read_text().splitlines()
    assert pm[0] == names[0] and set(pm[1].split(", ")) <= set(names) - {names[0]}
    for v in scene.views:
        path = ws.colmap_depth_map_path(v.name)
        dm = pycolmap.DepthMap()
        dm.read(str(path))
        d = dm.to_array()
        assert d.shape == (120, 160)  # the size of the images in WS/images, not of the 80 x 60 maps
        np.testing.assert_array_equal(d, read_colmap_array(path))
        both = (d > 0) & (v.depth > 0)
        rel = np.abs(d[both] - v.depth[both]) / v.depth[both]
        assert np.median(rel) < 0.01
        assert np.mean((d > 0) != (v.depth > 0)) < 0.02  # sky stays 0
        n = read_colmap_array(ws.colmap_normal_map_path(v.name))
        assert n.shape == (120, 160, 3)
        assert np.allclose(np.linalg.norm(n[d > 0], axis=1), 1, atol=1e-4)
        assert np.all(n[d <= 0] == 0)


def test_plain_exports_round_trip(synth_ws):
    _, ws = synth_ws
    from deepmvs_cli.io.depthmap import DepthMap

    run_export(ws, ["pfm,png16,npy"], ExportOptions(min_confidence=0.0))
    for name in ws.depth_names():
        dm = DepthMap.load(ws.depth_path(name))
        z = np.where(dm.disparity > 0, 1 / np.maximum(dm.disparity, 1e-12), 0).astype(np.float32)
        np.testing.assert_array_equal(read_pfm(ws.export_file("pfm", name, ".depth.pfm")), z)
        np.testing.assert_array_equal(np.load(ws.export_file("npy", name, ".depth.npy")), z)
        np.testing.assert_array_equal(read_pfm(ws.export_file("pfm", name, ".confidence.pfm")), (z > 0) * 1.0)
        p16 = read_png16_depth(ws.export_file("png16", name, ".depth.png"))
        side = json.loads(ws.export_file("png16", name, ".depth.json").read_text())
        assert np.all((p16 > 0) == (z > 0))
        assert np.abs(p16 - z).max() <= 0.5 * side["depth_scale"] + 1e-5  # + float32 rounding
        raw = cv2.imread(str(ws.export_file("png16", name, ".depth.png")), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
    cams = json.loads((ws.export_format_dir("npy") / "cameras.json").read_text())
    assert cams["views"][0]["width"] == 80 and "array-index" in cams["K_convention"]


def test_mvsnet_export_layout(synth_ws):
    from deepmvs_cli.io.pose_import import parse_mvsnet_cam, read_mvsnet_pairs

    scene, ws = synth_ws
    run_export(ws, ["mvsnet"], ExportOptions(mvsnet_depth_num=128))
    pairs = read_mvsnet_pairs(ws.mvsnet_pair_path)
    assert sorted(pairs) == [0, 1, 2, 3, 4]
    assert all(len(p) == 4 and all(s > 0 for _, s in p) for p in pairs.values())
    for i, v in enumerate(scene.views):
        pose, Kc, rng = parse_mvsnet_cam(ws.mvsnet_cam_path(i).read_text())
        np.testing.assert_allclose(pose, v.camera.cam_from_world, atol=1e-9)
        np.testing.assert_allclose(Kc, K_to_colmap(v.camera.K), atol=1e-9)  # COLMAP's pixel convention
        dmin, dint, dnum, dmax = rng
        assert dnum == 128 and 0 < dmin < dmax and dint == pytest.approx((dmax - dmin) / 127, rel=1e-6)
        z = v.depth[v.depth > 0]
        assert dmin <= np.quantile(z, 0.01) and dmax >= np.quantile(z, 0.9)
        img = cv2.imread(str(ws.mvsnet_image_path(i)))
        assert img.shape == (120, 160, 3)
    assert ws.mvsnet_names_path.read_text().splitlines()[0] == "0 view_000.png"


# ------------------------------------------------------------------------------------------------
# COLMAP fusion
# ------------------------------------------------------------------------------------------------
def test_colmap_fusion_agrees_with_own_fusion(synth_ws):
    import open3d as o3d

    scene, ws = synth_ws
    opts = FuseOptions(min_views=2)
    own = run_fuse(ws, ws.root / "own.ply", opts)
    col = fuse_colmap(ws, ws.root / "colmap.ply", opts)
    assert col.num_points > 0.5 * own.num_points and col.options["min_num_pixels"] == 3
    a = o3d.io.read_point_cloud(str(ws.root / "own.ply"))
    b = o3d.io.read_point_cloud(str(ws.root / "colmap.ply"))
    da = _mesh_distance(scene.mesh, np.asarray(a.points))
    db = _mesh_distance(scene.mesh, np.asarray(b.points))
    assert np.median(db) < 0.005 and np.percentile(db, 90) < 0.05  # exact maps: both on the surface
    assert np.median(da) < 0.005
    # COLMAP read our normal maps the right way round: its fused normals match the true surface
    import open3d.core as o3c

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(scene.mesh))
    tri = rc.compute_closest_points(o3c.Tensor(np.asarray(b.points, np.float32)))["primitive_ids"].numpy()
    scene.mesh.compute_triangle_normals()
    cos = np.abs(np.sum(np.asarray(scene.mesh.triangle_normals)[tri] * np.asarray(b.normals), axis=1))
    assert np.median(cos) > np.cos(np.radians(3))
    # the two clouds cover the same surface
    ab = np.asarray(a.compute_point_cloud_distance(b))
    assert np.median(ab) < 0.1


def test_colmap_fusion_on_two_views_with_min_views_1(tmp_path):
    """COLMAP's default min_num_pixels (5) yields nothing from two views; min_views=1 maps to 2."""
    ws = Workspace(tmp_path / "ws")
    cams = [Camera(pinhole(), np.c_[rot_y(a), [tx, 0, 0]], 160, 120) for a, tx in [(0, 0), (0.05, -0.4)]]
    imgs = [np.full((120, 160, 3), 128, np.uint8)] * 2
    write_posed_workspace(ws, PosedSample(["a.png", "b.png"], imgs, cams, [None, None]))
    for i, c in enumerate(cams):
        v, u = np.mgrid[0:120, 0:160].astype(np.float64)
        rw = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(c.K).T) @ c.R
        depth = (4.0 - c.center[2]) / rw[..., 2]  # the plane z = 4 (ray parameter = z-depth)
        _store_depth(ws, i + 1, f"{'ab'[i]}.png", c, depth)
    rep = fuse_colmap(ws, tmp_path / "c.ply", FuseOptions(min_views=1))
    assert rep.options["min_num_pixels"] == 2 and rep.num_points > 5000


def test_cli_export_and_errors(synth_ws):
    _, ws = synth_ws
    res = CliRunner().invoke(cli, ["export", "-w", str(ws.root), "--format", "npy,pfm", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["formats"] == ["npy", "pfm"] and doc["num_views"] == 5
    res = CliRunner().invoke(cli, ["export", "-w", str(ws.root), "--format", "obj"])
    assert res.exit_code == 2 and "unknown export format" in res.stderr
    res = CliRunner().invoke(cli, ["export", "-w", str(ws.root), "--format", "npy", "--fuse"])
    assert res.exit_code == 2 and "--format colmap" in res.stderr


def test_cli_export_fuse(synth_ws, tmp_path):
    _, ws = synth_ws
    out = tmp_path / "c.ply"
    args = ["export", "-w", str(ws.root), "--format", "colmap", "--fuse", "-o", str(out), "--min-views", "1"]
    res = CliRunner().invoke(cli, [*args, "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert (
        doc["fuse"]["num_points"] > 1000 and doc["fuse"]["options"]["min_num_pixels"] == 2 and out.is_file()
    )
