"""The one owner of the depth-map format ``WS/depth/<image name>.npz`` and its ``.png`` preview.

Keys (see docs/formats.md): ``disparity`` (H x W float32 inverse depth, model units, 0 = infinity),
``disparity_label`` (plane-only), ``disparity_unrefined`` (maps made with a CRF: the evidence before
it, which ``fuse`` takes), ``confidence`` (H x W float32 in [0, 1]), ``K`` (3 x 3 at the map's
resolution, array-index pixel convention), ``cam_from_world`` (3 x 4), ``image_id``, ``image_name``,
``meta`` (a JSON string); after the consistency pass also ``confidence_photometric`` and
``disagreement``. The preview beside it is a turbo colour map of the disparity (near = red).

Reading: :meth:`DepthMap.load` (a complete, checked map), :func:`map_problem` (why a stored map is
not finished: the one check ``status``, ``depth``'s skip and ``fuse`` share), :func:`map_names` (the
maps of the model's images), :func:`load_depth_maps` (all of a workspace), :func:`read_arrays` /
:func:`read_meta` (what a lenient reader needs); writing:
:func:`write_depth` (a new map and its preview), :func:`write_arrays` (an in-place update),
:func:`restore_preview`.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core.camera import Camera
from ..core.errors import WorkspaceError
from ..core.workspace import Workspace, atomic_path, write_npz

DISPARITY = "disparity"
DISPARITY_LABEL = "disparity_label"
DISPARITY_UNREFINED = "disparity_unrefined"  # the plane the evidence alone picks (before the CRF)
CONFIDENCE = "confidence"
CONFIDENCE_PHOTOMETRIC = "confidence_photometric"
DISAGREEMENT = "disagreement"
K = "K"
CAM_FROM_WORLD = "cam_from_world"
IMAGE_ID = "image_id"
IMAGE_NAME = "image_name"
META = "meta"

FIX = "rerun `deepmvs depth --all` (it recomputes every map that is not finished)"
#: Depth maps are stored uncompressed: their float32 arrays deflate by only ~30 % (4.5 vs 6.4 MB at
#: 657 x 486) while deflating cost 0.2 s a map, twice with the consistency pass's rewrite (np.load
#: reads both kinds, so maps written compressed by older versions still load).
COMPRESS = False


def read_arrays(path: Path, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """The arrays of a depth map (only ``keys`` when given, those of them it has); an unreadable file
    is a :class:`WorkspaceError` naming it and the fix."""
    try:
        with np.load(path, allow_pickle=False) as z:
            want = z.files if keys is None else [k for k in keys if k in z.files]
            return {k: z[k] for k in want}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise WorkspaceError(f"{path} is not a deepmvs depth map ({exc}); {FIX}") from exc


def meta_of(arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """The ``meta`` JSON of a map's arrays ({} when it has none)."""
    return json.loads(str(arrays[META])) if META in arrays else {}


def read_meta(path: Path) -> dict[str, Any]:
    """The ``meta`` of a stored map ({} when it has none)."""
    return meta_of(read_arrays(path, (META,)))


def write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Rewrite a map's arrays (atomically), e.g. after updating its confidence."""
    write_npz(path, compress=COMPRESS, **arrays)


@dataclass
class DepthMap:
    """A stored depth result. ``camera`` is at the map's resolution (array-index pixel convention)."""

    image_id: int
    name: str
    disparity: np.ndarray
    confidence: np.ndarray
    camera: Camera

    @classmethod
    def load(cls, path: Path, unrefined: bool = False, name: str | None = None) -> DepthMap:
        """A complete map (disparity, confidence, K, cam_from_world, image id and name), checked: it
        has a pixel of finite non-negative disparity and, with ``name``, that stored image name. With
        ``unrefined`` its disparity is ``disparity_unrefined`` where the map has one (of the same
        size), read in the same pass."""
        need = (DISPARITY, CONFIDENCE, K, CAM_FROM_WORLD, IMAGE_ID, IMAGE_NAME)
        arrays = read_arrays(path, need + ((DISPARITY_UNREFINED,) if unrefined else ()))
        raw = arrays.pop(DISPARITY_UNREFINED, None)
        if raw is not None and raw.shape == arrays.get(DISPARITY, raw).shape:
            arrays[DISPARITY] = raw
        missing = [k for k in need if k not in arrays]
        if missing:
            raise WorkspaceError(f"{path} is not a deepmvs depth map (no {', '.join(missing)}); {FIX}")
        try:
            disp = arrays[DISPARITY].astype(np.float32)
            conf = arrays[CONFIDENCE].astype(np.float32)
            Km = np.asarray(arrays[K], np.float64)
            pose = np.asarray(arrays[CAM_FROM_WORLD], np.float64)
            image_id, stored = int(arrays[IMAGE_ID]), str(arrays[IMAGE_NAME])
        except (ValueError, TypeError) as exc:
            raise WorkspaceError(f"{path} is not a deepmvs depth map ({exc}); {FIX}") from exc
        if disp.ndim != 2 or conf.shape != disp.shape or Km.shape != (3, 3) or pose.shape != (3, 4):
            raise WorkspaceError(
                f"{path}: disparity {disp.shape}, confidence {conf.shape}, K {Km.shape} and cam_from_world "
                f"{pose.shape} do not fit together (H x W, H x W, 3 x 3, 3 x 4); {FIX}"
            )
        H, W = disp.shape
        cx, cy = Km[0, 2], Km[1, 2]
        if not (np.isfinite(Km).all() and np.isfinite(pose).all() and -1 <= cx <= W and -1 <= cy <= H):
            raise WorkspaceError(
                f"{path}: its K (principal point {cx:.4g}, {cy:.4g}) does not describe a {W} x {H} map; {FIX}"
            )
        if name is not None and stored != name:
            raise WorkspaceError(f"{path} holds the map of {stored!r}, not of {name!r}; {FIX}")
        if not (np.isfinite(disp) & (disp >= 0)).any():  # 0 is infinity: an all-sky map is a map
            raise WorkspaceError(f"{path}: no pixel has a finite, non-negative disparity; {FIX}")
        return cls(image_id, stored, disp, conf, Camera(Km, pose, W, H))


def map_problem(ws: Workspace, name: str) -> str | None:
    """Why ``WS/depth/<name>.npz`` is not a finished map of ``name`` (unreadable, truncated, empty,
    incomplete, another image's, no valid pixel), None when it is one. The check ``status`` and
    ``depth`` (deciding what to skip) share with :meth:`DepthMap.load`."""
    try:
        DepthMap.load(ws.depth_path(name), name=name)
    except WorkspaceError as exc:
        return str(exc).removesuffix(f"; {FIX}")
    return None


def map_names(ws: Workspace) -> list[str]:
    """The stored maps of the workspace model's images, sorted; a map of any other image (a stray
    file in ``depth/``) is left out with a warning naming it."""
    from ..core import console
    from .colmap_model import read_model

    names = ws.depth_names()
    if not names or not ws.has_model():
        return names
    known = {v.name for v in read_model(ws.sparse_dir).views}
    stray = [n for n in names if n not in known]
    if stray:
        shown = ", ".join(stray[:5]) + (f" and {len(stray) - 5} more" if len(stray) > 5 else "")
        console.warn(
            f"ignoring {len(stray)} map(s) in {ws.depth_dir} of images not in the model: {shown} "
            "(delete them, or rerun `deepmvs sfm` with those images)"
        )
    return [n for n in names if n in known]


def load_depth_maps(ws: Workspace, unrefined: bool = False) -> list[DepthMap]:
    """Every finished depth map of the model's images (:func:`map_names`), each checked to hold its
    own image's map, sorted by image name (``unrefined``: see :meth:`DepthMap.load`)."""
    names = map_names(ws)
    if not names:
        raise WorkspaceError(f"no depth maps in {ws.depth_dir}: run `deepmvs depth --all -w {ws.root}` first")
    return [DepthMap.load(ws.depth_path(n), unrefined, name=n) for n in names]


def disparity_preview(disparity: np.ndarray, max_disparity: float) -> np.ndarray:
    """(H, W, 3) BGR turbo colour map of a disparity map (near = red, far/infinity = blue)."""
    x = np.clip(disparity / max(max_disparity, 1e-12), 0, 1)
    return cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)


def write_depth(ws: Workspace, entry: Any, camera: Camera, result: Any, meta: dict[str, Any]) -> None:
    """Write ``depth/<name>.npz`` of the views.json ``entry`` (a :class:`.views.ViewEntry`, or
    its raw dict) and its ``.png`` preview (each atomically). ``result`` has ``disparity``,
    ``disparity_label`` and ``confidence`` (H x W)."""
    from .views import ViewEntry

    entry = ViewEntry.of(entry)
    name = entry.name
    raw = getattr(result, "unrefined", None)
    extra = {} if raw is None else {DISPARITY_UNREFINED: np.asarray(raw, np.float32)}
    write_npz(
        ws.depth_path(name),
        compress=COMPRESS,
        **extra,
        **{
            DISPARITY: result.disparity,
            DISPARITY_LABEL: result.disparity_label,
            CONFIDENCE: result.confidence,
            K: camera.K.astype(np.float64),
            CAM_FROM_WORLD: camera.cam_from_world.astype(np.float64),
            IMAGE_ID: np.int64(entry.id),
            IMAGE_NAME: np.str_(name),
            META: np.str_(json.dumps(meta)),
        },
    )
    with atomic_path(ws.depth_preview_path(name), suffix=".png") as tmp:
        cv2.imwrite(str(tmp), disparity_preview(result.disparity, meta["max_disparity"]))


def restore_preview(ws: Workspace, name: str) -> bool:
    """Write the ``.png`` preview of a finished depth map when it is missing (a run killed between the
    map and its preview); True if one was written. An unreadable map is left to the steps that read it."""
    png = ws.depth_preview_path(name)
    if png.exists():
        return False
    try:
        arrays = read_arrays(ws.depth_path(name), (DISPARITY, META))
        disp = arrays[DISPARITY].astype(np.float32)
        meta = meta_of(arrays)
    except (WorkspaceError, KeyError, ValueError):
        return False
    top = float(meta.get("max_disparity") or (disp.max() if disp.size else 1.0) or 1.0)
    with atomic_path(png, suffix=".png") as tmp:
        cv2.imwrite(str(tmp), disparity_preview(disp, top))
    return True
