"""The float32 / OpenCV paths of fusion (issue 12) against the float64 code they replaced.

Tolerances, not bytes, where the arithmetic changed (float32 neighbour checks: another pixel or
another decision only within about 1e-4 px of a pixel border or as close to a threshold); bytes where
it must not change (threads, spans)."""

import dataclasses

import numpy as np
import pytest
from test_fuse import _reference_check, _row_maps, _row_workspace

import deepmvs_cli.fusion.fuse as fuse
from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.settings import FuseOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.fusion import checks, normals
from deepmvs_cli.fusion.fuse import fuse_maps
from deepmvs_cli.fusion.spill import Spill, _color_bytes, ply_records
from deepmvs_cli.io.depthmap import DepthMap
from deepmvs_cli.mvs import consistency
from helpers import pinhole, rot_y


def _camera(a, tx, ty=0.0):
    return Camera(pinhole(), np.c_[rot_y(a), [tx, ty, 0.0]], 160, 120)


def test_nearest_takes_the_rounded_pixel_and_zero_outside(monkeypatch):
    rng = np.random.default_rng(0)
    img = rng.random((120, 160)).astype(np.float32) + 0.5
    x = np.concatenate(
        [
            rng.uniform(-20, 180, 5000),
            np.arange(-2, 162) + 0.5,  # halves: to even, as np.rint
            [-0.5, -0.5000001, 159.5, 159.4999, np.nan, np.inf, -np.inf, 1e9, -1e9, 3.0],
        ]
    ).astype(np.float32)
    y = np.resize(rng.uniform(-10, 130, 300).astype(np.float32), len(x))
    y[-10:] = [3, 3, 3, 3, 3, 3, 3, 3, 3, np.nan]
    u, v = np.rint(x), np.rint(y)
    with np.errstate(invalid="ignore"):
        inside = (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
    want = np.zeros(len(x), np.float32)
    want[inside] = img[v[inside].astype(int), u[inside].astype(int)]
    assert np.array_equal(consistency._nearest(img, x, y), want)  # cv2.remap
    monkeypatch.setattr(consistency, "_REMAP_MAX", 0)
    assert np.array_equal(consistency._nearest(img, x, y), want)  # numpy (too large for remap)


def test_pixel_matrix_projects_like_the_cameras():
    rng = np.random.default_rng(1)
    frm, to = _camera(0.03, -0.4, 0.1), _camera(-0.05, 0.5)
    uv = rng.uniform(0, 160, (1000, 2))
    z = rng.uniform(2, 8, 1000)
    X = frm.unproject(uv, z)
    want, z_to = to.project(X)
    h = consistency._pixel_matrix(to, frm) @ np.c_[uv, 1 / z, np.ones(len(z))].T
    assert np.allclose(h[:2] / h[2], want.T, rtol=0, atol=1e-9)
    assert np.allclose(h[2], z_to / z, rtol=1e-12)


@pytest.mark.parametrize("max_depth_error", [0.01, 0.05, 1.5])
def test_float32_checks_decide_as_the_float64_ones(max_depth_error):
    maps = _row_maps(6, seed=3)
    opts = FuseOptions(max_depth_error=max_depth_error, max_reproj_error=1.5)
    dm, total, differ = maps[2], 0, 0
    valid = dm.disparity > 0
    Xw, uv = fuse.backproject(dm, valid)
    pts = consistency.map_pixels(dm, np.flatnonzero(valid))
    ed = np.float32(max_depth_error) * pts[2]
    for other in maps[:2] + maps[3:]:
        ok = (other.disparity > 0) & (other.confidence >= 0.2)
        agree, Xo, rows, cols, through = _reference_check(Xw, uv, dm.camera, other, ok, opts)
        nb = consistency.NeighbourMap.of(dm.camera, other, ok)
        idx, uj, vj, dj, mine_through = consistency.agreeing_points(pts, ed, nb, opts)
        mine = np.zeros(len(Xw), bool)
        mine[idx] = True
        total += int(agree.sum()) + int(through.sum())
        differ += int(np.count_nonzero(mine != agree)) + int(np.count_nonzero(mine_through != through))
        both = agree[idx]
        assert np.array_equal(rows[idx[both]], vj[both]) and np.array_equal(cols[idx[both]], uj[both])
        X = consistency.world_points(nb.rays, nb.center, uj[both], vj[both], dj[both]).T
        assert np.allclose(X, Xo[idx[both]], rtol=1e-12, atol=1e-12)
    # measured: none of 51,351 / 54,908 / 59,858 decisions (agreeing and seen through) differ
    assert total > 40_000 and differ <= 1e-4 * total


@pytest.mark.parametrize("free_space", [False, True])
def test_threads_and_spans_do_not_change_the_bytes(tmp_path, monkeypatch, free_space):
    ws, maps = _row_workspace(tmp_path, views_json=True)
    monkeypatch.setattr(checks, "SPAN", 1000)  # many spans a view: they run out of order on the threads
    opts = FuseOptions(min_views=1, min_confidence=0.2, free_space=free_space)
    runs = [fuse_maps(ws, maps, dataclasses.replace(opts, threads=t))[:3] for t in (1, 3, 2)]
    for P, C, O in runs[1:]:
        assert (
            np.array_equal(P, runs[0][0]) and np.array_equal(C, runs[0][1]) and np.array_equal(O, runs[0][2])
        )


def test_an_error_while_emitting_a_view_stops_the_fusion(tmp_path):
    maps = _row_maps(4)
    by_id = {m.image_id: (m, m.disparity > 0) for m in maps}

    def emit(*_):
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fuse._fuse_views(
            Workspace(tmp_path),
            sorted(by_id),
            {i: [j for j in by_id if j != i] for i in by_id},
            by_id.__getitem__,
            FuseOptions(min_views=1, threads=2),
            emit,
            lambda _: 4,
        )


def _depth_disagreement_float64(dm, others):
    """depth_disagreement as it was (float64 projection of the back-projected points)."""
    from test_fuse import _lookup

    H, W = dm.disparity.shape
    best = np.full(H * W, np.inf)
    valid = np.isfinite(dm.disparity) & (dm.disparity > 0)
    Xw, _ = fuse.backproject(dm, valid)
    flat = np.flatnonzero(valid)
    for other in others:
        idx, uj, vj, z = _lookup(other, Xw)
        d_other = other.disparity[vj, uj].astype(np.float64)
        answered = np.isfinite(d_other) & (d_other > 0)
        idx, d_other = idx[answered], d_other[answered]
        rel = np.abs(z[idx] * d_other - 1.0)
        best[flat[idx]] = np.minimum(best[flat[idx]], rel)
    return best.reshape(H, W)


def test_depth_disagreement_in_float32_is_the_float64_one_within_1e6():
    maps = _row_maps(5, seed=2)
    maps[1].disparity[:10] = 0.0  # no depth
    maps[3].disparity[50:60, 40:50] = np.nan
    got = consistency.depth_disagreement(maps[2], maps[:2] + maps[3:])
    want = _depth_disagreement_float64(maps[2], maps[:2] + maps[3:])
    assert got.shape == want.shape and got.dtype == np.float64
    same_inf = np.isinf(got) == np.isinf(want)
    assert np.mean(same_inf) > 0.9999
    both = np.isfinite(got) & np.isfinite(want)
    assert both.sum() > 10_000
    close = np.abs(got[both] - want[both]) <= 1e-6 + 1e-5 * want[both]
    assert np.mean(close) > 0.9999  # measured: all


def test_smallest_eigenvectors_are_eighs():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(2000, 3, 3))
    S = A @ A.transpose(0, 2, 1) + np.diag([0.0, 0.5, 2.0])
    cov = [S[:, 0, 0], S[:, 1, 1], S[:, 2, 2], S[:, 0, 1], S[:, 0, 2], S[:, 1, 2]]
    n = np.stack(normals._smallest_eigenvectors(cov), -1)
    w, V = np.linalg.eigh(S)
    separated = (w[:, 1] - w[:, 0]) > 1e-3 * w[:, 2]
    assert separated.mean() > 0.95
    dots = np.abs(np.sum(n * V[:, :, 0], axis=1))
    assert np.all(dots[separated] > 1 - 1e-9)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    flat = [np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)]  # no direction
    assert np.all(np.stack(normals._smallest_eigenvectors(flat)) == 0)


def test_view_normals_of_a_corner_are_those_of_the_whole_map():
    """The sums run over the rectangle the windows of the asked pixels cover: the same normals there."""
    maps = _row_maps(3, seed=5)
    dm = maps[1]
    valid = (dm.disparity > 0) & (dm.confidence > 0.3)
    every = np.flatnonzero(valid)
    H, W = valid.shape
    rows, cols = np.divmod(every, W)
    corner = (rows >= 70) & (cols >= 100) & (cols < 150)
    whole = normals.view_normals(dm, valid, every, 30)
    part = normals.view_normals(dm, valid, every[corner], 30)
    assert np.allclose(part, whole[corner], rtol=0, atol=1e-9)
    assert normals.view_normals(dm, valid, every[:0], 30).shape == (0, 3)


def test_the_spill_holds_ply_records(tmp_path):
    """Spilled points are PLY records (position, normal, colour bytes) followed by their view."""
    spill = Spill(tmp_path, None)
    try:
        maps = _row_maps(1)
        P = np.arange(12, dtype=np.float64).reshape(4, 3)
        C = np.array([[0, 0.5, 1], [1, 1, 1], [0.2, 0.4, 0.6], [0.999, 0.001, 0.5]])
        spill.add(maps[0], P, C, None)
        (rec,) = list(spill.blocks())
        ply = ply_records(rec)
        assert np.array_equal(np.stack([ply[k] for k in "xyz"], -1), P)
        assert np.array_equal(np.stack([ply[k] for k in ("red", "green", "blue")], -1), _color_bytes(C))
        assert np.all(np.stack([ply[k] for k in ("nx", "ny", "nz")]) == 0)
        assert np.array_equal(rec["view"], [0, 0, 0, 0])
    finally:
        spill.close()


def test_a_map_without_points_fuses_nothing_and_counts_it(tmp_path):
    maps = _row_maps(3)
    maps[0] = DepthMap(
        maps[0].image_id, maps[0].name, np.zeros_like(maps[0].disparity), maps[0].confidence, maps[0].camera
    )
    P, _, _, rep = fuse_maps(Workspace(tmp_path), maps, FuseOptions(min_views=1, threads=2))
    assert rep.removed_no_depth == 160 * 120 and rep.num_points == len(P) > 0


def test_threads_do_not_change_a_view_normals_ply(tmp_path, monkeypatch):
    """Normals computed in row bands on the threads while the next view is checked: the same bytes."""
    ws, _ = _row_workspace(tmp_path, views_json=True)
    monkeypatch.setattr(normals, "NORMAL_ROWS", 16)
    plys = []
    for threads in (1, 2, 3):
        out = tmp_path / f"view{threads}.ply"
        rep = fuse.run_fuse(
            ws, out, FuseOptions(min_views=2, min_confidence=0.2, normals="view", threads=threads)
        )
        assert rep.normals == "view" and rep.num_points > 10_000
        plys.append(out.read_bytes())
    assert plys[0] == plys[1] == plys[2]


def test_row_bands_cover_the_pixels_in_order():
    dm = _row_maps(1)[0]
    pix = np.flatnonzero(np.random.default_rng(0).random(120 * 160) < 0.3)
    bands = normals.row_bands(pix, dm)
    assert np.array_equal(np.concatenate([pix[s] for s in bands]), pix)
    rows = [np.unique(pix[s] // 160 // normals.NORMAL_ROWS) for s in bands]
    assert all(len(r) == 1 for r in rows) and len(bands) == -(-120 // normals.NORMAL_ROWS)
    assert normals.row_bands(pix[:0], dm) == []
