"""depth's pose check: true poses are kept; a pose a degree off is re-estimated at the given scale."""

from __future__ import annotations

import numpy as np
import pytest

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.mvs import posecheck
from deepmvs_cli.mvs.posecheck import check_pair


def _rot(axis: int, deg: float) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _rel(ref: Camera, nbr: Camera) -> tuple[np.ndarray, np.ndarray]:
    R = nbr.R @ ref.R.T
    return R, nbr.t - R @ ref.t


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def pair():
    from deepmvs_cli.evaluation.synthetic import make_scene

    scene = make_scene(seed=5, num_views=3, width=480, height=360, supersample=1)
    return scene.views[0], scene.views[1]


def test_true_poses_are_kept(pair):
    ref, nbr = pair
    chk = check_pair(ref.image, ref.camera, nbr.image, nbr.camera)
    assert chk is not None and chk.inliers >= posecheck.MIN_INLIERS
    assert chk.given_px < posecheck.GIVEN_MISS_PX and chk.corrected is None


def test_a_pose_a_degree_off_is_re_estimated_with_the_given_scale(pair):
    ref, nbr = pair
    R_true, t_true = _rel(ref.camera, nbr.camera)
    # the neighbour's given pose pitched by 1.2 degrees (in its own frame): the images move across
    # the (near horizontal) epipolar lines. A yaw error moves them along the lines, where it looks
    # like depth: the Sampson distance hardly sees it (0.29 px for 1.2 degrees here), so it is kept.
    D = _rot(0, 1.2)
    off = Camera(nbr.camera.K, np.c_[D @ nbr.camera.R, D @ nbr.camera.t], nbr.camera.width, nbr.camera.height)
    chk = check_pair(ref.image, ref.camera, nbr.image, off)
    assert chk is not None and chk.given_px > posecheck.GIVEN_MISS_PX and chk.corrected is not None
    assert chk.fitted_px < 0.5 * chk.given_px
    R_new, t_new = _rel(ref.camera, chk.corrected)
    R_off, t_off = _rel(ref.camera, off)
    assert _angle(R_new @ R_true.T) < 0.3 < _angle(R_off @ R_true.T)  # back near the truth
    assert np.isclose(np.linalg.norm(t_new), np.linalg.norm(t_off))  # the given metric scale
    cos = t_new @ t_true / np.linalg.norm(t_new) / np.linalg.norm(t_true)
    assert np.degrees(np.arccos(min(1.0, cos))) < 3.0
    assert np.array_equal(chk.corrected.K, off.K)


def test_blank_images_cannot_be_checked(pair):
    ref, nbr = pair
    blank = np.full_like(ref.image, 128)
    assert check_pair(blank, ref.camera, blank, nbr.camera) is None


def test_features_are_cached_by_image_content(pair, monkeypatch):
    ref, nbr = pair
    posecheck._features.clear()
    a = posecheck.features(ref.image)

    def grey(*_):  # noqa: ANN002, ANN202
        raise AssertionError("features recomputed")

    with monkeypatch.context() as m:
        m.setattr(posecheck, "_grey", grey)
        b = posecheck.features(ref.image.copy())  # the same pixels: from the cache
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = posecheck.features(nbr.image)  # other pixels: computed
    assert not np.array_equal(a[0], c[0]) and len(posecheck._features) == 2


def test_features_are_kept_on_disk_for_other_processes(pair, tmp_path, monkeypatch):
    ref, _ = pair
    posecheck._features.clear()
    a = posecheck.features(ref.image, tmp_path)
    (path,) = tmp_path.glob("sift-*.npz")
    posecheck._features.clear()  # another process: nothing in memory

    def grey(*_):  # noqa: ANN002, ANN202
        raise AssertionError("features recomputed")

    with monkeypatch.context() as m:
        m.setattr(posecheck, "_grey", grey)
        b = posecheck.features(ref.image, tmp_path)
    # bit for bit what SIFT gave (descriptors stored as bytes, keypoints as OpenCV's float32)
    assert all(np.array_equal(x, y) and x.dtype == y.dtype for x, y in zip(a, b, strict=True))
    path.write_bytes(b"PK\x03\x04 cut short")  # a file left unreadable by a crash: computed again
    posecheck._features.clear()
    c = posecheck.features(ref.image, tmp_path)
    assert all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))
    assert posecheck._load_cached(path) is not None  # and rewritten whole
    assert not [p for p in tmp_path.iterdir() if p != path]  # no temporary file left beside it


def test_a_workspace_that_cannot_take_the_features_still_gets_them(pair, tmp_path):
    ref, _ = pair
    posecheck._features.clear()
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    a = posecheck.features(ref.image, blocked / "pose_check")  # its folder cannot be made
    posecheck._features.clear()
    assert all(np.array_equal(x, y) for x, y in zip(a, posecheck.features(ref.image), strict=True))


def test_no_baseline_is_not_checked(pair):
    ref, _ = pair
    assert check_pair(ref.image, ref.camera, ref.image, ref.camera) is None


def test_depth_sweeps_a_pose_that_misses_with_the_corrected_one_and_records_it(pair, tmp_path, capsys):
    import dataclasses
    import json

    from deepmvs_cli.core.settings import DepthOptions, SelectOptions
    from deepmvs_cli.core.workspace import Workspace
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.select import run_select

    ref, nbr = pair
    D = _rot(0, 1.2)
    off = Camera(nbr.camera.K, np.c_[D @ nbr.camera.R, D @ nbr.camera.t], nbr.camera.width, nbr.camera.height)
    sample = PosedSample([ref.name, nbr.name], [ref.image, nbr.image], [ref.camera, off], [None, None])
    opts = DepthOptions(max_disparity=1.0, num_disparities=32, image_height=0, num_neighbors=1)
    metas = {}
    for on in (True, False):
        ws = Workspace(tmp_path / f"ws-{on}")
        posecheck._features.clear()  # as in a new process
        write_posed_workspace(ws, sample)
        run_select(ws, SelectOptions())
        run_depth(ws, [ref.name], False, dataclasses.replace(opts, pose_check=on))
        with np.load(ws.depth_path(ref.name)) as z:
            metas[on] = json.loads(str(z["meta"]))
        # the two images' features are kept in the workspace for the next process (none unchecked)
        assert len(list(ws.pose_check_features_dir.glob("sift-*.npz"))) == (2 if on else 0)
    fixed = metas[True]["pose_check"][nbr.name]
    assert fixed["given_px"] > 0.5 > fixed["fitted_px"] and fixed["inliers"] >= posecheck.MIN_INLIERS
    R_new = np.asarray(fixed["cam_from_world"])[:, :3] @ ref.camera.R.T
    R_true = nbr.camera.R @ ref.camera.R.T
    assert _angle(R_new @ R_true.T) < 0.3  # swept with (nearly) the true relative rotation
    assert "pose_check" not in metas[False]
    assert "misses the images" in capsys.readouterr().err


def test_depth_says_when_a_pose_cannot_be_checked(pair, tmp_path, capsys):
    from deepmvs_cli.core.settings import DepthOptions, SelectOptions
    from deepmvs_cli.core.workspace import Workspace
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.select import run_select

    ref, nbr = pair
    blank = np.full_like(ref.image, 128)  # nothing to match: the given pose is used unchecked
    sample = PosedSample([ref.name, nbr.name], [blank, blank], [ref.camera, nbr.camera], [None, None])
    ws = Workspace(tmp_path / "ws")
    write_posed_workspace(ws, sample)
    run_select(ws, SelectOptions())
    opts = DepthOptions(max_disparity=1.0, num_disparities=8, image_height=0, num_neighbors=1)
    run_depth(ws, [ref.name], False, opts)
    err = capsys.readouterr().err
    assert f"neighbour {nbr.name} could not be checked" in " ".join(err.split())


def test_a_pose_missing_beyond_any_small_correction_is_kept_and_flagged(pair, tmp_path, capsys):
    import dataclasses
    import json

    from deepmvs_cli.core.settings import DepthOptions, SelectOptions
    from deepmvs_cli.core.workspace import Workspace
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from deepmvs_cli.fusion.cache import MapCache
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.select import run_select

    ref, nbr = pair
    D = _rot(0, 8.0)  # pitched by 8 degrees: more than the check may move a given pose
    off = Camera(nbr.camera.K, np.c_[D @ nbr.camera.R, D @ nbr.camera.t], nbr.camera.width, nbr.camera.height)
    chk = check_pair(ref.image, ref.camera, nbr.image, off)
    assert chk is not None and chk.given_px > posecheck.GIVEN_MISS_PX and chk.corrected is None
    sample = PosedSample([ref.name, nbr.name], [ref.image, nbr.image], [ref.camera, off], [None, None])
    opts = DepthOptions(max_disparity=1.0, num_disparities=16, image_height=0, num_neighbors=1)
    out = {}
    for on in (True, False):
        ws = Workspace(tmp_path / f"ws-{on}")
        write_posed_workspace(ws, sample)
        run_select(ws, SelectOptions())
        run_depth(ws, [ref.name], False, dataclasses.replace(opts, pose_check=on))
        with np.load(ws.depth_path(ref.name)) as z:
            out[on] = (json.loads(str(z["meta"])), z["disparity"], z["confidence"])
    meta, disp, conf = out[True]
    rec = meta["pose_check"][nbr.name]
    assert rec["corrected"] is False and "cam_from_world" not in rec and rec["given_px"] > 0.5
    assert "no small correction fits" in " ".join(capsys.readouterr().err.split())
    np.testing.assert_array_equal(disp, out[False][1])  # swept with the given pose either way
    np.testing.assert_array_equal(conf, out[False][2])
    assert MapCache(Workspace(tmp_path / "ws-True"), {0: ref.name}, 0.0, 1e9).swept(0) == {}  # given pose


def test_swept_poses_are_the_corrected_neighbours_only():
    chk = {"a": {"corrected": False}, "b": {"corrected": True, "cam_from_world": np.eye(3, 4).tolist()}}
    assert list(posecheck.swept_poses(chk)) == ["b"]
    old = {"b": {"cam_from_world": np.eye(3, 4).tolist()}}  # a map written before "corrected" existed
    assert list(posecheck.swept_poses(old)) == ["b"]
