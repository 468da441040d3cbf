import numpy as np
import pytest

from deepmvs_cli.camera import Camera
from deepmvs_cli.errors import PipelineError, WorkspaceError
from deepmvs_cli.fuse import DepthMap, FuseOptions, fuse_maps, run_fuse
from deepmvs_cli.workspace import Workspace, write_npz
from helpers import pinhole, rot_y


def _plane_maps(depth=4.0, tilt=0.3):
    """Exact disparity maps of the plane n.X = depth (tilted about y) seen by three cameras."""
    n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    cams = [
        Camera(pinhole(), np.c_[rot_y(a), [tx, 0, 0]], 160, 120)
        for a, tx in [(0.0, 0.0), (0.05, -0.4), (-0.05, 0.4)]
    ]
    maps = []
    for i, c in enumerate(cams):
        v, u = np.mgrid[0:120, 0:160].astype(np.float64)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(c.K).T  # camera frame, z = 1
        rw = rays @ c.R  # world directions
        s = (depth - c.center @ n) / (rw @ n)  # ray parameter = z-depth since rays have z = 1
        maps.append(
            DepthMap(i + 1, f"v{i}.png", (1.0 / s).astype(np.float32), np.ones((120, 160), np.float32), c)
        )
    return maps, n, depth


def test_fusion_of_exact_maps_reproduces_the_plane(tmp_path):
    maps, n, depth = _plane_maps()
    P, C, O, rep = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=2))
    assert rep.num_points > 0.5 * 160 * 120
    dist = np.abs(P @ n - depth)
    assert np.percentile(dist, 99) < 2e-3 * depth
    # consumed pixels are not emitted twice: far fewer points than 3 full maps
    assert rep.num_points < 1.5 * 160 * 120
    assert rep.removed_consumed > 0


def test_fusion_rejects_inconsistent_maps(tmp_path):
    maps, _, _ = _plane_maps()
    rng = np.random.default_rng(0)
    for m in maps:
        m.disparity *= rng.uniform(0.7, 1.3, m.disparity.shape).astype(np.float32)
    P, _, _, rep = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=2, max_depth_error=0.005))
    assert rep.num_points < 0.05 * 3 * 160 * 120
    assert rep.removed_inconsistent > 0.9 * rep.candidates


def test_min_confidence_and_sky_are_counted(tmp_path):
    maps, _, _ = _plane_maps()
    maps[0].disparity[:60] = 0.0  # "sky": infinitely far
    maps[0].confidence[60:, :80] = 0.1
    _, _, _, rep = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=1, min_confidence=0.5))
    assert rep.removed_no_depth == 60 * 160
    assert rep.removed_low_confidence == 60 * 80


def _store(ws, maps):
    for m in maps:
        write_npz(
            ws.depth_path(m.name),
            disparity=m.disparity,
            confidence=m.confidence,
            K=m.camera.K,
            cam_from_world=m.camera.cam_from_world,
            image_id=np.int64(m.image_id),
            image_name=np.str_(m.name),
        )


def test_run_fuse_writes_binary_ply_with_normals(tmp_path):
    import open3d as o3d

    ws = Workspace(tmp_path)
    maps, n, _ = _plane_maps()
    _store(ws, maps)
    out = tmp_path / "cloud.ply"
    rep = run_fuse(ws, out, FuseOptions(min_views=2))
    assert out.read_bytes()[:200].find(b"binary_little_endian") > 0
    pcd = o3d.io.read_point_cloud(str(out))
    assert len(pcd.points) == rep.num_points and pcd.has_normals() and pcd.has_colors()
    normals = np.asarray(pcd.normals)
    assert np.median(np.abs(normals @ n)) > 0.99
    # oriented towards the cameras (which sit at n.X < depth)
    assert np.mean(normals @ n < 0) > 0.95
    assert ws.log_path("fuse").exists()


def test_nothing_survives_says_why(tmp_path):
    ws = Workspace(tmp_path)
    maps, _, _ = _plane_maps()
    for m in maps:
        m.disparity[:] = 0
    _store(ws, maps)
    with pytest.raises(PipelineError, match="no point survived.*no finite depth"):
        run_fuse(ws, tmp_path / "c.ply")
    assert not (tmp_path / "c.ply").exists()


def test_fuse_without_depth_maps(tmp_path):
    with pytest.raises(WorkspaceError, match="no depth maps"):
        run_fuse(Workspace(tmp_path))
