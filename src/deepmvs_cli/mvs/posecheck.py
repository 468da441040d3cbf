"""Checking each neighbour's given pose against the images before the plane sweep.

Given poses are often a little off: RGB-D SLAM drift, a time offset between the colour frames and
the pose stream, a rig calibrated once. A plane sweep with a relative pose that misses the images by
a few pixels answers whole regions at the wrong depth, and with a small baseline a few pixels are
most of the disparity range. On the DeMoN dev pairs the given relative pose of the SUN3D and TUM
RGB-D samples misses their own SIFT matches by 1.0-8.6 px (median Sampson distance), where the MVS
and synthetic samples' poses fit them to 0.1-0.2 px (``benchmarks/pose_check.py``).

For each (reference, neighbour) pair: SIFT features and a ratio-test match (OpenCV), the essential
matrix by RANSAC (OpenCV's USAC, five-point solver) in normalised coordinates for the inliers, and
the given relative pose moved as little as those inliers need (:func:`refine_relative_pose`). Only
where the given pose clearly misses the matches and the moved one fits them (:data:`GIVEN_MISS_PX`,
:data:`FIT_RATIO`, at least :data:`MIN_INLIERS` inliers, a bounded change) the neighbour is swept
with the corrected camera: the new relative rotation and translation direction with the given
translation length (the metric scale stays the given one) and the given intrinsics; the reference
camera is never changed, so the map stays in its frame. On 19 posed RGB-D pairs of
``../shared/data/train`` the check takes abs_rel from 0.359 to 0.227 and leaves the exactly posed
(rendered) pairs alone.

Conventions: ``Camera.K`` and OpenCV keypoints both put pixel centres at integer coordinates;
``cam_from_world`` maps world points to camera coordinates (x' = R x + t).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..core import console
from ..core.camera import Camera
from ..core.workspace import Workspace, atomic_path

#: The given pose "misses" the matches above this median Sampson distance (px) ...
GIVEN_MISS_PX = 0.5
#: ... and is replaced only if the estimated pose's median is at most this fraction of it,
FIT_RATIO = 0.5
#: with at least this many RANSAC inliers. Fewer are not enough: on 21 posed RGB-D pairs of the real
#: training sequences with 15-29 inliers a minimum of 15 takes abs_rel from 0.399 to 0.375, but on 12
#: such pairs of the rendered TartanAir sequence (exact poses; its few inliers include wrong matches
#: that "miss" the exact pose by 0.5-6 px) from 0.249 to 0.485 (docs/experiments.md, pose check),
MIN_INLIERS = 30
#: and a change of at most this many degrees of rotation / translation direction.
MAX_ROTATION_CHANGE = 5.0
MAX_DIRECTION_CHANGE = 45.0
#: The corrected pose is the given one moved as little as the matches need: least squares on their
#: Sampson distances plus a prior of this standard deviation (radians) on the rotation change and on
#: the translation direction's change. Chosen on 19 posed RGB-D pairs of ../shared/data/train
#: (benchmarks/pose_check.py --train): abs_rel 0.359 without the check, 0.227 with this prior, 0.243
#: starting from RANSAC's pose without one (with a small baseline the matches hardly fix the
#: translation direction, and RANSAC's varies by 10-20 degrees between samples).
PRIOR_ROTATION = np.radians(0.5)
PRIOR_DIRECTION = np.radians(5.0)
#: Features per image; images are matched at most this many pixels on their long side.
NUM_FEATURES = 4000
MAX_SIDE = 1024
_CACHE_SIZE = 32


@dataclass(frozen=True)
class PoseCheck:
    """One neighbour's check: median Sampson distances (px, over the RANSAC inliers) of the given
    and the corrected relative pose, the inlier count, the changes, and the corrected neighbour
    camera (None: the given one is kept). Where the given pose fits (at most ``GIVEN_MISS_PX``) it is
    not refined: ``fitted_px`` equals ``given_px`` and the changes are 0."""

    inliers: int
    given_px: float
    fitted_px: float
    rotation_change: float
    direction_change: float
    corrected: Camera | None


def swept_poses(pose_check: dict[str, Any]) -> dict[str, np.ndarray]:
    """Neighbour name -> the corrected ``cam_from_world`` (3, 4) it was swept with, from a map's
    ``pose_check`` meta (entries of neighbours kept at their given pose have no pose)."""
    return {
        n: np.asarray(v["cam_from_world"], np.float64).reshape(3, 4)
        for n, v in pose_check.items()
        if "cam_from_world" in v
    }


_features: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()


def _grey(rgb: np.ndarray) -> tuple[np.ndarray, float]:
    g = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    scale = min(1.0, MAX_SIDE / max(g.shape))
    if scale < 1.0:
        size = (round(g.shape[1] * scale), round(g.shape[0] * scale))
        g = cv2.resize(g, size, interpolation=cv2.INTER_AREA)
    return g, scale


def _cache_file(cache_dir: Path, key: tuple) -> Path:
    digest = hashlib.blake2b(repr(key).encode(), digest_size=16).hexdigest()
    return cache_dir / f"sift-{MAX_SIDE}-{NUM_FEATURES}-{digest}.npz"


def _load_cached(path: Path) -> tuple[np.ndarray, np.ndarray, float] | None:
    try:
        with np.load(path) as z:
            raw, desc, scale = z["keypoints"], z["descriptors"], float(z["scale"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None  # absent, or left unreadable by a crash: computed again
    if raw.ndim != 2 or raw.shape[1] != 2 or desc.shape != (len(raw), 128) or desc.dtype != np.uint8:
        return None
    return raw, desc, scale


def _store(path: Path, raw: np.ndarray, desc: np.ndarray, scale: float) -> None:
    # a cache: a workspace that cannot take it (read-only, full) only loses the saving
    with contextlib.suppress(OSError), atomic_path(path) as tmp:
        np.savez(tmp, keypoints=raw, descriptors=desc, scale=np.float64(scale))


def features(rgb: np.ndarray, cache_dir: Path | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) SIFT keypoints in ``rgb``'s pixel coordinates and their (n, 128) descriptors; cached by
    the image's content, in memory (an image is the neighbour of several references in one
    ``depth --all``) and, with ``cache_dir``, on disk: the processes of a Ray or ``--shard`` run and
    later ``depth`` runs of the workspace compute each image's features once. OpenCV's SIFT
    descriptors are whole numbers in 0-255, so they are stored as bytes without loss."""
    rgb = np.ascontiguousarray(rgb)
    key = (rgb.shape, str(rgb.dtype), hashlib.blake2b(rgb.data, digest_size=16).digest())
    if key in _features:
        _features.move_to_end(key)
        return _features[key]
    path = None if cache_dir is None else _cache_file(cache_dir, key)
    hit = None if path is None else _load_cached(path)
    if hit is None:
        g, scale = _grey(rgb)
        kps, desc = cv2.SIFT_create(NUM_FEATURES).detectAndCompute(g, None)
        raw = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        desc = np.zeros((0, 128), np.float32) if desc is None else desc
        desc8 = desc.astype(np.uint8)
        if path is not None and np.array_equal(desc8, desc):  # bytes hold them exactly: kept on disk
            _store(path, raw, desc8, scale)
    else:
        raw, desc8, scale = hit
        desc = desc8.astype(np.float32)
    # keypoints of a resized image: back to full-resolution pixel centres
    pts = (raw.astype(np.float64) + 0.5) / scale - 0.5
    _features[key] = (pts, desc)
    while len(_features) > _CACHE_SIZE:
        _features.popitem(last=False)
    return _features[key]


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def sampson_px(F: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """First-order geometric (Sampson) distance, in pixels, of the correspondences a <-> b (n, 2) to
    the fundamental matrix F (b^T F a = 0)."""
    return np.abs(_signed_sampson(F, np.c_[a, np.ones(len(a))].T, np.c_[b, np.ones(len(b))].T))


def _fundamental(K1: np.ndarray, K2: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.linalg.inv(K2).T @ _skew(t) @ R @ np.linalg.inv(K1)


def _signed_sampson(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    Fx1 = F @ x1
    Ftx2 = F.T @ x2
    num = np.sum(x2 * Fx1, 0)
    return num / np.sqrt(np.maximum(Fx1[0] ** 2 + Fx1[1] ** 2 + Ftx2[0] ** 2 + Ftx2[1] ** 2, 1e-300))


def refine_relative_pose(
    K1: np.ndarray, K2: np.ndarray, R: np.ndarray, t: np.ndarray, a: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Move a relative pose (R, t) as little as the correspondences a <-> b (pixels) need: least
    squares (scipy, robust soft-L1 loss at 1 px) on their Sampson distances plus the priors
    :data:`PRIOR_ROTATION` / :data:`PRIOR_DIRECTION` on a rotation increment and on the change of
    the translation direction. Returns (R', unit t'). Hand-written because OpenCV has no calibrated
    two-view pose refinement and pycolmap's bundle adjustment needs triangulated tracks, which a
    pose a few pixels off does not give (they are filtered against that pose)."""
    from scipy.optimize import least_squares

    t = t / np.linalg.norm(t)
    u1 = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
    u1 /= np.linalg.norm(u1)
    u2 = np.cross(t, u1)
    x1 = np.c_[a, np.ones(len(a))].T
    x2 = np.c_[b, np.ones(len(b))].T

    def pose(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dR, _ = cv2.Rodrigues(p[:3])
        tt = t + p[3] * u1 + p[4] * u2
        return dR @ R, tt / np.linalg.norm(tt)

    def res(p: np.ndarray) -> np.ndarray:
        Rp, tp = pose(p)
        return _signed_sampson(_fundamental(K1, K2, Rp, tp), x1, x2)

    def res_prior(p: np.ndarray) -> np.ndarray:
        return np.r_[res(p), p[:3] / PRIOR_ROTATION, p[3:] / PRIOR_DIRECTION]

    sol = least_squares(res_prior, np.zeros(5), loss="soft_l1", f_scale=1.0, method="trf", x_scale=1e-2)
    return pose(sol.x)


def _angle(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def has_baseline(ref_cam: Camera, nbr_cam: Camera) -> bool:
    """Whether the two cameras are apart: a pure rotation has no epipolar geometry to check."""
    return float(np.linalg.norm(nbr_cam.relative_to(ref_cam)[1])) > 1e-12


def _ratio_matches(
    pa: np.ndarray, da: np.ndarray, pb: np.ndarray, db: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints of a and b whose descriptors pass Lowe's ratio test (0.8) as (n, 2) arrays."""
    if len(pa) < 1 or len(pb) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    # nearest two descriptors and Lowe's ratio test; torch.cdist is OpenCV's brute-force L2 matcher
    # in one matrix product (22 against 54 ms for 1,200 x 1,200 SIFT descriptors)
    dist = torch.cdist(*(torch.from_numpy(np.ascontiguousarray(d, np.float32)) for d in (da, db)))
    two, idx = dist.topk(2, dim=1, largest=False)
    good = (two[:, 0] < 0.8 * two[:, 1]).numpy()
    return pa[good], pb[idx[:, 0].numpy()[good]]


def matched_depths(
    ref_rgb: np.ndarray,
    ref_cam: Camera,
    nbr_rgb: np.ndarray,
    nbr_cam: Camera,
    cache_dir: Path | None = None,
    max_px: float = 1.0,
) -> np.ndarray:
    """Depths in ``ref_cam`` of the SIFT matches of the two images that ``nbr_cam``'s pose explains
    (Sampson distance under ``max_px``), triangulated with the two cameras (OpenCV's linear
    triangulation); only points in front of both that reproject within ``2 max_px`` in both. For a
    view without sparse points: ``depth``'s disparity range from what the images themselves match."""
    if not has_baseline(ref_cam, nbr_cam):
        return np.zeros(0)
    a, b = _ratio_matches(*features(ref_rgb, cache_dir), *features(nbr_rgb, cache_dir))
    if len(a) == 0:
        return np.zeros(0)
    R, t = nbr_cam.relative_to(ref_cam)
    keep = sampson_px(_fundamental(ref_cam.K, nbr_cam.K, R, t), a, b) < max_px
    a, b = a[keep], b[keep]
    if len(a) == 0:
        return np.zeros(0)
    P1 = ref_cam.K @ ref_cam.cam_from_world
    P2 = nbr_cam.K @ nbr_cam.cam_from_world
    X = cv2.triangulatePoints(P1, P2, a.T.astype(np.float64), b.T.astype(np.float64))
    ok = np.abs(X[3]) > 1e-12
    X = (X[:3, ok] / X[3, ok]).T
    a, b = a[ok], b[ok]
    ua, za = ref_cam.project(X)
    ub, zb = nbr_cam.project(X)
    good = (za > 0) & (zb > 0)
    good &= np.linalg.norm(ua - a, axis=1) < 2 * max_px
    good &= np.linalg.norm(ub - b, axis=1) < 2 * max_px
    return za[good]


def check_pair(
    ref_rgb: np.ndarray,
    ref_cam: Camera,
    nbr_rgb: np.ndarray,
    nbr_cam: Camera,
    cache_dir: Path | None = None,
) -> PoseCheck | None:
    """Check ``nbr_cam``'s pose relative to ``ref_cam`` against the two images (each at its camera's
    size). None where there are too few matches to tell, or no baseline (a pure rotation has no
    epipolar geometry to check against). ``cache_dir``: where the images' features are kept
    (:func:`features`)."""
    if not has_baseline(ref_cam, nbr_cam):
        return None
    R_given, t_given = nbr_cam.relative_to(ref_cam)
    length = float(np.linalg.norm(t_given))
    pa, da = features(ref_rgb, cache_dir)
    pb, db = features(nbr_rgb, cache_dir)
    if len(pa) < MIN_INLIERS or len(pb) < MIN_INLIERS:  # (also: at least two to match against)
        return None
    a, b = _ratio_matches(pa, da, pb, db)
    if len(a) < MIN_INLIERS:
        return None
    K1, K2 = ref_cam.K, nbr_cam.K
    na = cv2.undistortPoints(a.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
    nb = cv2.undistortPoints(b.reshape(-1, 1, 2), K2, None).reshape(-1, 2)
    f = (K1[0, 0] + K1[1, 1] + K2[0, 0] + K2[1, 1]) / 4.0  # RANSAC's 1 px in normalised units
    # OpenCV's USAC (its RANSAC framework, five-point minimal solver, seeded per call: the same
    # images give the same answer). Plain cv2.RANSAC aborts the whole estimation on one degenerate
    # minimal sample (an assertion in its polynomial solver) on 2 of the 12 DeMoN dev pairs.
    try:
        E, mask = cv2.findEssentialMat(na, nb, np.eye(3), cv2.USAC_DEFAULT, 0.999, 1.0 / f)
        if E is None or E.shape != (3, 3) or mask is None:
            return None
    except cv2.error:  # a degenerate configuration (e.g. every match on one line)
        return None
    inl = mask.ravel() > 0
    if inl.sum() < MIN_INLIERS:
        return None
    given = float(np.median(sampson_px(_fundamental(K1, K2, R_given, t_given), a[inl], b[inl])))
    if given <= GIVEN_MISS_PX:  # the given pose fits: nothing to correct (and no refinement to pay)
        return PoseCheck(int(inl.sum()), given, given, 0.0, 0.0, None)
    # RANSAC's pose only tells the inliers apart; the correction starts from the given pose
    try:
        R_est, t_est = refine_relative_pose(K1, K2, R_given, t_given, a[inl], b[inl])
    except (ValueError, np.linalg.LinAlgError):  # non-finite residuals of a degenerate set: no verdict
        return None
    if not (np.all(np.isfinite(R_est)) and np.all(np.isfinite(t_est))):
        return None
    fitted = float(np.median(sampson_px(_fundamental(K1, K2, R_est, t_est), a[inl], b[inl])))
    rot = _angle(R_est @ R_given.T)
    cosd = float(t_est @ t_given) / length
    direction = float(np.degrees(np.arccos(np.clip(cosd, -1.0, 1.0))))
    corrected = None
    if fitted <= FIT_RATIO * given and rot <= MAX_ROTATION_CHANGE and direction <= MAX_DIRECTION_CHANGE:
        R_new = R_est @ ref_cam.R
        t_new = R_est @ ref_cam.t + length * t_est
        corrected = Camera(nbr_cam.K, np.c_[R_new, t_new], nbr_cam.width, nbr_cam.height)
    return PoseCheck(int(inl.sum()), given, fitted, rot, direction, corrected)


def poses_from_mapping(ws: Workspace) -> bool:
    """Whether ``deepmvs sfm`` estimated this workspace's poses from its images (incremental mapping
    with bundle adjustment, no ``--known-poses``): they fit the images by construction, so the pose
    check is skipped. Given poses (``--known-poses``, a written posed workspace) are checked."""
    try:
        log = json.loads(ws.log_path("sfm").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(log, dict) and not (log.get("options") or {}).get("known_poses")


def _check_record(chk) -> dict[str, Any]:  # noqa: ANN001 - a posecheck.PoseCheck
    return {
        "given_px": round(chk.given_px, 3),
        "fitted_px": round(chk.fitted_px, 3),
        "inliers": chk.inliers,
        "rotation_change_deg": round(chk.rotation_change, 3),
        "direction_change_deg": round(chk.direction_change, 2),
    }


def checked_cameras(
    ref,  # noqa: ANN001 - a sparse.View
    ref_rgb: np.ndarray,
    nviews: list,
    nbr_rgbs: list,
    corrected: dict[str, Any],
    cache_dir: Path | None = None,
) -> list[Camera]:
    """The neighbours' cameras for the sweep: the given ones, or where :mod:`posecheck` finds a
    given relative pose that misses the images, the corrected one (logged, and recorded in
    ``corrected``: neighbour name -> its check and the ``cam_from_world`` swept with, which the map's
    meta keeps so the consistency pass compares the views the way they were swept). A given pose that
    misses while no bounded correction fits is kept, warned about and recorded with ``"corrected":
    false`` (no pose)."""
    from .posecheck import GIVEN_MISS_PX, MIN_INLIERS, check_pair, has_baseline

    cams = []
    for v, rgb in zip(nviews, nbr_rgbs, strict=True):
        chk = check_pair(ref_rgb, ref.camera, rgb, v.camera, cache_dir)
        if chk is not None and chk.corrected is not None:
            console.warn(
                f"depth: {ref.name}: the given pose of neighbour {v.name} misses the images by "
                f"{chk.given_px:.2f} px (median Sampson distance, {chk.inliers} SIFT inliers); sweeping with "
                f"the re-estimated relative pose ({chk.fitted_px:.2f} px; rotation {chk.rotation_change:.2f} "
                f"deg, direction {chk.direction_change:.1f} deg changed, given scale; "
                "--no-pose-check keeps it)"
            )
            cams.append(chk.corrected)
            corrected[v.name] = {"corrected": True, "cam_from_world": chk.corrected.cam_from_world.tolist()}
            corrected[v.name].update(_check_record(chk))
        elif chk is not None and chk.given_px > GIVEN_MISS_PX:
            console.warn(
                f"depth: {ref.name}: the given pose of neighbour {v.name} misses the images by "
                f"{chk.given_px:.2f} px (median Sampson distance, {chk.inliers} SIFT inliers) and no small "
                f"correction fits them (the best moves rotation {chk.rotation_change:.2f} deg, direction "
                f"{chk.direction_change:.1f} deg, to {chk.fitted_px:.2f} px); sweeping with the given pose: "
                "the map may be off as a whole (or the matches are wrong: repeated texture)"
            )
            corrected[v.name] = {"corrected": False, **_check_record(chk)}
            cams.append(v.camera)
        else:
            if chk is None and has_baseline(ref.camera, v.camera):  # apart, yet not checkable
                console.warn(
                    f"depth: {ref.name}: the given pose of neighbour {v.name} could not be checked against "
                    f"the images (fewer than {MIN_INLIERS} SIFT matches fit one relative pose); an error "
                    "in it would go unnoticed"
                )
            cams.append(v.camera)
    return cams
