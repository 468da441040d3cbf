"""Plane-sweep volumes (REFERENCE section 1.4).

For a reference camera r and a neighbour n with relative pose ``nbr_from_ref = (R, t)`` (from
``cam_from_world`` poses), the fronto-parallel plane at disparity d (inverse depth, model units) in the
reference frame induces the homography

    H_d = K_n (R + t e3^T d) K_r^-1

that maps reference pixels to neighbour pixels (d = 0 gives the infinite homography K_n R K_r^-1).
Planes are d_k = k * max / (D - 1), k = 0..D-1 (the original code's max / D test-time step is a bug).

Convention: pixel coordinates use the array-index convention (top-left pixel centre at (0, 0)), both
for the homographies and for sampling; images are RGB normalised to [-0.5, 0.5] before warping, so a
sample outside the neighbour (or behind it) is exactly 0. Each warp also returns an explicit validity
mask, so that a legitimately mid-grey sample is never mistaken for "outside".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..core.camera import Camera


def plane_disparities(max_disparity: float, num_planes: int) -> np.ndarray:
    """(D,) disparities of the sweep planes, d_k = k * max / (D - 1)."""
    if num_planes < 2:
        raise ValueError("a sweep needs at least 2 planes")
    if not (np.isfinite(max_disparity) and max_disparity > 0):
        raise ValueError(f"the maximum disparity must be finite and positive, got {max_disparity}")
    return np.arange(num_planes, dtype=np.float64) * (max_disparity / (num_planes - 1))


def disparity_to_label(disparity: np.ndarray, max_disparity: float, num_planes: int) -> np.ndarray:
    """Training label rule: round(disp / max * (D - 1)) clipped to [0, D - 1]."""
    lab = np.rint(np.asarray(disparity) / max_disparity * (num_planes - 1))
    return np.clip(lab, 0, num_planes - 1).astype(np.int64)


def sweep_homographies(ref: Camera, nbr: Camera, disparities: np.ndarray) -> np.ndarray:
    """(D, 3, 3) homographies mapping reference pixels (homogeneous, array-index) to neighbour pixels."""
    R, t = nbr.relative_to(ref)
    Kr_inv = np.linalg.inv(ref.K)
    d = np.asarray(disparities, dtype=np.float64)
    M = R[None] + t[None, :, None] * np.array([0.0, 0.0, 1.0])[None, None, :] * d[:, None, None]
    return nbr.K[None] @ M @ Kr_inv[None]


def normalize_image(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32 in [-0.5, 0.5]."""
    # the float copy first (the image may be a read-only cached array, which torch warns about)
    return torch.from_numpy(np.array(image, dtype=np.float32)).permute(2, 0, 1).div_(255.0).sub_(0.5)


def capped_size(height: int, width: int, max_pixels: float) -> tuple[int, int]:
    """(h, w) of an image of ``height`` x ``width`` shrunk to at most ``max_pixels`` pixels, aspect
    kept (never enlarged). Symmetric in the two sides: a portrait and a landscape photo of the same
    camera get the same map size, transposed."""
    if height * width <= max_pixels:
        return height, width
    s = math.sqrt(max_pixels / (height * width))
    return max(1, int(height * s)), max(1, int(width * s))


def map_size(
    height: int, width: int, image_height: int | None = None, max_pixels: float | None = None
) -> tuple[int, int]:
    """(h, w) of the map of an image of ``height`` x ``width``: at most ``image_height`` rows (aspect
    kept), else (``image_height`` None or 0) at most ``max_pixels`` pixels (:func:`capped_size`);
    neither: the image's own size. Never enlarged (that adds work and no information). The one rule
    :func:`build_sweep` sizes images by and ``depth`` estimates its memory from."""
    if image_height:
        if height <= image_height:
            return height, width
        return image_height, max(1, int(round(width * image_height / height)))
    if max_pixels:
        return capped_size(height, width, max_pixels)
    return height, width


def fit_image(
    image: np.ndarray, camera: Camera, image_height: int | None = None, max_pixels: float | None = None
) -> tuple[np.ndarray, Camera]:
    """``image`` shrunk to its :func:`map_size` (INTER_AREA), intrinsics scaled per axis; an image that
    already fits is returned as it is."""
    h, w = image.shape[:2]
    nh, nw = map_size(h, w, image_height, max_pixels)
    if (nh, nw) == (h, w):
        return image, camera
    out = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
    return out, camera.resized(nw, nh)


def warp_stack(
    images: torch.Tensor, homographies: torch.Tensor, out_hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp each image onto its P planes (differentiable in ``images``): the one torch warp of the
    project (:func:`warp_planes`, the classical matcher's device path and the network use it).

    Args:
        images: (M, C, Hn, Wn) neighbour images or feature maps.
        homographies: (M, P, 3, 3) output pixel -> image pixel (array-index convention, same grid as
            ``images``); computed in float32 at least.
        out_hw: (h, w) of the output grid.
    Returns:
        warped (M, C, P, h, w) with exact zeros where invalid, valid (M, 1, P, h, w) float {0, 1}
        (inside the image, bilinear support within [0, Wn-1] x [0, Hn-1], and in front: w > 1e-9).
    The P planes are sampled as one tall grid, so the image is never copied P times.
    """
    M, C, Hn, Wn = images.shape
    P = homographies.shape[1]
    h, w = out_hw
    dev = images.device
    cdt = torch.float64 if homographies.dtype == torch.float64 else torch.float32
    v, u = torch.meshgrid(
        torch.arange(h, device=dev, dtype=cdt), torch.arange(w, device=dev, dtype=cdt), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], dim=0).reshape(3, -1)  # (3, hw)
    q = homographies.to(device=dev, dtype=cdt) @ pix  # (M, P, 3, hw)
    z = q[:, :, 2]
    front = z > 1e-9
    z_safe = torch.where(front, z, torch.ones_like(z))
    x, y = q[:, :, 0] / z_safe, q[:, :, 1] / z_safe
    inside = front & (x >= 0) & (x <= Wn - 1) & (y >= 0) & (y <= Hn - 1)
    gx = torch.where(inside, 2.0 * x / max(Wn - 1, 1) - 1.0, torch.full_like(x, -2.0))
    gy = torch.where(inside, 2.0 * y / max(Hn - 1, 1) - 1.0, torch.full_like(y, -2.0))
    grid = torch.stack([gx, gy], dim=-1).to(images.dtype).reshape(M, P * h, w, 2)
    out = F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    valid = inside.to(images.dtype).reshape(M, 1, P, h, w)
    return out.reshape(M, C, P, h, w) * valid, valid


def warp_planes(
    image: torch.Tensor, homographies: torch.Tensor, out_hw: tuple[int, int], rows: slice | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp one neighbour image onto reference-view planes (:func:`warp_stack`, planes first).

    Args:
        image: (C, Hn, Wn) neighbour image in [-0.5, 0.5] (or its luma, C = 1).
        homographies: (P, 3, 3) reference pixel -> neighbour pixel (array-index convention).
        out_hw: (H, W) of the reference image.
        rows: optional row range of the reference image to produce (for tiles / chunks).
    Returns:
        warped (P, C, h, W) with exact zeros where invalid, valid (P, 1, h, W) bool.
    """
    H, W = out_hw
    r0, r1 = (0, H) if rows is None else (rows.start or 0, H if rows.stop is None else rows.stop)
    hom = homographies
    if r0:
        shift = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, float(r0)], [0.0, 0.0, 1.0]], dtype=hom.dtype)
        hom = hom @ shift.to(hom.device)
    out, valid = warp_stack(image[None], hom[None], (r1 - r0, W))
    return out[0].transpose(0, 1), valid[0].transpose(0, 1) > 0


@dataclass
class PlaneSweep:
    """A lazily evaluated plane-sweep volume for one reference view.

    Warps are computed on demand (``warp``), so matchers can stream over neighbours, plane chunks
    and tiles without holding N x D x 3 x H x W floats in memory.

    Attributes:
        ref_image: (3, H, W) reference in [-0.5, 0.5].
        ref_rgb: (H, W, 3) uint8 reference (CRF guide, previews).
        ref_camera: reference camera at the sweep resolution.
        nbr_images: per neighbour (3, Hn, Wn) in [-0.5, 0.5].
        nbr_cameras: per neighbour camera at its sweep resolution.
        disparities: (D,) plane disparities.
        homographies: per neighbour (D, 3, 3) float64 tensors.
    """

    ref_image: torch.Tensor
    ref_rgb: np.ndarray
    ref_camera: Camera
    nbr_images: list[torch.Tensor]
    nbr_cameras: list[Camera]
    disparities: np.ndarray
    homographies: list[torch.Tensor]
    stored: list[tuple[torch.Tensor, torch.Tensor]] | None = None  # (D,3,H,W) volumes + masks, if loaded

    @property
    def num_neighbors(self) -> int:
        return len(self.nbr_images) if self.stored is None else len(self.stored)

    @property
    def num_planes(self) -> int:
        return len(self.disparities)

    @property
    def max_disparity(self) -> float:
        return float(self.disparities[-1])

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.ref_image.shape[1]), int(self.ref_image.shape[2])

    def warp(
        self, n: int, planes: slice = slice(None), rows: slice | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Neighbour ``n`` warped onto planes ``planes``: ((P, 3, h, W) values, (P, 1, h, W) validity)."""
        if self.stored is not None:
            vol, mask = self.stored[n]
            rs = rows if rows is not None else slice(None)
            return vol[planes, :, rs], mask[planes, :, rs]
        return warp_planes(self.nbr_images[n], self.homographies[n][planes], self.hw, rows)

    def with_max_disparity(self, max_disparity: float) -> PlaneSweep:
        """The same views swept over [0, ``max_disparity``] with as many planes (images shared)."""
        if self.stored is not None:
            raise ValueError("a stored sweep volume cannot be re-swept; build the sweep from the images")
        disp = plane_disparities(max_disparity, self.num_planes)
        return replace(
            self, disparities=disp, homographies=_homographies(self.ref_camera, self.nbr_cameras, disp)
        )

    def to(self, device: torch.device) -> PlaneSweep:
        self.ref_image = self.ref_image.to(device)
        self.nbr_images = [im.to(device) for im in self.nbr_images]
        return self


def _homographies(ref_camera: Camera, nbr_cameras: Sequence[Camera], disp: np.ndarray) -> list[torch.Tensor]:
    return [torch.from_numpy(sweep_homographies(ref_camera, c, disp)) for c in nbr_cameras]


def build_sweep(
    ref_rgb: np.ndarray,
    ref_camera: Camera,
    nbr_rgbs: Sequence[np.ndarray],
    nbr_cameras: Sequence[Camera],
    max_disparity: float,
    num_planes: int = 100,
    image_height: int | None = 540,
    device: torch.device | str = "cpu",
    max_pixels: float | None = None,
) -> PlaneSweep:
    """Shrink the images to at most ``image_height`` rows, else (``image_height`` None or 0) to at most
    ``max_pixels`` pixels (intrinsics scaled; smaller images are never enlarged: that adds work and no
    information) and set up the homographies. Neither: the images' own size.

    Args:
        ref_rgb, nbr_rgbs: (H, W, 3) uint8 RGB images at the resolution of their cameras.
        max_disparity: the largest plane's inverse depth (model units); planes span [0, max].
    """
    ref_rgb, ref_camera = fit_image(ref_rgb, ref_camera, image_height, max_pixels)
    fitted = [
        fit_image(im, cam, image_height, max_pixels) for im, cam in zip(nbr_rgbs, nbr_cameras, strict=True)
    ]
    nbr_rgbs = [r[0] for r in fitted]
    nbr_cameras = [r[1] for r in fitted]
    disp = plane_disparities(max_disparity, num_planes)
    hs = _homographies(ref_camera, nbr_cameras, disp)
    dev = torch.device(device)
    return PlaneSweep(
        ref_image=normalize_image(ref_rgb).to(dev),
        ref_rgb=np.ascontiguousarray(ref_rgb),
        ref_camera=ref_camera,
        nbr_images=[normalize_image(im).to(dev) for im in nbr_rgbs],
        nbr_cameras=list(nbr_cameras),
        disparities=disp,
        homographies=hs,
    )


# --- storage (``deepmvs sweep``): uint8, 0 reserved for "outside", 1..255 for [-0.5, 0.5] -------
def encode_volume(vol: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
    q = torch.round((vol.clamp(-0.5, 0.5) + 0.5) * 254.0) + 1.0
    return (q * valid).to(torch.uint8).cpu().numpy()


def decode_volume(q: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    t = torch.from_numpy(q)
    valid = (t > 0).all(dim=1, keepdim=True)
    vol = (t.float() - 1.0) / 254.0 - 0.5
    return vol * valid, valid
