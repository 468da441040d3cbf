"""Small analytic scenes shared by the tests (known answers)."""

from __future__ import annotations

import numpy as np

from deepmvs_cli.core.camera import Camera


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def pinhole(width: int = 160, height: int = 120, f: float = 150.0) -> np.ndarray:
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A high-contrast random texture, (size, size, 3) float in [0, 1]."""
    import cv2

    base = rng.random((size // 8, size // 8, 3))
    tex = cv2.resize(base, (size, size), interpolation=cv2.INTER_CUBIC)
    tex += 0.5 * rng.random((size, size, 3))
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return tex


def render_plane(camera: Camera, depth: float, tex: np.ndarray, extent: float = 4.0) -> np.ndarray:
    """Render the textured world plane z = depth (facing the world origin camera) into ``camera``.

    The texture covers x, y in [-extent, extent]. Returns (H, W, 3) uint8.
    """
    import cv2

    h, w = camera.height, camera.width
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.K).T  # camera coords
    rays_w = rays @ camera.R  # R^T applied to row vectors
    c = camera.center
    s = (depth - c[2]) / rays_w[..., 2]
    X = c + s[..., None] * rays_w
    n = tex.shape[0]
    tu = ((X[..., 0] + extent) / (2 * extent) * (n - 1)).astype(np.float32)
    tv = ((X[..., 1] + extent) / (2 * extent) * (n - 1)).astype(np.float32)
    img = cv2.remap(tex.astype(np.float32), tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def one_error_line(res, code: int, pattern: str) -> None:
    """The CLI result failed with exit ``code`` and one ``error:`` line on stderr containing ``pattern``."""
    assert res.exit_code == code, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.stderr
    assert pattern in lines[0], lines[0]
