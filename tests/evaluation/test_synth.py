"""The synthetic scene generator: determinism, exact depth, sky, texture, and the on-disk layout."""

from __future__ import annotations

import json

import cv2
import numpy as np
import open3d as o3d
import pytest

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.evaluation import synthetic as synth
from deepmvs_cli.io.colmap_model import read_model

W, H = 160, 120


@pytest.fixture(scope="module")
def outdoor() -> synth.SynthScene:
    return synth.make_scene(3, num_views=3, width=W, height=H)


@pytest.fixture(scope="module")
def room() -> synth.SynthScene:
    return synth.make_scene(5, num_views=2, width=W, height=H, kind="room")


def _raycaster(mesh: o3d.geometry.TriangleMesh) -> o3d.t.geometry.RaycastingScene:
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return rc


def _mesh_distance(mesh: o3d.geometry.TriangleMesh, X: np.ndarray) -> np.ndarray:
    """Distance of points to the mesh: open3d finds the closest triangle (its float32 closest point is
    off by up to ~1e-4 on long, thin triangles), the distance to that triangle's plane is float64."""
    rc = _raycaster(mesh)
    ans = rc.compute_closest_points(o3d.core.Tensor(X.astype(np.float32)))
    coarse = np.linalg.norm(ans["points"].numpy() - X, axis=1)
    V = np.asarray(mesh.vertices)
    T = np.asarray(mesh.triangles)[ans["primitive_ids"].numpy().astype(np.int64)]
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    plane = np.abs(np.sum((X - a) * n, axis=1))
    return np.where(coarse < 1e-3, plane, coarse)


def _backproject(cam: Camera, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of the pixels with depth > 0, and their (row, col) indices."""
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64)
    xc = (pix @ np.linalg.inv(cam.K).T) * z[:, None]
    return (xc - cam.t) @ cam.R, np.stack([v, u], axis=1)


def _grad(img: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    return np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))


def test_shapes_and_conventions(outdoor: synth.SynthScene) -> None:
    assert [v.name for v in outdoor.views] == ["view_000.png", "view_001.png", "view_002.png"]
    for v in outdoor.views:
        assert v.image.shape == (H, W, 3) and v.image.dtype == np.uint8
        assert v.depth.shape == (H, W) and v.depth.dtype == np.float32
        K = v.camera.K
        assert K[0, 0] == K[1, 1] and 0.8 * W <= K[0, 0] <= 1.0 * W
        assert K[0, 2] == (W - 1) / 2 and K[1, 2] == (H - 1) / 2
        assert np.allclose(v.camera.R @ v.camera.R.T, np.eye(3), atol=1e-12)
        # looking roughly at the scene centre, level (world z up => camera y points down)
        assert v.camera.R[1, 2] < -0.9
    assert len(outdoor.mesh.triangles) > 1000


def test_deterministic() -> None:
    a = synth.make_scene(11, num_views=2, width=64, height=48)
    b = synth.make_scene(11, num_views=2, width=64, height=48)
    c = synth.make_scene(12, num_views=2, width=64, height=48)
    for va, vb in zip(a.views, b.views, strict=True):
        assert np.array_equal(va.image, vb.image)
        assert np.array_equal(va.depth, vb.depth)
        assert np.array_equal(va.camera.cam_from_world, vb.camera.cam_from_world)
    assert np.array_equal(np.asarray(a.mesh.vertices), np.asarray(b.mesh.vertices))
    assert not np.array_equal(a.views[0].image, c.views[0].image)


def test_depth_lies_on_the_mesh(outdoor: synth.SynthScene, room: synth.SynthScene) -> None:
    for scene in (outdoor, room):
        for v in scene.views:
            X, _ = _backproject(v.camera, v.depth)
            dist = _mesh_distance(scene.mesh, X)
            scale = v.depth[v.depth > 0].astype(np.float64)
            rel = dist / scale
            # float32 rounding; a handful of pixels on triangle edges, where the closest triangle open3d
            # reports is a neighbour of the hit one, are a little off in this check (not in the depth)
            assert np.mean(rel < 2e-7) > 0.999 and rel.max() < 2e-5, rel.max()


def test_depth_is_z_depth_by_projection(outdoor: synth.SynthScene) -> None:
    # project the back-projected points again: same pixel, and depth == camera z of the point
    v = outdoor.views[0]
    X, vu = _backproject(v.camera, v.depth)
    uv, z = v.camera.project(X)
    assert np.allclose(uv, vu[:, ::-1], atol=1e-3)
    assert np.allclose(z, v.depth[vu[:, 0], vu[:, 1]], rtol=1e-6)
    # and a ray-cast of one pixel with a unit direction: distance = z / cos(angle to the axis)
    r, c = vu[len(vu) // 2]
    d_cam = np.linalg.inv(v.camera.K) @ [c, r, 1.0]
    d_world = v.camera.R.T @ (d_cam / np.linalg.norm(d_cam))
    rc = _raycaster(outdoor.mesh)
    ray = np.concatenate([v.camera.center, d_world]).astype(np.float32)[None]
    t = rc.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0]
    assert np.isclose(t * d_world @ v.camera.R[2], v.depth[r, c], rtol=1e-5)


def test_cross_view_consistency(outdoor: synth.SynthScene) -> None:
    v0, v1 = outdoor.views[0], outdoor.views[1]
    X, _ = _backproject(v0.camera, v0.depth)
    uv, z = v1.camera.project(X)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    uv, z = uv[inside], z[inside]
    # bilinear interpolation of the inverse depth (exact on planes), where all 4 neighbours are hits
    u0 = np.minimum(np.floor(uv[:, 0]).astype(int), W - 2)
    r0 = np.minimum(np.floor(uv[:, 1]).astype(int), H - 2)
    fu, fv = uv[:, 0] - u0, uv[:, 1] - r0
    d = v1.depth.astype(np.float64)
    nb = np.stack([d[r0, u0], d[r0, u0 + 1], d[r0 + 1, u0], d[r0 + 1, u0 + 1]], axis=1)
    ok = np.all(nb > 0, axis=1) & (nb.max(axis=1) < 1.01 * nb.min(axis=1))  # smooth, no edge
    inv = 1.0 / np.where(nb > 0, nb, 1.0)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
    z1 = 1.0 / np.sum(w * inv, axis=1)
    rel = np.abs(z1 - z)[ok] / z[ok]
    visible = rel < 0.01  # the rest is occluded in view 1
    assert ok.sum() > 0.3 * len(X) and visible.mean() > 0.8
    assert np.median(rel[visible]) < 1e-3


def test_sky(outdoor: synth.SynthScene, room: synth.SynthScene) -> None:
    sky_seen = 0
    for v in outdoor.views:
        sky = v.depth == 0
        sky_seen += sky.sum()
        if sky.any():  # sky lies above the horizon, mostly in the upper half
            assert np.nonzero(sky)[0].mean() < H / 2
            # sky is smooth (textureless) -- away from its border with the scene
            inner = cv2.erode(sky.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            if inner.any():
                assert np.percentile(_grad(v.image)[inner], 99) < 20
    assert sky_seen > 0.02 * len(outdoor.views) * W * H
    for v in room.views:  # a closed room has no sky
        assert np.all(v.depth > 0)


def test_texture_is_rich(outdoor: synth.SynthScene, room: synth.SynthScene) -> None:
    for v in outdoor.views + room.views:
        hit = cv2.erode((v.depth > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        g = _grad(v.image)[hit]
        assert g.mean() > 40, g.mean()
        assert v.image[hit].std() > 30
        corners = cv2.goodFeaturesToTrack(cv2.cvtColor(v.image, cv2.COLOR_RGB2GRAY), 1000, 0.01, 3)
        assert corners is not None and len(corners) > 150, 0 if corners is None else len(corners)


def test_baseline_controls_spread() -> None:
    def spread(scene: synth.SynthScene) -> float:
        a, b = scene.views[0].camera.viewing_direction, scene.views[-1].camera.viewing_direction
        return float(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))

    small = synth.make_scene(2, num_views=2, width=32, height=24, baseline=5.0)
    large = synth.make_scene(2, num_views=2, width=32, height=24, baseline=40.0)
    assert spread(small) < 10 < 30 < spread(large)


def test_room_cameras_inside(room: synth.SynthScene) -> None:
    lo, hi = room.mesh.get_min_bound(), room.mesh.get_max_bound()
    for v in room.views:
        assert np.all(v.camera.center > lo) and np.all(v.camera.center < hi)


def test_write_scene_layout(outdoor: synth.SynthScene, tmp_path) -> None:
    out = tmp_path / "scene"
    synth.write_scene(outdoor, out)
    model = read_model(out / "sparse")
    assert [m.image_id for m in model.views] == [1, 2, 3]
    for mv, v in zip(model.views, outdoor.views, strict=True):
        assert mv.name == v.name
        assert np.allclose(mv.camera.cam_from_world, v.camera.cam_from_world, atol=1e-9)
        assert np.allclose(mv.camera.K, v.camera.K, atol=1e-9)
        assert (mv.camera.width, mv.camera.height) == (W, H)
        img = cv2.cvtColor(cv2.imread(str(out / "images" / v.name)), cv2.COLOR_BGR2RGB)
        assert np.array_equal(img, v.image)
        depth = np.load(out / "depth" / f"{v.name}.npy")
        assert depth.dtype == np.float32 and np.array_equal(depth, v.depth)
    mesh = o3d.io.read_triangle_mesh(str(out / "gt_mesh.ply"))
    assert len(mesh.triangles) == len(outdoor.mesh.triangles)
    meta = json.loads((out / "scene.json").read_text())
    assert meta["seed"] == 3 and meta["kind"] == "outdoor" and meta["num_views"] == 3
    assert meta["size"] == [W, H] and np.allclose(meta["K"], outdoor.views[0].camera.K)
    assert not [p for p in out.rglob("*") if p.name.startswith(".tmp-")]


def test_sample_surface(outdoor: synth.SynthScene) -> None:
    pts = synth.sample_surface(outdoor, 2000, seed=1)
    assert pts.shape == (2000, 3)
    assert np.array_equal(pts, synth.sample_surface(outdoor.mesh, 2000, seed=1))
    assert _mesh_distance(outdoor.mesh, pts).max() < 1e-9
    vis = synth.sample_surface(outdoor, 2000, seed=1, visible_only=True)
    assert 0 < len(vis) < 2000
    # every visible point projects onto a pixel whose depth is close to the point's depth in some view
    near = np.zeros(len(vis), bool)
    for v in outdoor.views:
        uv, z = v.camera.project(vis)
        iu, iv = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (z > 0) & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
        dz = np.full(len(vis), np.inf)
        dz[ok] = np.abs(v.depth[iv[ok], iu[ok]] - z[ok]) / z[ok]
        near |= dz < 0.05
    assert near.mean() > 0.9


def test_bad_arguments() -> None:
    with pytest.raises(InputError, match="kind"):
        synth.make_scene(kind="forest")
    with pytest.raises(InputError):
        synth.make_scene(num_views=0)
