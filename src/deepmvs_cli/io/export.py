"""Export the depth maps to other tools' formats (COLMAP fuses them: :mod:`..fusion.colmap_backend`).

Formats (``deepmvs export -w WS --format ...``):

``colmap``
    COLMAP's dense workspace is the workspace root (``images/``, ``sparse/``, ``stereo/``). Writes
    ``stereo/depth_maps/<name>.<input_type>.bin`` (z-depth, 0 = none), ``stereo/normal_maps/...``
    (unit normals in camera coordinates, towards the camera, estimated from the depth),
    ``stereo/fusion.cfg`` and ``stereo/patch-match.cfg``. Maps are resampled to the size of the
    model's cameras (the images in ``images/``). File layout (COLMAP ``mvs::Mat``): the ASCII header
    ``width&height&channels&`` then little-endian float32, channel-major then row-major
    (``data[c, row, col]``), which is what COLMAP's ``read_write_dense.py`` reads with
    ``reshape((width, height, channels), order="F")``.

    COLMAP's MVS code (patch match, fusion) puts pixel ``(row, col)`` on the ray
    ``K_colmap^-1 [col, row, 1]``, i.e. it uses integer pixel centres with the model's intrinsics,
    half a pixel off COLMAP's own model convention. By default (``colmap_pixel_shift``) the maps are
    sampled on exactly those rays, so COLMAP's fusion back-projects our depths without that offset.
``pfm`` / ``png16`` / ``npy``
    ``export/<fmt>/<name>.depth.<ext>`` and ``<name>.confidence.<ext>`` at the depth-map resolution
    (``full_resolution``: the images' size), plus ``export/<fmt>/cameras.json`` (K in the array-index
    convention at that resolution, ``cam_from_world``). PNG16 stores ``round(depth / depth_scale)``
    with the scale in a per-image JSON sidecar (``<name>.depth.json``), confidence as ``conf * 65535``.
``mvsnet``
    ``export/mvsnet/cams/<i:08d>_cam.txt``, ``images/<i:08d>.jpg``, ``pair.txt`` and
    ``image_names.txt`` (index -> workspace image name), indices 0..N-1 in image-id order. Intrinsics
    are written in COLMAP's pixel convention (``cx = K[0, 2] + 0.5``), as ``colmap2mvsnet.py`` does.

Everything here reads ``depth/<name>.npz`` (:class:`deepmvs_cli.io.depthmap.DepthMap`) and the sparse model;
every file is written atomically. Exports always rewrite their outputs (they are cheap conversions).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from ..core import console
from ..core.camera import Camera, K_to_colmap
from ..core.errors import InputError, PipelineError, WorkspaceError
from ..core.images import read_bgr, read_unchanged
from ..core.settings import ExportOptions
from ..core.workspace import Workspace, atomic_path, locked, write_json
from .depthmap import DepthMap, load_depth_maps, map_names

if TYPE_CHECKING:
    from .views import ViewEntry

FORMATS = ("colmap", "pfm", "png16", "npy", "mvsnet")
PLAIN_FORMATS = ("pfm", "png16", "npy")
K_CONVENTION = "array-index (top-left pixel centre at (0, 0)); COLMAP's K = this K + 0.5 on cx, cy"


@dataclass
class ExportReport:
    formats: list[str] = field(default_factory=list)
    num_maps: int = 0
    num_views: int = 0
    outputs: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------
# Small helpers
# ------------------------------------------------------------------------------------------------
def parse_formats(values: Iterable[str]) -> list[str]:
    """``("colmap,pfm", "npy")`` -> ``["colmap", "pfm", "npy"]`` (order kept, duplicates dropped)."""
    out: list[str] = []
    for v in values:
        for tok in str(v).split(","):
            tok = tok.strip().lower()
            if not tok:
                continue
            if tok not in FORMATS:
                raise InputError(f"unknown export format {tok!r}; choose from {', '.join(FORMATS)}")
            if tok not in out:
                out.append(tok)
    if not out:
        raise InputError(f"no export format given; choose from {', '.join(FORMATS)}")
    return out


def depth_from_map(dm: DepthMap, min_confidence: float = 0.0) -> np.ndarray:
    """z-depth (float32) of a stored map; 0 where there is none (sky) or the confidence is too low."""
    ok = (dm.disparity > 0) & (dm.confidence >= min_confidence)
    out = np.zeros(dm.disparity.shape, np.float32)
    out[ok] = 1.0 / dm.disparity[ok].astype(np.float64)
    return out


def normals_from_depth(
    depth: np.ndarray, K: np.ndarray, radius: int = 1, max_rel_jump: float = 0.1
) -> np.ndarray:
    """Per-pixel unit normals (H, W, 3) float32 in camera coordinates, pointing towards the camera.

    A plane is fitted (PCA) to the back-projected points (array-index ``K``) of the pixel's
    ``(2 radius + 1)^2`` window, using only neighbours whose depth is within ``max_rel_jump`` (per
    pixel of offset) of the pixel's own, so depth edges do not bend the normals. Pixels with fewer
    than 3 such points face the camera (``-ray``); pixels without depth get (0, 0, 0). On exact
    synthetic maps 92 % of the normals are within 10 degrees of the truth (the rest: edges, thin
    parts); with 0.3 % depth noise 65 % (simple finite differences: 32 %).
    """
    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.einsum("hwj,ij->hwi", np.stack([u, v, np.ones_like(u)], -1), np.linalg.inv(K))
    P = rays * depth[..., None]
    valid = depth > 0
    r = int(radius)
    Pp = np.pad(P, ((r, r), (r, r), (0, 0)))
    Dp = np.pad(depth, r)
    S1 = np.zeros((h, w, 3))
    S2 = np.zeros((h, w, 3, 3))
    cnt = np.zeros((h, w))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            Q = Pp[r + dy : r + dy + h, r + dx : r + dx + w]
            dq = Dp[r + dy : r + dy + h, r + dx : r + dx + w]
            m = valid & (dq > 0) & (np.abs(dq - depth) <= max_rel_jump * max(abs(dx), abs(dy), 1) * depth)
            Qm = np.where(m[..., None], Q - P, 0.0)  # centred on the pixel's own point
            S1 += Qm
            S2 += Qm[..., :, None] * Qm[..., None, :]
            cnt += m
    mean = S1 / np.maximum(cnt, 1)[..., None]
    C = S2 / np.maximum(cnt, 1)[..., None, None] - mean[..., :, None] * mean[..., None, :]
    out = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    good = np.flatnonzero(valid & (cnt >= 3))
    if len(good):
        evals, evecs = np.linalg.eigh(C.reshape(-1, 3, 3)[good])
        planar = evals[:, 1] > 1e-9 * np.maximum(evals[:, 2], 1e-30)  # the points span a plane
        out.reshape(-1, 3)[good[planar]] = evecs[planar, :, 0]
    flip = np.sum(out * rays, axis=-1) > 0  # towards the camera: n . ray < 0
    out[flip] *= -1
    out[~valid] = 0.0
    return out.astype(np.float32)


def _source_coords(src: Camera, dst: Camera, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (x, y) in ``src`` (array-index) of the rays of ``dst``'s pixels (col - shift, row - shift).

    Both cameras share the pose, so the same ray has the same z-depth in both.
    """
    v, u = np.mgrid[0 : dst.height, 0 : dst.width].astype(np.float64)
    pts = np.stack([u - shift, v - shift, np.ones_like(u)], -1)
    q = np.einsum("hwj,ij->hwi", pts, src.K @ np.linalg.inv(dst.K))  # einsum: BLAS threads are slow here
    return q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]


def resample_maps(
    depth: np.ndarray,
    extra: Sequence[np.ndarray],
    src: Camera,
    dst: Camera,
    interpolation: str = "nearest",
    shift: float = 0.0,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Resample a z-depth map (0 = none) and per-pixel companions (nearest) from ``src`` to ``dst``.

    ``shift`` = 0.5 samples on the rays COLMAP's MVS code assigns to ``dst``'s pixels.
    """
    if interpolation not in ("nearest", "linear"):
        raise InputError(f"unknown interpolation {interpolation!r}: nearest or linear")
    x, y = _source_coords(src, dst, shift)
    h, w = depth.shape
    xi = np.floor(x + 0.5).astype(np.int64)
    yi = np.floor(y + 0.5).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    xc, yc = np.clip(xi, 0, w - 1), np.clip(yi, 0, h - 1)
    out = np.where(inside, depth[yc, xc], 0).astype(np.float32)
    if interpolation == "linear":
        x0 = np.floor(x).astype(np.int64)
        y0 = np.floor(y).astype(np.int64)
        ok = (x0 >= 0) & (x0 + 1 < w) & (y0 >= 0) & (y0 + 1 < h)
        x0c, y0c = np.clip(x0, 0, w - 2), np.clip(y0, 0, h - 2)
        d = [depth[y0c, x0c], depth[y0c, x0c + 1], depth[y0c + 1, x0c], depth[y0c + 1, x0c + 1]]
        d = np.stack(d, 0).astype(np.float64)
        ok &= np.all(d > 0, axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            disp = np.where(d > 0, 1.0 / np.maximum(d, 1e-30), 0.0)
            ok &= (disp.max(0) - disp.min(0)) <= 0.05 * disp.max(0)
            fx, fy = x - x0c, y - y0c
            wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 0)
            lin = 1.0 / np.sum(wts * disp, axis=0)
        out = np.where(ok, lin, out).astype(np.float32)
    others = []
    for e in extra:
        o = e[yc, xc]
        o = np.where(inside[(...,) + (None,) * (o.ndim - 2)], o, 0)
        others.append(o.astype(e.dtype))
    return out, others


# ------------------------------------------------------------------------------------------------
# File formats
# ------------------------------------------------------------------------------------------------
def write_colmap_array(path: Path, array: np.ndarray) -> None:
    """Write an (H, W) or (H, W, C) float32 array as a COLMAP ``mvs::Mat`` file, atomically."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[..., None]
    h, w, c = a.shape
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(f"{w}&{h}&{c}&".encode("ascii"))
        f.write(np.ascontiguousarray(a.transpose(2, 0, 1)).tobytes())


def read_colmap_array(path: Path) -> np.ndarray:
    """Read a COLMAP ``mvs::Mat`` file (depth, normal or consistency map): (H, W) or (H, W, C) float32."""
    data = Path(path).read_bytes()
    pos = 0
    dims = []
    for _ in range(3):
        amp = data.index(b"&", pos)
        dims.append(int(data[pos:amp]))
        pos = amp + 1
    w, h, c = dims
    arr = np.frombuffer(data, dtype="<f4", offset=pos)
    if arr.size != w * h * c:
        raise InputError(f"{path}: header says {w}x{h}x{c} but holds {arr.size} values")
    arr = arr.reshape(c, h, w).transpose(1, 2, 0)
    return np.ascontiguousarray(arr[..., 0] if c == 1 else arr)


def write_pfm(path: Path, array: np.ndarray) -> None:
    """Standard PFM: ``Pf`` (1 channel) or ``PF`` (3), negative scale = little-endian, rows bottom-to-top."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        kind = b"Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        kind = b"PF"
    else:
        raise InputError(f"PFM holds 1 or 3 channels, not shape {a.shape}")
    h, w = a.shape[:2]
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(kind + b"\n" + f"{w} {h}\n".encode("ascii") + b"-1.0\n")
        f.write(np.ascontiguousarray(a[::-1]).tobytes())


def read_pfm(path: Path) -> np.ndarray:
    """Read a PFM file (either endianness) into top-to-bottom rows, float32."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise InputError(f"{path} is not a PFM file (header {kind!r})")
        dims = f.readline().split()
        while len(dims) < 2:  # width and height may be split over lines
            dims += f.readline().split()
        w, h = int(dims[0]), int(dims[1])
        scale = float(f.readline().strip())
        dt = "<f4" if scale < 0 else ">f4"
        c = 3 if kind == b"PF" else 1
        a = np.frombuffer(f.read(), dtype=dt, count=w * h * c)
    a = a.reshape(h, w, c) if c == 3 else a.reshape(h, w)
    return np.ascontiguousarray(a[::-1]).astype(np.float32)


def _write_png16(path: Path, array: np.ndarray) -> None:
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), np.asarray(array, np.uint16)):
            import errno
            import shutil

            if shutil.disk_usage(tmp.parent).free < 64 * 2**20:  # OpenCV says only "False"
                raise OSError(errno.ENOSPC, "the disk is full", str(path))
            raise PipelineError(f"OpenCV could not write {path}")


def read_png16_depth(path: Path) -> np.ndarray:
    """Read a ``png16`` export back into float32 z-depth (0 = none) using its JSON sidecar."""
    path = Path(path)
    side = path.with_name(path.name[: -len(".png")] + ".json")
    meta = json.loads(side.read_text())
    raw = read_unchanged(path)
    if raw is None or raw.dtype != np.uint16:
        raise InputError(f"{path} is not a 16-bit PNG")
    return (raw.astype(np.float64) * meta["depth_scale"]).astype(np.float32)


def _write_npy(path: Path, array: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array)


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


# ------------------------------------------------------------------------------------------------
# Workspace inputs
# ------------------------------------------------------------------------------------------------
# ------------------------------------------------------------------------------------------------
# COLMAP
# ------------------------------------------------------------------------------------------------
def export_colmap(
    ws: Workspace, maps: Sequence[DepthMap], options: ExportOptions = ExportOptions()
) -> list[str]:
    """Write COLMAP dense depth/normal maps at the images' size and the ``fusion.cfg`` /
    ``patch-match.cfg`` files. Returns the exported image names."""
    from .colmap_model import read_model
    from .views import load_views_if_any, neighbor_names

    ws.require_model()
    model = read_model(ws.sparse_dir)
    shift = 0.5 if options.colmap_pixel_shift else 0.0
    done: list[str] = []
    for dm in maps:
        try:
            view = model.by_name(dm.name)
        except KeyError:
            console.warn(f"{dm.name}: depth map has no image in the sparse model; not exported to COLMAP")
            continue
        depth = depth_from_map(dm, options.min_confidence)
        normals = normals_from_depth(depth, dm.camera.K)
        d_img, (n_img,) = resample_maps(
            depth, [normals], dm.camera, view.camera, options.interpolation, shift
        )
        n_img[d_img <= 0] = 0.0
        write_colmap_array(ws.colmap_depth_map_path(dm.name, options.input_type), d_img)
        write_colmap_array(ws.colmap_normal_map_path(dm.name, options.input_type), n_img)
        done.append(dm.name)
    nbrs = neighbor_names(load_views_if_any(ws), done)
    _write_text(ws.colmap_fusion_cfg_path, "".join(f"{n}\n" for n in done))
    lines = []
    for n in done:
        src = nbrs[n]
        lines += [n, ", ".join(src) if src else "__auto__, 20"]
    _write_text(ws.colmap_patch_match_cfg_path, "".join(f"{ln}\n" for ln in lines))
    return done


# ------------------------------------------------------------------------------------------------
# PFM / PNG16 / NPY
# ------------------------------------------------------------------------------------------------
def export_plain(
    ws: Workspace,
    maps: Sequence[DepthMap],
    fmt: str,
    options: ExportOptions = ExportOptions(),
) -> list[str]:
    """Write ``export/<fmt>/<name>.depth.*`` + ``.confidence.*`` and ``cameras.json``."""
    if fmt not in PLAIN_FORMATS:
        raise InputError(f"{fmt!r} is not one of {', '.join(PLAIN_FORMATS)}")
    model = None
    if options.full_resolution:
        from .colmap_model import read_model

        ws.require_model()
        model = read_model(ws.sparse_dir)
    cams = []
    done = []
    for dm in maps:
        depth = depth_from_map(dm, options.min_confidence)
        conf = np.where(depth > 0, dm.confidence, 0).astype(np.float32)
        cam = dm.camera
        if model is not None:
            try:
                dst = model.by_name(dm.name).camera
            except KeyError:
                console.warn(f"{dm.name}: no image in the sparse model; exported at the depth-map size")
            else:
                depth, (conf,) = resample_maps(depth, [conf], cam, dst, options.interpolation, 0.0)
                cam = dst
        if fmt == "pfm":
            write_pfm(ws.export_file(fmt, dm.name, ".depth.pfm"), depth)
            write_pfm(ws.export_file(fmt, dm.name, ".confidence.pfm"), conf)
        elif fmt == "npy":
            _write_npy(ws.export_file(fmt, dm.name, ".depth.npy"), depth)
            _write_npy(ws.export_file(fmt, dm.name, ".confidence.npy"), conf)
        else:
            dmax = float(depth.max()) if depth.size else 0.0
            scale = options.png16_scale or (dmax / 65000.0 if dmax > 0 else 1.0)
            q = np.rint(depth.astype(np.float64) / scale)
            clipped = int(np.sum(q > 65535))
            q[q > 65535] = 0
            q[(depth > 0) & (q < 1)] = 1  # a depth never turns into "none"
            _write_png16(ws.export_file(fmt, dm.name, ".depth.png"), q.astype(np.uint16))
            _write_png16(
                ws.export_file(fmt, dm.name, ".confidence.png"), np.rint(conf * 65535).astype(np.uint16)
            )
            write_json(
                ws.export_file(fmt, dm.name, ".depth.json"),
                {
                    "depth_scale": scale,
                    "meaning": "depth = value * depth_scale (z-depth, model units); 0 = none",
                    "confidence": "confidence = value / 65535",
                    "clipped_to_none": clipped,
                    "width": cam.width,
                    "height": cam.height,
                    "K": cam.K,
                    "K_convention": K_CONVENTION,
                    "cam_from_world": cam.cam_from_world,
                },
            )
        cams.append(
            {
                "name": dm.name,
                "image_id": dm.image_id,
                "width": cam.width,
                "height": cam.height,
                "K": cam.K,
                "cam_from_world": cam.cam_from_world,
            }
        )
        done.append(dm.name)
    write_json(
        ws.export_format_dir(fmt) / "cameras.json",
        {
            "format": fmt,
            "depth": "z-depth along the optical axis in model units; 0 = none (sky or below min_confidence)",
            "K_convention": K_CONVENTION,
            "pose": "cam_from_world 3x4 [R | t], OpenCV axes",
            "min_confidence": options.min_confidence,
            "views": cams,
        },
    )
    return done


# ------------------------------------------------------------------------------------------------
# MVSNet
# ------------------------------------------------------------------------------------------------
def format_mvsnet_cam(
    cam: Camera, depth_min: float, depth_interval: float, depth_num: int, depth_max: float
) -> str:
    """The text of an MVSNet ``*_cam.txt`` (intrinsics in COLMAP's pixel convention)."""
    E = np.eye(4)
    E[:3] = cam.cam_from_world
    Kc = K_to_colmap(cam.K)
    rows = ["extrinsic"] + [" ".join(f"{x:.12g}" for x in r) for r in E]
    rows += ["", "intrinsic"] + [" ".join(f"{x:.12g}" for x in r) for r in Kc]
    rows += ["", f"{depth_min:.9g} {depth_interval:.9g} {int(depth_num)} {depth_max:.9g}"]
    return "\n".join(rows) + "\n"


def _mvsnet_depth_range(
    entry: ViewEntry | None, view, points: np.ndarray, dm: DepthMap | None, stretch: float
) -> tuple[float, float] | None:  # noqa: ANN001 - sparse.View
    """(depth_min, depth_max) for one view.

    depth_min = 1 / views.json's max_disparity (already stretched by select); views.json's minimum
    disparity is 0 (infinity), so depth_max is the 99th percentile of the view's sparse-point depths
    times the selection's stretch; without points, the same from its depth map (and depth_min too
    when views.json has no max_disparity); else 99 * depth_min.
    """
    max_disp = entry.max_disparity if entry else None
    z_pts = np.zeros(0)
    if len(points):
        z_pts = view.camera.to_cam(points)[:, 2]
        z_pts = z_pts[z_pts > 0]
    z_map = np.zeros(0)
    if dm is not None:
        z_map = 1.0 / dm.disparity[dm.disparity > 0].astype(np.float64)
    if not max_disp:
        if len(z_pts) >= 10:
            max_disp = float(np.quantile(1.0 / z_pts, 0.99) * stretch)
        elif len(z_map):
            max_disp = float(np.quantile(1.0 / z_map, 0.99) * stretch)
        else:
            return None
    dmin = 1.0 / max_disp
    if len(z_pts) >= 10:
        dmax = float(np.quantile(z_pts, 0.99) * stretch)
    elif len(z_map):
        dmax = float(np.quantile(z_map, 0.99) * stretch)
    else:
        dmax = 99.0 * dmin
    return dmin, max(dmax, dmin * 1.01)


def _copy_as_jpeg(src: Path, dst: Path, quality: int) -> None:
    if src.suffix.lower() in (".jpg", ".jpeg"):
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
        return
    img = read_bgr(src)
    with atomic_path(dst, suffix=".jpg") as tmp:
        if not cv2.imwrite(str(tmp), img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
            raise PipelineError(f"cannot write {dst}")


def export_mvsnet(ws: Workspace, options: ExportOptions = ExportOptions()) -> list[str]:
    """Write an MVSNet / PatchmatchNet / CasMVSNet scan folder from the model and ``views.json``."""
    from .colmap_model import read_model

    ws.require_views()
    model = read_model(ws.sparse_dir)
    from .views import Views, load_views_if_any

    doc = load_views_if_any(ws) or Views()
    stretch = float(doc.options.get("stretch", 1.333333))
    entries = doc.by_id()
    index = {v.image_id: i for i, v in enumerate(model.views)}
    have_depth = set(map_names(ws))
    pair_lines = [str(len(model.views))]
    name_lines = []
    done = []
    for v in model.views:
        i = index[v.image_id]
        dm = DepthMap.load(ws.depth_path(v.name)) if v.name in have_depth else None
        rng = _mvsnet_depth_range(entries.get(v.image_id), v, model.points_of(v), dm, stretch)
        if rng is None:
            raise WorkspaceError(
                f"{v.name}: no depth range (no max_disparity in views.json, no sparse points, no depth map); "
                "run `deepmvs depth --ref ... --max-disparity X` for it first"
            )
        dmin, dmax = rng
        num = int(options.mvsnet_depth_num)
        _write_text(
            ws.mvsnet_cam_path(i), format_mvsnet_cam(v.camera, dmin, (dmax - dmin) / (num - 1), num, dmax)
        )
        _copy_as_jpeg(ws.image_path(v.name), ws.mvsnet_image_path(i), options.jpeg_quality)
        e = entries.get(v.image_id)
        nb = []
        for n in e.neighbors if e else ():
            if n.id in index:
                score = n.shared_points or (1.0 if n.cos_angle is None else n.cos_angle)
                nb.append(f"{index[n.id]} {float(score):g}")
        pair_lines += [str(i), " ".join([str(len(nb))] + nb)]
        name_lines.append(f"{i} {v.name}")
        done.append(v.name)
    _write_text(ws.mvsnet_pair_path, "\n".join(pair_lines) + "\n")
    _write_text(ws.mvsnet_names_path, "\n".join(name_lines) + "\n")
    return done


# ------------------------------------------------------------------------------------------------
# Driver
# ------------------------------------------------------------------------------------------------
@locked("export")
def run_export(
    ws: Workspace, formats: Sequence[str], options: ExportOptions = ExportOptions()
) -> ExportReport:
    """Export to each of ``formats`` (see :data:`FORMATS`)."""
    ws.require_exists()
    fmts = parse_formats(formats)
    if options.interpolation not in ("nearest", "linear"):
        raise InputError(f"unknown interpolation {options.interpolation!r}: nearest or linear")
    if options.mvsnet_depth_num < 2:
        raise InputError("--mvsnet-depth-num must be >= 2")
    rep = ExportReport(formats=fmts)
    maps: list[DepthMap] | None = None
    t_all = time.perf_counter()
    for fmt in fmts:
        t0 = time.perf_counter()
        if fmt != "mvsnet" and maps is None:
            maps = load_depth_maps(ws)
            rep.num_maps = len(maps)
        if fmt == "colmap":
            done = export_colmap(ws, maps, options)
            rep.outputs[fmt] = str(ws.stereo_dir)
        elif fmt == "mvsnet":
            done = export_mvsnet(ws, options)
            rep.outputs[fmt] = str(ws.export_format_dir("mvsnet"))
        else:
            done = export_plain(ws, maps, fmt, options)
            rep.outputs[fmt] = str(ws.export_format_dir(fmt))
        rep.num_views = max(rep.num_views, len(done))
        rep.timings[fmt] = time.perf_counter() - t0
    rep.timings["total"] = time.perf_counter() - t_all
    ws.write_log("export", {"formats": fmts, **asdict(options)}, rep.timings, outputs=rep.outputs)
    return rep


__all__ = [
    "FORMATS",
    "ExportReport",
    "depth_from_map",
    "export_colmap",
    "export_mvsnet",
    "export_plain",
    "format_mvsnet_cam",
    "normals_from_depth",
    "parse_formats",
    "read_colmap_array",
    "read_pfm",
    "read_png16_depth",
    "resample_maps",
    "run_export",
    "write_colmap_array",
    "write_pfm",
]
