"""sfm.undistort (COLMAP's cameras and keypoints, OpenCV's warp) against COLMAP's own undistorter."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from deepmvs_cli.core.errors import InputError  # noqa: E402
from deepmvs_cli.sfm.undistort import OPENCV_DISTORTION, undistort_maps, undistort_model  # noqa: E402

W, H = 96, 72
PARAMS = {
    "SIMPLE_PINHOLE": [80.0, 48.0, 36.0],
    "PINHOLE": [80.0, 84.0, 47.0, 37.0],
    "SIMPLE_RADIAL": [80.0, 48.0, 36.0, -0.12],
    "RADIAL": [80.0, 48.0, 36.0, -0.1, 0.03],
    "OPENCV": [80.0, 83.0, 47.5, 35.5, -0.1, 0.02, 0.003, -0.002],
    "FULL_OPENCV": [80.0, 83.0, 47.5, 35.5, -0.1, 0.02, 0.003, -0.002, 0.01, 0.05, -0.01, 0.004],
}


def _camera(model: str, cid: int = 1):
    return pycolmap.Camera(model=model, width=W, height=H, params=PARAMS[model], camera_id=cid)


def _undistorted(cam, max_size: int = 2000):
    o = pycolmap.UndistortCameraOptions()
    o.max_image_size = max_size
    return pycolmap.undistort_camera(o, cam)


@pytest.mark.parametrize("model", sorted(OPENCV_DISTORTION))
@pytest.mark.parametrize("max_size", [2000, 60])
def test_opencv_map_is_colmaps_camera_model(model: str, max_size: int) -> None:
    """Each OpenCV map sends an undistorted pixel where COLMAP's own camera functions send it."""
    cam = _camera(model)
    und = _undistorted(cam, max_size)
    m1, m2 = undistort_maps(cam, und)
    mx, my = cv2.convertMaps(m1, m2, cv2.CV_32FC1)
    u, v = np.meshgrid(np.arange(und.width) + 0.5, np.arange(und.height) + 0.5)
    n = und.cam_from_img(np.stack([u.ravel(), v.ravel()], 1))
    d = cam.img_from_cam(np.concatenate([n, np.ones((len(n), 1))], 1)) - 0.5  # OpenCV's pixel centres
    assert np.abs(mx.ravel() - d[:, 0]).max() <= 1 / 32 + 1e-3  # the fixed-point map's 1/32 px step
    assert np.abs(my.ravel() - d[:, 1]).max() <= 1 / 32 + 1e-3


def _model(
    tmp: Path, model: str, n_images: int = 2, ext: str = ".jpg", shared: bool = False
) -> tuple[Path, Path]:
    rng = np.random.default_rng(3)
    rec = pycolmap.Reconstruction()
    images = tmp / "photos"
    images.mkdir()
    for i in range(1, n_images + 1):
        cid = 1 if shared else i
        if cid not in rec.cameras:
            rec.add_camera_with_trivial_rig(_camera(model, cid))
        pts = pycolmap.Point2DList([pycolmap.Point2D(rng.uniform([0, 0], [W, H])) for _ in range(20)])
        im = pycolmap.Image(name=f"img{i}{ext}", camera_id=cid, image_id=i, points2D=pts)
        rec.add_image_with_trivial_frame(
            im, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), [0.1 * i, 0, 0])
        )
        noise = cv2.GaussianBlur(rng.uniform(0, 255, (H, W, 3)).astype(np.float32), (0, 0), 2)
        cv2.imwrite(str(images / f"img{i}{ext}"), np.clip((noise - 128) * 4 + 128, 0, 255).astype(np.uint8))
    raw = tmp / "raw"
    raw.mkdir()
    rec.write_binary(str(raw))
    return raw, images


@pytest.mark.parametrize(("model", "shared"), [("SIMPLE_RADIAL", False), ("OPENCV", False), ("RADIAL", True)])
def test_matches_colmaps_undistorter(tmp_path: Path, model: str, shared: bool) -> None:
    """Cameras and keypoints exactly, pixels within interpolation and JPEG noise of COLMAP's output
    (one camera per photo, or one camera for all)."""
    raw, images = _model(tmp_path, model, n_images=3 if shared else 2, shared=shared)
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    assert undistort_model(raw, images, ours, 2000, 1)
    o = pycolmap.UndistortCameraOptions()
    o.max_image_size = 2000
    pycolmap.undistort_images(theirs, raw, images, output_type="COLMAP", undistort_options=o, num_threads=1)
    a, b = pycolmap.Reconstruction(str(ours / "sparse")), pycolmap.Reconstruction(str(theirs / "sparse"))
    assert sorted(a.cameras) == sorted(b.cameras)
    for cid in b.cameras:
        ca, cb = a.cameras[cid], b.cameras[cid]
        assert (
            (ca.model_name, ca.width, ca.height)
            == (cb.model_name, cb.width, cb.height)
            == ("PINHOLE", ca.width, ca.height)
        )
        np.testing.assert_allclose(ca.params, cb.params, rtol=0, atol=1e-12)
    for im in b.images.values():
        mine = a.find_image_with_name(im.name)
        xa = np.array([p.xy for p in mine.points2D])
        xb = np.array([p.xy for p in im.points2D])
        np.testing.assert_allclose(xa, xb, rtol=0, atol=1e-9)
        assert (
            np.abs(
                xa
                - np.array(
                    [p.xy for p in pycolmap.Reconstruction(str(raw)).find_image_with_name(im.name).points2D]
                )
            ).max()
            > 0.01
        )
        pa = cv2.imread(str(ours / "images" / im.name)).astype(float)
        pb = cv2.imread(str(theirs / "images" / im.name)).astype(float)
        assert pa.shape == pb.shape
        inner = (slice(2, -2), slice(2, -2))  # the blank border: both leave it black, its edge may differ
        assert np.abs(pa[inner] - pb[inner]).mean() < 1.5
        plain = cv2.resize(cv2.imread(str(images / im.name)), (pa.shape[1], pa.shape[0])).astype(float)
        assert (
            np.abs(pa[inner] - plain[inner]).mean() > 3 * np.abs(pa[inner] - pb[inner]).mean()
        )  # it did warp


def test_png_stays_png_and_size_is_capped(tmp_path: Path) -> None:
    raw, images = _model(tmp_path, "RADIAL", n_images=1, ext=".png")
    assert undistort_model(raw, images, tmp_path / "out", 50, 2)
    out = cv2.imread(str(tmp_path / "out" / "images" / "img1.png"))
    cam = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse")).cameras[1]
    assert max(cam.width, cam.height) <= 50 and out.shape[:2] == (cam.height, cam.width)


def test_model_opencv_cannot_express_goes_to_colmap(tmp_path: Path) -> None:
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model="OPENCV_FISHEYE", width=W, height=H, params=[80, 80, 48, 36, 0.1, 0, 0, 0], camera_id=1
        )
    )
    rec.add_image_with_trivial_frame(
        pycolmap.Image(name="a.jpg", camera_id=1, image_id=1), pycolmap.Rigid3d()
    )
    raw = tmp_path / "raw"
    raw.mkdir()
    rec.write_binary(str(raw))
    assert not undistort_model(raw, tmp_path, tmp_path / "out", 2000)
    assert not (tmp_path / "out").exists()


def test_photo_of_another_size_is_one_clear_error(tmp_path: Path) -> None:
    raw, images = _model(tmp_path, "SIMPLE_RADIAL", n_images=1)
    cv2.imwrite(str(images / "img1.jpg"), np.zeros((H + 8, W, 3), np.uint8))
    with pytest.raises(InputError, match=r"img1\.jpg is 96 x 80 pixels but its camera is 96 x 72"):
        undistort_model(raw, images, tmp_path / "out", 2000)


def test_an_unwritable_image_is_one_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from deepmvs_cli.core.errors import PipelineError

    raw, images = _model(tmp_path, "SIMPLE_RADIAL", n_images=1)
    monkeypatch.setattr(cv2, "imwrite", lambda *a, **k: False)  # what a full disk gives
    with pytest.raises(PipelineError, match=r"cannot write the undistorted image .*img1.jpg; check the"):
        undistort_model(raw, images, tmp_path / "out", 2000)


def test_point_colours_are_colmaps_mean_over_the_observations(tmp_path: Path) -> None:
    """The mapper no longer reads the photos back for colours: the undistortion samples them, the same
    bilinear mean over each point's observations as COLMAP's ``ExtractColorsForAllImages``."""
    raw, images = _model(tmp_path, "SIMPLE_RADIAL", n_images=2)
    rec = pycolmap.Reconstruction(str(raw))
    for k in range(12):  # points seen by both photos (keypoint k of each), and some by one only
        pid = rec.add_point3D(np.array([0.0, 0.0, 2.0 + k]), pycolmap.Track(), np.zeros(3, np.uint8))
        for iid in (1, 2) if k < 8 else (1 + k % 2,):
            rec.add_observation(pid, pycolmap.TrackElement(iid, k))
    rec.write_binary(str(raw))
    assert undistort_model(raw, images, tmp_path / "out", 2000, 2)
    ours = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse"))
    theirs = pycolmap.Reconstruction(str(raw))
    theirs.extract_colors_for_all_images(str(images))
    assert sorted(ours.points3D) == sorted(theirs.points3D)
    got = np.array([ours.points3D[p].color for p in sorted(ours.points3D)], dtype=int)
    want = np.array([theirs.points3D[p].color for p in sorted(theirs.points3D)], dtype=int)
    assert want.std() > 10  # a textured photo: the colours differ between points
    assert np.abs(got - want).max() <= 1  # rounding of the mean
