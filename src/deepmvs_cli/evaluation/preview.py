"""Headless previews: a z-buffer splatting renderer for point clouds and meshes, and contact sheets.

No display, OpenGL, EGL or Vulkan is needed (open3d's ``OffscreenRenderer`` needs one of them): points
are projected with numpy and splatted with torch ``scatter_reduce`` / ``index_add`` on the CPU.

Renderer:
    * Every point is a disc whose pixel radius is its world spacing times ``f / z`` (perspective
      correct): the spacing of a cloud is estimated once from its nearest neighbours; a mesh is
      sampled with about one point per output pixel, drawn per triangle in proportion to its
      projected area (large triangles are split first), so each sample knows its own spacing.
    * Pass 1 keeps the nearest depth per pixel; pass 2 blends (Gaussian weights) the colours of the
      splats within a small depth tolerance of it, so surfaces look smooth and hidden ones vanish.
    * Shading: two-sided Lambert from a head light when the geometry has normals, and eye-dome
      lighting (depth-edge darkening) always, which makes structure visible without normals.

Viewpoints (:class:`OrbitFrame`): a *target* (robust centre), an *up* direction and a *forward*
direction (azimuth 0). With workspace cameras: up is the cameras' mean up, forward their mean viewing
direction, so the default view (azimuth 0, elevation 30) looks from above and behind the average
camera. Without cameras: principal axes of the points -- up is the axis of least spread, turned
towards the side the normals face (or the side with the longer tail when there are no normals),
forward is the middle axis, so the longest extent lies across the image.

Conventions are those of :mod:`deepmvs_cli.core.camera` (``cam_from_world``, OpenCV axes, array-index K).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core import console
from ..core.camera import Camera
from ..core.errors import InputError
from ..core.workspace import Workspace, atomic_path
from .render import Geometry, RenderOptions, render

DEFAULT_WIDTH = 1024
DEFAULT_HEIGHT = 768
DEFAULT_FOV_DEG = 55.0
DEFAULT_ELEVATION_DEG = 30.0


def ply_element_counts(path: Path) -> dict[str, int] | None:
    """Element counts a PLY header declares (``{"vertex": N, "face": M}``); None when not a PLY."""
    try:
        with open(path, "rb") as f:
            if f.readline().strip() != b"ply":
                return None
            counts: dict[str, int] = {}
            for _ in range(200):
                line = f.readline()
                if not line or line.strip() == b"end_header":
                    break
                tok = line.split()
                if len(tok) == 3 and tok[0] == b"element":
                    counts[tok[1].decode("ascii", "replace")] = int(tok[2])
            return counts
    except (OSError, ValueError):
        return None


def load_geometry(path: Path) -> Geometry:
    """Read a point cloud or triangle mesh (PLY; other formats open3d reads also work).

    Raises:
        InputError: the file is missing, unreadable or holds no points.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path} does not exist (expected a point cloud or mesh, e.g. WS/fused.ply)")
    counts = ply_element_counts(path)
    faces = counts.get("face", 0) if counts is not None else 0
    if counts is None and path.suffix.lower() in (".obj", ".off", ".stl", ".glb", ".gltf"):
        faces = 1
    declared = counts.get("vertex") if counts is not None else None
    quiet = o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error)
    if faces:
        with quiet:
            mesh = o3d.io.read_triangle_mesh(str(path))
        V = np.asarray(mesh.vertices, dtype=np.float64)
        T = np.asarray(mesh.triangles, dtype=np.int64)
        if len(V) and len(T):
            _check_read(path, len(V), declared)
            bad = (T < 0) | (len(V) <= T)
            if bad.any():
                i = int(np.flatnonzero(bad.any(axis=1))[0])
                raise InputError(
                    f"{path}: face {i} names vertex {int(T[i][bad[i]][0])} but the mesh has {len(V)} "
                    "vertices; the file is damaged (rewrite it with the tool that made it)"
                )
            ok = _usable(path, V)
            T = T[ok[T].all(axis=1)]  # faces on unusable vertices are dropped with them
            if not len(T):
                raise InputError(f"{path}: no face has three finite vertices")
            C = np.asarray(mesh.vertex_colors, dtype=np.float32) if mesh.has_vertex_colors() else None
            return Geometry(V, C, None, T)
    with quiet:
        pcd = o3d.io.read_point_cloud(str(path))
    P = np.asarray(pcd.points, dtype=np.float64)
    exact = _ascii_vertices(path)
    if exact is not None and not (exact.shape == P.shape and np.allclose(P, exact, equal_nan=True)):
        P = exact  # open3d's ASCII reader stops at nan / inf and returns uninitialised points
        pcd = o3d.geometry.PointCloud()
    if len(P) == 0:
        raise InputError(f"{path} holds no points (or is not a point cloud / mesh open3d can read)")
    _check_read(path, len(P), declared)
    C = np.asarray(pcd.colors, dtype=np.float32) if pcd.has_colors() else None
    N = np.asarray(pcd.normals, dtype=np.float32) if pcd.has_normals() else None
    ok = _usable(path, P)
    if not ok.all():
        P, C, N = P[ok], None if C is None else C[ok], None if N is None else N[ok]
    return Geometry(P, C, N, None)


#: Coordinates beyond this magnitude are not a scene (1e300 overflows every distance computed)
MAX_COORDINATE = 1e12


def _ascii_vertices(path: Path) -> np.ndarray | None:
    """(N, 3) x, y, z of an ASCII PLY whose first element is ``vertex`` (numpy parses nan and inf),
    else None."""
    try:
        with open(path, "rb") as f:
            lines = [f.readline() for _ in range(2)]
            if lines[0].strip() != b"ply" or not lines[1].startswith(b"format ascii"):
                return None
            props: list[str] = []
            n, skip, element = None, 2, None
            for _ in range(200):
                tok = f.readline().split()
                skip += 1
                if not tok or tok[0] == b"end_header":
                    break
                if tok[0] == b"element":
                    element = tok[1]
                    if n is None and element == b"vertex":
                        n = int(tok[2])
                elif tok[0] == b"property" and element == b"vertex" and tok[1] != b"list":
                    props.append(tok[-1].decode("ascii", "replace"))
        if n is None or not {"x", "y", "z"} <= set(props):
            return None
        cols = [props.index(k) for k in "xyz"]
        rows = np.loadtxt(path, skiprows=skip, max_rows=n, usecols=cols, ndmin=2, dtype=np.float64)
    except (OSError, ValueError, IndexError):
        return None
    return rows if rows.shape == (n, 3) else None


def _check_read(path: Path, got: int, declared: int | None) -> None:
    if declared is not None and got != declared:  # open3d returns what it read before failing
        raise InputError(
            f"{path}: open3d read {got} of the {declared} vertices its header declares (a damaged file, or "
            "values such as nan it cannot parse); rewrite it with the tool that made it"
        )


def _usable(path: Path, P: np.ndarray) -> np.ndarray:
    """Mask of the points with finite coordinates within MAX_COORDINATE; a warning names the file
    when some are not, an InputError when none is."""
    ok = np.isfinite(P).all(axis=1) & (np.abs(np.where(np.isfinite(P), P, 0)) <= MAX_COORDINATE).all(axis=1)
    if not ok.any():
        raise InputError(f"{path}: no point has finite coordinates within {MAX_COORDINATE:g}")
    if not ok.all():
        console.warn(f"{path}: ignoring {int((~ok).sum())} point(s) with non-finite or huge coordinates")
    return ok


def _sample_points(geom: Geometry, n: int, seed: int = 0) -> np.ndarray:
    """About ``n`` points spread over the geometry (area-weighted for meshes), for framing."""
    rng = np.random.default_rng(seed)
    if not geom.is_mesh:
        P = geom.points
        return P if len(P) <= n else P[rng.choice(len(P), n, replace=False)]
    V, T = geom.points, geom.triangles
    a, b, c = V[T[:, 0]], V[T[:, 1]], V[T[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        return V
    tri = rng.choice(len(T), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]


# --------------------------------------------------------------------------------------------------
# Viewpoints
@dataclass(frozen=True)
class OrbitFrame:
    """Where an orbit viewpoint looks: ``target``, unit ``up`` and unit ``forward`` (azimuth 0, ⟂ up)."""

    target: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    source: str  # "cameras" or "pca", for logs


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else v


def _perpendicular(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    w = v - (v @ up) * up
    if np.linalg.norm(w) < 1e-6:  # v parallel to up: any horizontal direction
        w = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    return _unit(w)


def orbit_frame(geom: Geometry, cameras: list[Camera] | None = None, seed: int = 0) -> OrbitFrame:
    """Target, up and forward directions for orbit viewpoints (see the module docstring)."""
    S = _sample_points(geom, 50_000, seed)
    target = np.median(S, axis=0)
    if cameras:
        up = _unit(-np.mean([c.R[1] for c in cameras], axis=0))
        if np.linalg.norm(up) > 0.5:
            fwd = _perpendicular(np.mean([c.viewing_direction for c in cameras], axis=0), up)
            return OrbitFrame(target, up, fwd, "cameras")
    X = S - S.mean(axis=0)
    if len(X) >= 3:
        _, vecs = np.linalg.eigh(X.T @ X / len(X))  # ascending eigenvalues
        up, fwd = vecs[:, 0].copy(), vecs[:, 1].copy()
    else:
        up, fwd = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    mean_normal = None
    if geom.normals is not None and len(geom.normals):
        mean_normal = np.mean(geom.normals[:: max(1, len(geom.normals) // 50_000)], axis=0)
        side = float(mean_normal @ up)
    else:
        side = float(np.mean((X @ up) ** 3))  # objects stand on the dominant plane: the longer tail
    if side < 0:
        up = -up
    if mean_normal is not None and abs(float(mean_normal @ fwd)) > 1e-3:
        if mean_normal @ fwd > 0:  # look against the normals: the camera is on the side they face
            fwd = -fwd
    elif fwd[np.argmax(np.abs(fwd))] < 0:
        fwd = -fwd
    return OrbitFrame(target, _unit(up), _perpendicular(fwd, _unit(up)), "pca")


def look_from(centre: np.ndarray, direction: np.ndarray, up: np.ndarray) -> np.ndarray:
    """3 x 4 ``cam_from_world`` at ``centre`` looking along ``direction``, image-up close to ``up``."""
    z = _unit(np.asarray(direction, np.float64))
    y = -_perpendicular(np.asarray(up, np.float64), z)
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ centre)[:, None]], axis=1)


def orbit_camera(
    geom: Geometry,
    frame: OrbitFrame,
    azimuth: float = 0.0,
    elevation: float = DEFAULT_ELEVATION_DEG,
    distance: float | None = None,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    fov_deg: float = DEFAULT_FOV_DEG,
    margin: float = 0.92,
    include: np.ndarray | None = None,
) -> Camera:
    """A camera on the orbit around ``frame.target``.

    Args:
        azimuth: degrees about ``up`` from ``forward`` (positive turns the viewpoint to the right).
        elevation: degrees above the plane ⟂ up (positive looks down on the target); clamped to +-89.
        distance: from the target in model units; None frames 99.8 % of the geometry with ``margin``.
        fov_deg: horizontal field of view.
        include: (M, 3) points that must be in the frame too (e.g. camera centres); framing only.
    """
    az, el = math.radians(azimuth), math.radians(max(-89.0, min(89.0, elevation)))
    side = np.cross(frame.up, frame.forward)
    d = math.cos(el) * (math.cos(az) * frame.forward + math.sin(az) * side) - math.sin(el) * frame.up
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    R = look_from(np.zeros(3), d, frame.up)[:, :3]
    target = frame.target.astype(np.float64)
    if distance is None:
        X = (_sample_points(geom, 20_000) - target) @ R.T  # camera axes, origin at the target
        E = (np.zeros((0, 3)) if include is None else np.asarray(include, np.float64) - target) @ R.T
        lo, hi = np.percentile(X[:, :2], [0.5, 99.5], axis=0)
        if len(E):
            lo, hi = np.minimum(lo, E[:, :2].min(axis=0)), np.maximum(hi, E[:, :2].max(axis=0))
        shift = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        target = target + R.T @ shift
        X, E = X - shift, E - shift
        tx, ty = margin * (width / 2) / f, margin * (height / 2) / f

        def need(P: np.ndarray) -> np.ndarray:  # distance at which each point is inside the frame
            return np.maximum(np.abs(P[:, 0]) / tx, np.abs(P[:, 1]) / ty) - P[:, 2]

        distance = float(np.percentile(need(X), 99.8))
        if len(E):
            distance = max(distance, float(need(E).max()))
        extent = float(np.percentile(np.linalg.norm(X, axis=1), 90))
        distance = max(distance, 0.3 * extent, 1e-6)
    centre = target - distance * d
    return Camera(K, np.concatenate([R, (-R @ centre)[:, None]], axis=1), width, height)


def frustum_size(geom: Geometry, cameras: list[Camera]) -> float:
    """A frustum depth for drawing cameras: small next to the scene and to the camera spacing."""
    S = _sample_points(geom, 20_000)
    extent = float(np.percentile(np.linalg.norm(S - np.median(S, axis=0), axis=1), 90)) if len(S) else 1.0
    size = 0.08 * extent
    if len(cameras) > 1:
        C = np.array([c.center for c in cameras])
        D = np.linalg.norm(C[:, None] - C[None], axis=2) + np.diag(np.full(len(C), np.inf))
        size = min(size, 0.8 * float(np.median(D.min(axis=1))))
    return max(size, 1e-9)


def draw_cameras(image: np.ndarray, view_camera: Camera, cameras: list[Camera], size: float) -> np.ndarray:
    """Draw each camera as a small wire frustum (``size`` model units deep) onto an RGB image."""
    out = np.ascontiguousarray(image.copy())
    for cam in cameras:
        Kinv = np.linalg.inv(cam.K)
        corners = [(0, 0), (cam.width - 1, 0), (cam.width - 1, cam.height - 1), (0, cam.height - 1)]
        pts_c = [Kinv @ np.array([x, y, 1.0]) * size for x, y in corners]
        pts_w = np.array([cam.center] + [cam.R.T @ (p - cam.t) for p in pts_c])
        uv, z = view_camera.project(pts_w)
        if np.any(z <= 0) or not np.isfinite(uv).all():
            continue
        q = [tuple(int(round(c)) for c in p) for p in uv]
        colour = (214, 39, 40)
        for i in range(1, 5):
            cv2.line(out, q[0], q[i], colour, 1, cv2.LINE_AA)
            cv2.line(out, q[i], q[1 + i % 4], colour, 1, cv2.LINE_AA)
        cv2.line(out, q[1], q[2], (40, 40, 40), 2, cv2.LINE_AA)  # top edge thicker: which way is up
    return out


def parse_color(text: str) -> tuple[int, int, int]:
    """``white``, ``black``, ``grey`` or ``#rrggbb`` -> RGB."""
    named = {"white": (255, 255, 255), "black": (0, 0, 0), "grey": (128, 128, 128), "gray": (128, 128, 128)}
    t = text.strip().lower()
    if t in named:
        return named[t]
    h = t.lstrip("#")
    if len(h) == 6:
        try:
            return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)
        except ValueError:
            pass
    raise InputError(f"--background {text!r}: use white, black, grey or #rrggbb")


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB image atomically (PNG, or JPEG when ``path`` ends in .jpg)."""
    path = Path(path)
    with atomic_path(path, suffix=path.suffix or ".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise InputError(f"cannot write {path} (unsupported extension? use .png or .jpg)")


# --------------------------------------------------------------------------------------------------
# The `deepmvs preview` entry points
@dataclass(frozen=True)
class ViewRequest:
    """Which viewpoint to render from: a workspace camera (``view``) or an orbit (az / el / distance)."""

    view: str | None = None
    azimuth: float | None = None
    elevation: float | None = None
    distance: float | None = None
    width: int = DEFAULT_WIDTH
    height: int | None = None
    fov_deg: float = DEFAULT_FOV_DEG


def workspace_cameras(ws: Workspace) -> dict[str, Camera]:
    """Registered cameras of the workspace model by image name (full resolution)."""
    from ..io.colmap_model import read_model

    ws.require_model()
    return {v.name: v.camera for v in read_model(ws.sparse_dir).views}


def camera_for(
    geom: Geometry, req: ViewRequest, cameras: dict[str, Camera] | None, frame_cameras: bool = False
) -> tuple[Camera, dict]:
    """The render camera for a request, and a JSON-able description of it.

    ``frame_cameras``: an automatic distance keeps the workspace cameras in the picture too.
    """
    if req.view is not None:
        if cameras is None:
            raise InputError("--view needs a workspace (-w WS) whose model has that image")
        if req.view not in cameras:
            sample = ", ".join(list(cameras)[:3])
            raise InputError(
                f"--view {req.view!r} is not a registered image of the workspace (e.g. {sample})"
            )
        cam = cameras[req.view]
        height = req.height or max(1, round(req.width * cam.height / cam.width))
        return cam.resized(req.width, height), {"view": req.view}
    frame = orbit_frame(geom, list(cameras.values()) if cameras else None)
    az = 0.0 if req.azimuth is None else req.azimuth
    el = DEFAULT_ELEVATION_DEG if req.elevation is None else req.elevation
    height = req.height or round(req.width * DEFAULT_HEIGHT / DEFAULT_WIDTH)
    include = np.array([c.center for c in cameras.values()]) if frame_cameras and cameras else None
    cam = orbit_camera(geom, frame, az, el, req.distance, req.width, height, req.fov_deg, include=include)
    dist = float(np.linalg.norm(cam.center - frame.target))
    return cam, {"azimuth": az, "elevation": el, "distance": dist, "frame": frame.source}


def render_file(
    input_path: Path,
    output: Path,
    req: ViewRequest = ViewRequest(),
    ws: Workspace | None = None,
    options: RenderOptions = RenderOptions(),
    show_cameras: bool = False,
) -> dict[str, Any]:
    """Render a PLY to an image file. Returns a summary (output, geometry, viewpoint, timings)."""
    t0 = time.perf_counter()
    geom = load_geometry(input_path)
    t_load = time.perf_counter() - t0
    cameras = workspace_cameras(ws) if ws is not None else None
    cam, desc = camera_for(geom, req, cameras, frame_cameras=show_cameras)
    res = render(geom, cam, options)
    image = res.image
    if show_cameras and cameras:
        image = draw_cameras(image, cam, list(cameras.values()), frustum_size(geom, list(cameras.values())))
    write_png(output, image)
    return {
        "output": str(output),
        "input": str(input_path),
        "geometry": geom.describe(),
        "size": [cam.width, cam.height],
        "viewpoint": desc,
        "splats": res.num_points,
        "coverage": round(res.coverage, 4),
        "timings_s": {"load": t_load, **res.timings, "total": time.perf_counter() - t0},
    }
