"""Undistortion of a COLMAP model and its images to PINHOLE, COLMAP's geometry with OpenCV's warp.

COLMAP's undistorter (``pycolmap.undistort_images``) warps every pixel through its camera model in
plain C++ loops: 0.2 s per 1920 x 1440 photo on one core (10 s for 50 photos, as long as SIFT
extraction after the SfM changes of issue 25). This module keeps every geometric decision COLMAP's:
the undistorted camera of each camera is ``pycolmap.undistort_camera`` with the same options (its
size, focal length and principal point, ``max_image_size``), and the model's keypoints move exactly as
COLMAP's ``UndistortReconstruction`` moves them (``undistorted.img_from_cam(camera.cam_from_img(xy))``).
Only the pixel warp is OpenCV's: ``cv2.initUndistortRectifyMap`` + ``cv2.remap`` (bilinear, SIMD,
threads), 6x faster, the images within JPEG noise of COLMAP's (mean absolute difference 0.3 grey
levels on a 1920 x 1440 photo; tests/sfm/test_undistort.py compares maps, cameras and keypoints).

OpenCV's distortion model is COLMAP's for the models listed in :data:`OPENCV_DISTORTION`; a model
OpenCV does not express the same way (the fisheye and thin-prism models, FOV) sends the whole model to
COLMAP's undistorter instead (:func:`undistort_model` returns False for it).

Pixel convention: COLMAP puts pixel centres at +0.5 (the first pixel spans [0, 1)); OpenCV puts them
at integers. Both calibration matrices are shifted by -0.5 before the map is built, so map value m
means COLMAP's image coordinate m + 0.5. Images are read as COLMAP reads them (the stored pixel grid,
EXIF orientation ignored: ``core.images``) and written under the model's names in their own format;
JPEG at quality 100 as COLMAP writes them. EXIF metadata is not copied: the undistorted images have
their own intrinsics, and an Orientation tag would make viewers rotate an image its camera does not.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core.errors import InputError, PipelineError
from ..core.images import read_bgr

#: COLMAP camera model -> the OpenCV distortion vector (k1, k2, p1, p2[, k3, k4, k5, k6]) built from
#: its parameters after the intrinsics (COLMAP's parameter order; the formulas are the same).
OPENCV_DISTORTION: dict[str, Callable[[list[float]], list[float]]] = {
    "SIMPLE_PINHOLE": lambda p: [0.0, 0.0, 0.0, 0.0],
    "PINHOLE": lambda p: [0.0, 0.0, 0.0, 0.0],
    "SIMPLE_RADIAL": lambda p: [p[3], 0.0, 0.0, 0.0],
    "RADIAL": lambda p: [p[3], p[4], 0.0, 0.0],
    "OPENCV": lambda p: list(p[4:8]),
    "FULL_OPENCV": lambda p: [p[4], p[5], p[6], p[7], p[8], p[9], p[10], p[11]],
}
JPEG_QUALITY = 100  # COLMAP's undistorter writes JPEGs at 100


def _calibration(camera: Any) -> np.ndarray:
    """The 3 x 3 intrinsics of a COLMAP camera in OpenCV's pixel convention (centres at integers)."""
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def undistort_maps(camera: Any, undistorted: Any) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (fixed point) from ``camera`` (distorted, a model of
    :data:`OPENCV_DISTORTION`) to the PINHOLE camera ``undistorted``."""
    dist = np.asarray(OPENCV_DISTORTION[camera.model.name](list(camera.params)), dtype=np.float64)
    return cv2.initUndistortRectifyMap(
        _calibration(camera),
        dist,
        None,
        _calibration(undistorted),
        (int(undistorted.width), int(undistorted.height)),
        cv2.CV_16SC2,
    )


def observed_colors(image: Any, bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point3D ids, (n, 3) float RGB) of the image's observations of 3D points, sampled bilinearly in
    its (distorted) photo at the keypoints, COLMAP's ``ExtractColorsForAllImages`` rule: pixel centres
    at +0.5, so OpenCV's coordinate is xy - 0.5."""
    obs = [(p.point3D_id, p.xy) for p in image.get_observation_points2D()]
    if not obs:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    ids = np.array([o[0] for o in obs], dtype=np.int64)
    xy = np.array([o[1] for o in obs], dtype=np.float64) - 0.5
    h, w = bgr.shape[:2]  # COLMAP samples only where all four bilinear neighbours are in the photo
    inside = (xy >= 0).all(1) & (np.floor(xy[:, 0]) + 1 < w) & (np.floor(xy[:, 1]) + 1 < h)
    ids, xy = ids[inside], xy[inside].astype(np.float32)
    if ids.size == 0:
        return ids, np.zeros((0, 3))
    got = cv2.remap(
        bgr, xy[:, None, 0].copy(), xy[:, None, 1].copy(), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return ids, got[:, 0, ::-1].astype(np.float64)


def set_mean_colors(rec: Any, ids: np.ndarray, rgb: np.ndarray) -> None:
    """Each 3D point's colour := the mean of its observations' (``observed_colors``), as uint8."""
    if ids.size == 0:
        return
    uniq, inv = np.unique(ids, return_inverse=True)
    sums = np.zeros((uniq.size, 3))
    np.add.at(sums, inv, rgb)
    mean = np.clip(np.rint(sums / np.bincount(inv)[:, None]), 0, 255).astype(np.uint8)
    for pid, c in zip(uniq.tolist(), mean, strict=True):  # every id is one of the model's points
        rec.points3D[pid].color = c


def _write(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), img, params):
        raise PipelineError(f"cannot write the undistorted image {path}; check the free disk space")


def undistort_model(
    raw_dir: Path,
    images_dir: Path,
    out_dir: Path,
    max_image_size: int,
    num_threads: int = -1,
    progress: Callable[[int], None] | None = None,
) -> bool:
    """Undistort the model in ``raw_dir`` and its images (from ``images_dir``) into
    ``out_dir/{images,sparse}``, the layout ``pycolmap.undistort_images(output_type="COLMAP")`` writes.

    Returns False, writing nothing, when a camera's model is not in :data:`OPENCV_DISTORTION` (the
    caller then runs COLMAP's undistorter). ``progress`` is called with the number of images done.

    The 3D points get their colours here, from the photos this step decodes anyway (COLMAP's mean
    over the observations, as the mapper's ``extract_colors`` computes it; ``sfm`` turns that off,
    which read every photo a second time: 2-3 s of mapping for 50 photos of 1920 x 1440).
    """
    import pycolmap

    rec = pycolmap.Reconstruction(str(raw_dir))
    if any(c.model.name not in OPENCV_DISTORTION for c in rec.cameras.values()):
        return False
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = int(max_image_size)
    distorted = {
        cid: pycolmap.Camera(
            model=cam.model_name, width=cam.width, height=cam.height, params=list(cam.params), camera_id=cid
        )
        for cid, cam in rec.cameras.items()
    }
    undistorted = {}
    for cid, cam in distorted.items():
        und = pycolmap.undistort_camera(options, cam)
        und.camera_id = cid
        undistorted[cid] = und

    images = [rec.images[i] for i in rec.reg_image_ids()]
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def warp(image: Any) -> tuple[np.ndarray, np.ndarray]:
        cid = image.camera_id
        cam = distorted[cid]
        src = read_bgr(
            images_dir / image.name, "the photo SfM used is gone; restore it and rerun `deepmvs sfm`"
        )
        if src.shape[:2] != (cam.height, cam.width):
            raise InputError(
                f"{images_dir / image.name} is {src.shape[1]} x {src.shape[0]} pixels but its camera is "
                f"{cam.width} x {cam.height}: the photo changed since SfM; rerun `deepmvs sfm`"
            )
        # a camera of its own (the usual case): its map is built here and dropped (17 MB at 2.8 MP)
        m1, m2 = maps[cid] if cid in maps else undistort_maps(cam, undistorted[cid])
        _write(out_dir / "images" / image.name, cv2.remap(src, m1, m2, cv2.INTER_LINEAR))
        return observed_colors(image, src)

    threads = max(1, (cv2.getNumberOfCPUs() if num_threads <= 0 else num_threads))
    # one camera per photo is the usual case (CameraMode.AUTO); a shared camera's map is built once
    users: dict[int, int] = {}
    for i in images:
        users[i.camera_id] = users.get(i.camera_id, 0) + 1
    for cid, n in users.items():
        if n > 1:
            maps[cid] = undistort_maps(distorted[cid], undistorted[cid])
    colors = []
    with ThreadPoolExecutor(threads) as pool:
        for done, got in enumerate(pool.map(warp, images), 1):
            colors.append(got)
            if progress is not None:
                progress(done)
    if colors:
        set_mean_colors(rec, np.concatenate([c[0] for c in colors]), np.concatenate([c[1] for c in colors]))

    # the model: PINHOLE cameras, keypoints moved through both cameras (COLMAP's UndistortReconstruction)
    for cid, und in undistorted.items():
        rec.cameras[cid] = und
    for image in images:
        n = image.num_points2D()
        if n == 0:
            continue
        xy = np.array([p.xy for p in image.points2D], dtype=np.float64)
        new = undistorted[image.camera_id].img_from_cam(
            np.concatenate([distorted[image.camera_id].cam_from_img(xy), np.ones((n, 1))], axis=1)
        )
        for i in range(n):
            image.points2D[i].xy = new[i]
    (out_dir / "sparse").mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out_dir / "sparse"))
    return True
