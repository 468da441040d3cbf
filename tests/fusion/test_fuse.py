import dataclasses

import numpy as np
import pytest

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.errors import PipelineError, WorkspaceError
from deepmvs_cli.core.settings import FuseOptions
from deepmvs_cli.core.workspace import Workspace, write_npz
from deepmvs_cli.fusion.fuse import fuse_maps, run_fuse
from deepmvs_cli.io.depthmap import DepthMap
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
    assert rep.normals == "view"  # the default: each point's normal from its own depth map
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


# --- streaming fusion (bounded memory) against the in-memory algorithm it replaced ----------------
#
# The reference is the float64 algorithm as it was before the streaming rewrite. Fusion now checks the
# neighbours in float32 (see the numerics note in deepmvs_cli.fusion.fuse), so a point whose projection lies
# within about 1e-4 px of a pixel border is looked up at the adjacent pixel (which moves its average and
# may change which pixels are consumed), one whose errors lie that close to a threshold may be decided
# otherwise: the clouds are compared with a tolerance (point counts within 0.5 %, 99.5 % of the
# reference's points with a fused point within 1e-5 relative; on fuse_scale's 6.18 M points 0.1 % move).
# What must not change at all is tested byte for byte: the number of threads and the cache size do not
# change the PLY, the normals mode does not change the points.


def _lookup(other, Xw):
    """Project world points into ``other`` (float64): (indices of the points in front of it whose nearest
    pixel is inside its map, that pixel's column and row, every point's depth in ``other``)."""
    uv, z = other.camera.project(Xw)
    h, w = other.disparity.shape
    with np.errstate(invalid="ignore"):
        uj, vj = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    idx = np.nonzero((z > 0) & (uj >= 0) & (uj < w) & (vj >= 0) & (vj < h))[0]
    return idx, uj[idx].astype(np.int64), vj[idx].astype(np.int64), z


def _assert_close_clouds(P, Pr, count_tol=0.005, rel=1e-5):
    """Point counts within ``count_tol``, and all but ``count_tol`` of the reference's points ``Pr`` with a
    point of ``P`` within ``rel`` of their distance from the origin (and the other way round)."""
    from scipy.spatial import cKDTree

    assert abs(len(P) - len(Pr)) <= count_tol * len(Pr)
    for a, b in ((P, Pr), (Pr, P)):
        dist, _ = cKDTree(a).query(b)
        close = dist <= rel * np.maximum(np.linalg.norm(b, axis=1), 1e-12)
        assert np.mean(close) >= 1 - count_tol, np.mean(close)


def _reference_check(Xw, uv_i, cam_i, other, valid_other, opts):
    """The per-neighbour check as it was before the streaming rewrite (full-size arrays, float64)."""
    idx, uj_i, vj_i, z = _lookup(other, Xw)
    good = valid_other[vj_i, uj_i]
    idx, uj_i, vj_i = idx[good], uj_i[good], vj_i[good]
    z_map = 1.0 / other.disparity[vj_i, uj_i].astype(np.float64)
    through = np.zeros(len(Xw), dtype=bool)  # in front of the surface ``other`` sees there
    through[idx[z[idx] < (1.0 - opts.free_space_margin) * z_map]] = opts.free_space
    depth_ok = np.abs(z[idx] - z_map) <= opts.max_depth_error * z_map
    idx, uj_i, vj_i, z_map = idx[depth_ok], uj_i[depth_ok], vj_i[depth_ok], z_map[depth_ok]
    Xo = other.camera.unproject(np.stack([uj_i, vj_i], -1), z_map)
    back, zb = cam_i.project(Xo)
    err = np.linalg.norm(back - uv_i[idx], axis=1)
    reproj_ok = (zb > 0) & (err <= opts.max_reproj_error)
    agree = np.zeros(len(Xw), dtype=bool)
    agree[idx[reproj_ok]] = True
    pts = np.zeros_like(Xw)
    pts[idx[reproj_ok]] = Xo[reproj_ok]
    rows = np.full(len(Xw), -1, np.int64)
    cols = np.full(len(Xw), -1, np.int64)
    rows[idx[reproj_ok]] = vj_i[reproj_ok]
    cols[idx[reproj_ok]] = uj_i[reproj_ok]
    return agree, pts, rows, cols, through


def _reference_fuse(ws, maps, options):
    """fuse_maps as it was before the streaming rewrite: every map in memory, view by view."""
    import json

    from deepmvs_cli.core.images import try_read_rgb
    from deepmvs_cli.fusion.fuse import backproject

    ids = [m.image_id for m in maps]
    if ws.views_path.is_file():
        doc = json.loads(ws.views_path.read_text())
        out = {e["id"]: [n["id"] for n in e["neighbors"] if n["id"] in set(ids)] for e in doc["views"]}
        nbrs = {i: out.get(i, [j for j in ids if j != i]) for i in ids}
    else:
        nbrs = {i: [j for j in ids if j != i] for i in ids}
    by_id = {m.image_id: m for m in maps}
    base_valid = {m.image_id: (m.disparity > 0) & (m.confidence >= options.min_confidence) for m in maps}
    consumed = {m.image_id: np.zeros(m.disparity.shape, bool) for m in maps}
    pts_all, col_all, cen_all = [], [], []
    for dm in sorted(maps, key=lambda m: m.image_id):
        i = dm.image_id
        mask = base_valid[i] & ~consumed[i]
        Xw, uv = backproject(dm, mask)
        count = np.zeros(len(Xw), np.int64)
        seen_through = np.zeros(len(Xw), np.int64)
        acc = Xw.copy()
        hits = []
        for j in nbrs[i]:
            agree, pts, rows, cols, through = _reference_check(
                Xw, uv, dm.camera, by_id[j], base_valid[j], options
            )
            count += agree
            seen_through += through
            acc[agree] += pts[agree]
            hits.append((j, agree, rows, cols))
        keep = (count >= options.min_views) & ~(seen_through > count)
        for j, agree, rows, cols in hits:
            sel = agree & keep
            consumed[j][rows[sel], cols[sel]] = True
        pts_all.append(acc[keep] / (count[keep, None] + 1))
        img = try_read_rgb(ws.image_path(dm.name), (dm.disparity.shape[1], dm.disparity.shape[0]))
        rgb = np.full((*dm.disparity.shape, 3), 0.5) if img is None else img.astype(np.float64) / 255.0
        col_all.append(rgb[uv[keep, 1].astype(int), uv[keep, 0].astype(int)])
        cen_all.append(np.repeat(dm.camera.center[None], int(keep.sum()), 0))
    return np.concatenate(pts_all), np.concatenate(col_all), np.concatenate(cen_all)


def _row_maps(n=8, seed=0):
    """Maps of the tilted plane seen by ``n`` cameras in a row, with 15 % of each map's pixels off by up
    to 20 % (they fail the checks), random confidences, and image ids in the reverse of name order."""
    rng = np.random.default_rng(seed)
    tilt, depth = 0.3, 4.0
    nrm = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    v, u = np.mgrid[0:120, 0:160].astype(np.float64)
    maps = []
    for k in range(n):
        c = Camera(pinhole(), np.c_[rot_y(0.02 * k - 0.07), [0.25 * k - 1.0, 0.05 * (k % 3), 0]], 160, 120)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(c.K).T
        rw = rays @ c.R
        s = (depth - c.center @ nrm) / (rw @ nrm)
        disp = 1.0 / s
        off = rng.random(disp.shape) < 0.15
        disp[off] *= rng.uniform(0.8, 1.2, int(off.sum()))
        conf = rng.random(disp.shape).astype(np.float32)
        maps.append(DepthMap(n - k, f"v{k}.png", disp.astype(np.float32), conf, c))
    return maps


def _row_workspace(tmp_path, views_json=True, n=8):
    import cv2

    from deepmvs_cli.core.workspace import write_json
    from deepmvs_cli.io.colmap_model import write_model

    ws = Workspace(tmp_path / "ws")
    maps = _row_maps(n)
    _store(ws, maps)
    ws.images_dir.mkdir(parents=True)
    rng = np.random.default_rng(1)
    for m in maps[:-1]:  # the last view has no image: grey points
        cv2.imwrite(str(ws.image_path(m.name)), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    if views_json:
        ws.sparse_dir.mkdir(parents=True)
        write_model(
            ws.sparse_dir, [m.name for m in maps], [m.camera for m in maps], [m.image_id for m in maps]
        )
        views = []
        for k, m in enumerate(maps):
            near = sorted(range(n), key=lambda j: (abs(j - k), j))[1:4]  # the 3 nearest in the row
            views.append(
                {
                    "id": m.image_id,
                    "name": m.name,
                    "neighbors": [{"id": maps[j].image_id, "name": maps[j].name} for j in near],
                    "max_disparity": 1.0,
                }
            )
        write_json(ws.views_path, {"format": 1, "views": views})
    return ws, maps


def _reference_ply(tmp_path, ws, maps, options):
    import open3d as o3d

    from deepmvs_cli.fusion.fuse import make_point_cloud

    P, C, O = _reference_fuse(ws, maps, options)
    pcd = make_point_cloud(P, C, O, options)
    path = tmp_path / "reference.ply"
    assert o3d.io.write_point_cloud(str(path), pcd, write_ascii=False)
    return path


@pytest.mark.parametrize("views_json", [True, False])
def test_streaming_fusion_writes_the_in_memory_algorithms_cloud(tmp_path, views_json):
    import open3d as o3d

    ws, maps = _row_workspace(tmp_path, views_json)
    plys = []
    for threads in (1, 2, 1):
        opts = FuseOptions(min_views=2, min_confidence=0.2, threads=threads, normals="cloud")
        out = tmp_path / f"cloud{len(plys)}.ply"
        rep = run_fuse(ws, out, opts)
        assert rep.num_points > 10_000 and rep.removed_consumed > 0 and rep.removed_inconsistent > 0
        assert rep.maps_loaded == len(maps)  # everything fits: each map read once
        assert rep.normals == "cloud" and rep.normal_slabs == 0
        plys.append(out.read_bytes())
    assert plys[0] == plys[1] == plys[2]  # same bytes, run to run and whatever the number of threads
    got = o3d.io.read_point_cloud(str(tmp_path / "cloud0.ply"))
    ref = o3d.io.read_point_cloud(str(_reference_ply(tmp_path, ws, maps, opts)))
    _assert_close_clouds(np.asarray(got.points), np.asarray(ref.points))


def test_fuse_maps_in_memory_matches_the_reference(tmp_path):
    ws, maps = _row_workspace(tmp_path, views_json=True)
    opts = FuseOptions(min_views=1, min_confidence=0.2)
    P, C, O, rep = fuse_maps(ws, maps, opts)
    Pr, Cr, Or = _reference_fuse(ws, maps, opts)
    assert rep.num_points == len(P)
    _assert_close_clouds(P, Pr)
    # the points that match (nearly all) have the reference's colour and camera
    from scipy.spatial import cKDTree

    dist, k = cKDTree(P).query(Pr)
    same = dist <= 1e-5 * np.linalg.norm(Pr, axis=1)
    assert np.array_equal(C[k[same]], Cr[same]) and np.array_equal(O[k[same]], Or[same])


def test_a_two_map_cache_rereads_maps_and_changes_nothing(tmp_path, monkeypatch):
    import deepmvs_cli.fusion.fuse as fuse

    ws, maps = _row_workspace(tmp_path, views_json=True)
    monkeypatch.setattr(fuse, "NORMALS_BYTES_PER_POINT", 1e-6)  # normals in one piece: the bytes compare
    entry = 160 * 120 * (4 + 1)  # disparity float32 + valid mask
    opts = FuseOptions(min_views=2, min_confidence=0.2, max_memory=2.5 * entry * 4 / 2**20, normals="cloud")
    out = tmp_path / "cloud.ply"
    rep = run_fuse(ws, out, opts)
    assert rep.cache_peak_maps == 2  # the cache bound: 2.5 maps' worth holds 2
    assert rep.maps_loaded > len(maps)  # evicted maps are read again; their consumed pixels survive
    whole = tmp_path / "whole.ply"
    assert run_fuse(ws, whole, dataclasses.replace(opts, max_memory=2048.0)).maps_loaded == len(maps)
    assert out.read_bytes() == whole.read_bytes()


def test_map_cache_is_least_recently_used_within_its_bytes(tmp_path):
    from deepmvs_cli.fusion.cache import MapCache

    ws, maps = _row_workspace(tmp_path, views_json=False, n=4)
    cache = MapCache(ws, {m.image_id: m.name for m in maps}, 0.0, 2.5 * 160 * 120 * 5)
    for i in (1, 2, 1, 3, 1, 2):  # 3 evicts 2 (1 was used later), 2 then evicts 3
        dm, valid = cache.get(i)
        assert dm.image_id == i and valid.shape == (120, 160)
    assert cache.loads == 4 and cache.peak_entries == 2 and len(cache) == 2


def _one_piece_ply(tmp_path, ws, opts, monkeypatch):
    """The PLY of ``opts`` with the cloud's normals estimated in one piece."""
    import deepmvs_cli.fusion.fuse as fuse

    with monkeypatch.context() as m:
        m.setattr(fuse, "NORMALS_BYTES_PER_POINT", 1e-6)
        out = tmp_path / "one_piece.ply"
        rep = run_fuse(ws, out, dataclasses.replace(opts, normals="cloud"))
    assert rep.normals == "cloud" and rep.normal_slabs == 0
    return out


def test_slab_normals_match_the_whole_clouds(tmp_path, monkeypatch):
    """A cloud too large for the normals budget gets them slab by slab: the same points and colours,
    listed slab by slab, with the whole cloud's normals up to rounding."""
    import open3d as o3d

    ws, maps = _row_workspace(tmp_path, views_json=True)
    opts = FuseOptions(
        min_views=2, min_confidence=0.2, max_memory=8.0, normals="cloud"
    )  # ~14,000 points a slab
    out = tmp_path / "cloud.ply"
    rep = run_fuse(ws, out, opts)
    assert rep.normals == "cloud" and rep.normal_slabs >= 2
    got = o3d.io.read_point_cloud(str(out))
    ref = o3d.io.read_point_cloud(str(_one_piece_ply(tmp_path, ws, opts, monkeypatch)))
    P, Pr = np.asarray(got.points), np.asarray(ref.points)
    assert len(P) == len(Pr) == rep.num_points
    a, b = np.lexsort(P.T), np.lexsort(Pr.T)
    assert np.array_equal(P[a], Pr[b])
    assert np.array_equal(np.asarray(got.colors)[a], np.asarray(ref.colors)[b])
    dots = np.sum(np.asarray(got.normals)[a] * np.asarray(ref.normals)[b], axis=1)
    assert np.mean(dots > 1 - 1e-9) > 0.999 and dots.min() > 0.99


def test_streamed_ply_has_open3ds_bytes(tmp_path):
    import open3d as o3d

    from deepmvs_cli.fusion.spill import PLY_DTYPE, _color_bytes, write_streamed

    rng = np.random.default_rng(0)
    P, N = rng.normal(size=(5000, 3)), rng.normal(size=(5000, 3))
    C = np.concatenate(
        [
            rng.random((4000, 3)),
            np.arange(1000 * 3).reshape(1000, 3) % 256 / 255.0,
        ]
    )
    C[:255, 0] = (np.arange(255) + 0.5) / 255  # halves: open3d rounds them away from zero
    C[255:260] = [0.5, 1.2, -0.1]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pcd.normals, pcd.colors = o3d.utility.Vector3dVector(N), o3d.utility.Vector3dVector(np.clip(C, 0, 1))
    o3d.io.write_point_cloud(str(tmp_path / "o3d.ply"), pcd, write_ascii=False)
    rec = np.empty(len(P), PLY_DTYPE)
    for a, k in enumerate("xyz"):
        rec[k], rec["n" + k] = P[:, a], N[:, a]
    for a, k in enumerate(("red", "green", "blue")):
        rec[k] = _color_bytes(C)[:, a]
    write_streamed(str(tmp_path / "ours.ply"), len(P), iter([rec[:1234], rec[1234:]]))
    theirs, ours = (tmp_path / "o3d.ply").read_bytes(), (tmp_path / "ours.ply").read_bytes()
    strip = lambda b: b"".join(ln for ln in b.splitlines(True) if not ln.startswith(b"comment"))  # noqa: E731
    assert strip(ours) == strip(theirs)


def test_without_views_json_a_view_is_checked_against_the_nearest_cameras(tmp_path):
    from deepmvs_cli.fusion.cache import MapEntry
    from deepmvs_cli.fusion.fuse import _neighbor_ids

    entries = [MapEntry(10 + k, f"v{k}", np.array([float(k), 0, 0])) for k in range(6)]
    ws = Workspace(tmp_path)
    assert _neighbor_ids(ws, entries, 5)[10] == [11, 12, 13, 14, 15]  # all others when they fit
    capped = _neighbor_ids(ws, entries, 2)
    assert capped[10] == [11, 12] and capped[13] == [12, 14] and capped[15] == [14, 13]


def test_view_normals_of_exact_maps_are_the_planes(tmp_path):
    import open3d as o3d

    ws = Workspace(tmp_path)
    maps, n, _ = _plane_maps()
    _store(ws, maps)
    out = tmp_path / "cloud.ply"
    rep = run_fuse(ws, out, FuseOptions(min_views=2, normals="view"))
    assert rep.normals == "view" and rep.num_points > 0.5 * 160 * 120
    normals = np.asarray(o3d.io.read_point_cloud(str(out)).normals)
    assert np.percentile(np.abs(normals @ n + 1), 99) < 1e-6  # -n: towards the cameras
    assert np.all(normals @ n < 0)


def test_view_normals_agree_with_the_clouds_and_stream_in_view_order(tmp_path, monkeypatch):
    """Above half of --max-memory, auto normals come from each view's map, with the points and colours
    in the order the in-memory cloud gives."""
    import open3d as o3d

    ws, maps = _row_workspace(tmp_path, views_json=True)
    # the thresholds below were measured at a 1 % depth tolerance (the row maps' 15 % of wrong pixels
    # pass more often at 2 %, and their normals disagree more)
    opts = FuseOptions(min_views=2, min_confidence=0.2, max_memory=8.0, max_depth_error=0.01)
    out = tmp_path / "cloud.ply"
    rep = run_fuse(ws, out, opts)
    assert rep.normals == "view" and rep.normal_slabs == 0
    got = o3d.io.read_point_cloud(str(out))
    ref = o3d.io.read_point_cloud(str(_one_piece_ply(tmp_path, ws, opts, monkeypatch)))
    assert np.array_equal(np.asarray(got.points), np.asarray(ref.points))
    assert np.array_equal(np.asarray(got.colors), np.asarray(ref.colors))
    dots = np.sum(np.asarray(got.normals) * np.asarray(ref.normals), axis=1)
    assert np.median(dots) > 0.99999 and np.percentile(dots, 1) > 0.98  # measured: 0.9999994, 0.991


def _floater_maps():
    """Five cameras on the wall z = 4; the first two also answer a small square at z = 2 in front of
    it (a mismatch they agree on), which the other three see straight through."""
    cams = [Camera(pinhole(), np.c_[np.eye(3), [tx, 0, 0]], 160, 120) for tx in (0.0, -0.3, 0.3, -0.6, 0.6)]
    maps = []
    for i, c in enumerate(cams):
        v, u = np.mgrid[0:120, 0:160].astype(np.float64)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(c.K).T  # z = 1 (R = I)
        z = np.full((120, 160), 4.0)
        if i < 2:
            X = c.center + 2.0 * rays  # where each ray meets z = 2
            z[(np.abs(X[..., 0]) < 0.25) & (np.abs(X[..., 1]) < 0.25)] = 2.0
        maps.append(
            DepthMap(i + 1, f"v{i}.png", (1.0 / z).astype(np.float32), np.ones((120, 160), np.float32), c)
        )
    return maps


def test_points_the_other_views_see_through_are_dropped(tmp_path):
    maps = _floater_maps()
    P, _, _, rep = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=1, free_space=True))
    kept, _, _, off = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=1, free_space=False))
    assert off.removed_free_space == 0 and np.count_nonzero(kept[:, 2] < 3) > 100  # agreed by two views
    assert np.count_nonzero(P[:, 2] < 3) == 0 and rep.removed_free_space > 100  # seen through by three
    wall = P[:, 2] > 3
    assert np.count_nonzero(wall) >= np.count_nonzero(kept[:, 2] > 3)  # the wall loses nothing
    assert np.abs(P[wall, 2] - 4.0).max() < 1e-3


def test_points_inside_the_margin_are_not_seen_through(tmp_path):
    """A square 5 % in front of the wall is within --free-space-margin (10 %): map noise, not free
    space, so it is kept; with a 2 % margin the three other views see through it."""
    maps = _floater_maps()
    for m in maps[:2]:
        m.disparity[m.disparity > 0.3] = np.float32(1 / 3.8)
    P, _, _, rep = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=1))
    assert rep.removed_free_space == 0 and np.count_nonzero(np.abs(P[:, 2] - 3.8) < 1e-3) > 100
    P, _, _, rep = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=1, free_space_margin=0.02))
    assert np.count_nonzero(np.abs(P[:, 2] - 3.8) < 1e-3) == 0 and rep.removed_free_space > 100


def test_fusion_checks_a_neighbour_at_the_pose_the_view_was_swept_with(tmp_path):
    """A map swept against a neighbour whose given pose the pose check corrected is checked against
    that neighbour at the corrected pose (stored in the map's meta), as its disparities assume."""
    import json

    maps = _plane_maps()[0][:2]
    ws = Workspace(tmp_path / "ws")
    true_pose = maps[1].camera.cam_from_world.copy()
    wrong = true_pose.copy()
    wrong[:, 3] += [0.5, 0.0, 0.0]  # the neighbour's given pose, off by 50 cm
    maps[1] = dataclasses.replace(maps[1], camera=Camera(maps[1].camera.K, wrong, 160, 120))
    _store(ws, maps)
    opts = FuseOptions(min_views=1)
    with pytest.raises(PipelineError, match="fewer than --min-views"):
        run_fuse(ws, tmp_path / "a.ply", opts)  # at the given pose nothing agrees
    arrays = dict(np.load(ws.depth_path(maps[0].name)))
    fixed = {maps[1].name: {"cam_from_world": true_pose.tolist()}}
    arrays["meta"] = np.str_(json.dumps({"pose_check": fixed}))
    write_npz(ws.depth_path(maps[0].name), **arrays)
    swept = run_fuse(ws, tmp_path / "b.ply", opts)
    assert swept.num_points > 0.5 * 160 * 120


def test_fusion_takes_the_unrefined_map_where_a_map_has_one(tmp_path):
    """`fuse` fuses ``disparity_unrefined`` (the evidence before the CRF) by default and ``disparity``
    with --disparity refined; a map without an unrefined one is fused as it is."""
    maps, n, depth = _plane_maps()
    ws = Workspace(tmp_path / "ws")
    rng = np.random.default_rng(0)
    _store(ws, maps)
    for m in maps[:2]:  # the refined map is off by 5 %; the unrefined one exact
        arrays = dict(np.load(ws.depth_path(m.name)))
        arrays["disparity_unrefined"] = arrays["disparity"].copy()
        arrays["disparity"] = (
            arrays["disparity"] * np.float32(1.05) * rng.uniform(0.99, 1.01, (120, 160)).astype(np.float32)
        )
        write_npz(ws.depth_path(m.name), **arrays)
    import open3d as o3d

    opts = FuseOptions(min_views=1)
    rep = run_fuse(ws, tmp_path / "a.ply", opts)
    P = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "a.ply")).points)
    assert np.abs(P @ n - depth).max() < 1e-3 and rep.num_points > 0.5 * 160 * 120  # on the plane
    ref = run_fuse(ws, tmp_path / "b.ply", dataclasses.replace(opts, disparity="refined"))
    R = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "b.ply")).points)
    assert np.mean(np.abs(R @ n - depth) > 0.05) > 0.3 and ref.num_points != rep.num_points
