"""Reading and writing COLMAP sparse models through pycolmap, as plain numpy views.

Convention: every pose here is ``cam_from_world``; every ``Camera.K`` uses the array-index pixel
convention (see :mod:`deepmvs_cli.core.camera`); conversion to COLMAP's convention happens only here.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.camera import Camera, K_to_colmap
from ..core.errors import InputError
from ..core.workspace import is_colmap_model


@dataclass
class View:
    """One registered image of a model.

    Attributes:
        image_id: COLMAP image id.
        name: image name, relative to the image folder (may contain '/').
        camera: posed pinhole camera (array-index pixel convention).
        point3D_ids: sorted unique ids of the sparse points this image observes.
    """

    image_id: int
    name: str
    camera: Camera
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class SparseModel:
    """Registered views (sorted by id) and sparse points (ids and world xyz)."""

    views: list[View]
    point_ids: np.ndarray  # (M,) int64
    points: np.ndarray  # (M, 3) float64, world coordinates

    def view(self, image_id: int) -> View:
        for v in self.views:
            if v.image_id == image_id:
                return v
        raise KeyError(image_id)

    def by_name(self, name: str) -> View:
        for v in self.views:
            if v.name == name:
                return v
        raise KeyError(name)

    def points_of(self, view: View) -> np.ndarray:
        """(K, 3) world coordinates of the sparse points ``view`` observes."""
        if len(self.point_ids) == 0 or len(view.point3D_ids) == 0:
            return np.zeros((0, 3))
        idx = np.clip(np.searchsorted(self.point_ids, view.point3D_ids), 0, len(self.point_ids) - 1)
        ok = self.point_ids[idx] == view.point3D_ids
        return self.points[idx[ok]]


MODEL_FILES = "cameras/images/points3D .bin or .txt"


def require_colmap_model(path: Path, what: str = "") -> Path:
    """``path`` when :func:`is_colmap_model`, else an :class:`InputError` naming it (``what`` prefixes the
    name, e.g. ``"known poses "``) and the files expected."""
    if not is_colmap_model(path):
        raise InputError(f"{what}{path} is not a COLMAP model folder (expected {MODEL_FILES})")
    return Path(path)


def read_model(path: Path, require_pinhole: bool = True) -> SparseModel:
    """Read a COLMAP model folder (binary or text) with registered images.

    Raises:
        InputError: the folder holds no readable model, or (``require_pinhole``) a camera has distortion.
    """
    import pycolmap

    path = require_colmap_model(path)
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError on corrupt files
        raise InputError(f"cannot read the COLMAP model in {path}: {exc}") from exc
    views: list[View] = []
    for image_id in sorted(rec.reg_image_ids()):
        im = rec.image(image_id)
        cam = rec.camera(im.camera_id)
        if require_pinhole and cam.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise InputError(
                f"{path}: camera {im.camera_id} is {cam.model_name}; dense steps need an undistorted "
                "PINHOLE model (run `deepmvs sfm`, which undistorts)"
            )
        # only the observations (keypoints with a 3-D point): 0.20 -> 0.12 s for 50 images
        ids = np.array(sorted({int(p.point3D_id) for p in im.get_observation_points2D()}), dtype=np.int64)
        views.append(View(int(image_id), im.name, Camera.from_pycolmap(im, cam), ids))
    pids = np.array(sorted(rec.point3D_ids()), dtype=np.int64)
    pts = np.array([rec.point3D(int(i)).xyz for i in pids], dtype=np.float64).reshape(-1, 3)
    return SparseModel(views, pids, pts)


def add_camera_copy(rec, cam) -> None:  # noqa: ANN001 - pycolmap.Reconstruction, pycolmap.Camera
    """Add a copy of ``cam`` (same id, model, size and parameters) to ``rec`` unless it has that id."""
    import pycolmap

    if cam.camera_id not in rec.cameras:
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(
                model=cam.model_name,
                width=cam.width,
                height=cam.height,
                params=list(cam.params),
                camera_id=cam.camera_id,
            )
        )


def write_model(
    path: Path,
    names: Sequence[str],
    cameras: Sequence[Camera],
    image_ids: Iterable[int] | None = None,
    text: bool = False,
) -> None:
    """Write posed PINHOLE images (no points) as a COLMAP model folder; one camera per image.

    Used for synthetic ground truth and for imported poses. ``image_ids`` default to 1..N.
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    ids = list(image_ids) if image_ids is not None else list(range(1, len(names) + 1))
    for image_id, name, cam in zip(ids, names, cameras, strict=True):
        Kc = K_to_colmap(cam.K)
        pc = pycolmap.Camera(
            model="PINHOLE",
            width=int(cam.width),
            height=int(cam.height),
            params=[Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]],
            camera_id=int(image_id),
        )
        rec.add_camera_with_trivial_rig(pc)
        im = pycolmap.Image(name=name, camera_id=int(image_id), image_id=int(image_id))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam.R), cam.t)
        rec.add_image_with_trivial_frame(im, pose)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (rec.write_text if text else rec.write_binary)(str(path))
