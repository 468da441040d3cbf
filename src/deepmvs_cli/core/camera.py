"""Pinhole cameras with explicit conventions.

Convention:
    * Poses are ``cam_from_world`` (3 x 4, ``x_cam = R @ x_world + t``), OpenCV axes: x right,
      y down, z forward -- the same as COLMAP.
    * ``Camera.K`` uses the **array-index** pixel convention: the centre of the top-left pixel is at
      (0, 0), so pixel ``img[v, u]`` is at (u, v). COLMAP puts that centre at (0.5, 0.5); convert once
      with :func:`K_from_colmap` / :func:`K_to_colmap`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def K_from_colmap(K: np.ndarray) -> np.ndarray:
    """COLMAP pixel convention (top-left pixel centre at 0.5) -> array-index convention (at 0)."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] -= 0.5
    out[1, 2] -= 0.5
    return out


def K_to_colmap(K: np.ndarray) -> np.ndarray:
    """Array-index pixel convention -> COLMAP pixel convention."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, 2] += 0.5
    out[1, 2] += 0.5
    return out


@dataclass(frozen=True)
class Camera:
    """A posed pinhole camera.

    Attributes:
        K: 3 x 3 intrinsics, array-index pixel convention (see module docstring).
        cam_from_world: 3 x 4 ``[R | t]``.
        width, height: image size in pixels.
    """

    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64).reshape(3, 3))
        object.__setattr__(
            self, "cam_from_world", np.asarray(self.cam_from_world, dtype=np.float64).reshape(3, 4)
        )

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:, 3]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def viewing_direction(self) -> np.ndarray:
        """Unit optical axis (+z of the camera) in world coordinates."""
        return self.R[2].copy()

    def world_from_cam(self) -> np.ndarray:
        """3 x 4 inverse pose."""
        return np.concatenate([self.R.T, self.center[:, None]], axis=1)

    def resized(self, width: int, height: int) -> Camera:
        """The same camera for an image resized to ``width`` x ``height`` (intrinsics scaled per axis).

        Scaling is exact for the array-index convention: ``u' + 0.5 = (u + 0.5) * s``.
        """
        sx, sy = width / self.width, height / self.height
        Kc = K_to_colmap(self.K)
        Kc[0] *= sx
        Kc[1] *= sy
        return Camera(K_from_colmap(Kc), self.cam_from_world, int(width), int(height))

    def to_cam(self, points_world: np.ndarray) -> np.ndarray:
        """N x 3 world points -> N x 3 camera coordinates."""
        return points_world @ self.R.T + self.t

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project N x 3 world points. Returns (N x 2 pixel coordinates, array-index convention; N depths)."""
        pc = self.to_cam(np.asarray(points_world, dtype=np.float64))
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (pc @ self.K.T)[:, :2] / z[:, None]
        return uv, z

    def sees(self, points_world: np.ndarray) -> np.ndarray:
        """(N,) bool: the points project inside the image (pixel centres 0 .. W-1, 0 .. H-1) in front."""
        uv, z = self.project(points_world)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= self.width - 1)
        return inside & (uv[:, 1] >= 0) & (uv[:, 1] <= self.height - 1)

    def unproject(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """N x 2 pixel coordinates (array-index convention) with N z-depths -> N x 3 world points."""
        uv = np.asarray(uv, dtype=np.float64)
        rays = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(self.K).T  # z = 1
        Xc = rays * np.asarray(z, dtype=np.float64)[:, None]
        return (Xc - self.t) @ self.R  # R^T (Xc - t) for row vectors

    def relative_to(self, ref: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of ``self_from_ref``: maps reference-camera coordinates into this camera."""
        R = self.R @ ref.R.T
        t = self.t - R @ ref.t
        return R, t

    @classmethod
    def from_pycolmap(cls, image, camera) -> Camera:  # noqa: ANN001 - pycolmap types
        """Build from a ``pycolmap.Image`` and its (PINHOLE or SIMPLE_PINHOLE) ``pycolmap.Camera``."""
        Kc = np.asarray(camera.calibration_matrix(), dtype=np.float64)
        pose = image.cam_from_world
        pose = pose() if callable(pose) else pose  # pycolmap >= 3.13 exposes a method on some builds
        return cls(
            K_from_colmap(Kc), np.asarray(pose.matrix(), dtype=np.float64), camera.width, camera.height
        )
