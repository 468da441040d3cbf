"""Known poses from other tools, converted once into a COLMAP model folder for ``--known-poses``.

Accepted inputs (:func:`detect_pose_format`):

``colmap``
    A COLMAP model folder (``cameras``/``images`` ``.bin`` or ``.txt``): used as it is.
``mvsnet``
    An MVSNet ``cams/`` folder of ``<index:08d>_cam.txt`` files (or the scan folder holding ``cams/``,
    ``images/`` and an optional ``pair.txt``). Each file holds ``extrinsic`` (4 x 4 world-to-camera =
    ``cam_from_world``) and ``intrinsic`` (3 x 3, COLMAP's pixel convention, as written by
    ``colmap2mvsnet.py`` and ``deepmvs export --format mvsnet``), then an optional depth-range line.
    Image ``<index:08d>.*`` in the images folder gives the name and size; without one,
    ``image_names.txt`` (written by ``deepmvs export``) maps indices to names.
``transforms``
    A NeRF-style ``transforms.json`` (instant-ngp / nerfstudio / Blender): per frame ``file_path``
    (relative to the JSON's folder, extension optional) and ``transform_matrix`` (camera-to-world,
    OpenGL axes: x right, y up, z backward); intrinsics ``fl_x``/``fl_y``/``cx``/``cy``/``w``/``h``
    (global or per frame) or ``camera_angle_x`` (principal point at the image centre). ``cx``/``cy`` are
    continuous image coordinates (pixel centres at +0.5, as in COLMAP, nerfstudio and instant-ngp).
    Non-zero ``k1``/``k2``/``p1``/``p2`` become an OPENCV camera (sfm undistorts); fisheye models are
    refused.

All conversions end in the project's conventions: ``cam_from_world`` with OpenCV axes, and
:class:`~deepmvs_cli.core.camera.Camera.K` in the array-index pixel convention.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..core.camera import Camera, K_from_colmap, K_to_colmap
from ..core.errors import InputError
from ..core.images import IMAGE_EXTENSIONS, image_size
from ..core.workspace import is_colmap_model

POSE_FORMATS = ("colmap", "mvsnet", "transforms")
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes (x right, y up, z back) -> OpenCV


# ------------------------------------------------------------------------------------------------
# Small helpers
# ------------------------------------------------------------------------------------------------
def _image_size(path: Path) -> tuple[int, int]:
    size = image_size(path)
    if size is None:
        raise InputError(f"cannot read image {path}")
    return size


def _find_with_stem(folder: Path, stem: str) -> Path | None:
    """``folder/stem`` if it exists, else ``folder/stem.<image extension>`` (any case)."""
    p = folder / stem
    if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
        return p
    for ext in IMAGE_EXTENSIONS:
        for e in (ext, ext.upper()):
            q = folder / f"{stem}{e}"
            if q.is_file():
                return q
    return None


def _orthonormalize(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    out = U @ Vt
    if np.linalg.det(out) < 0:
        U[:, -1] *= -1
        out = U @ Vt
    return out


def _check_rotation(R: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(R)):
        raise InputError(f"{what}: the rotation has non-finite entries")
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > 1e-3 or np.linalg.det(R) < 0:
        raise InputError(
            f"{what}: the pose's 3 x 3 block is not a rotation (|R R^T - I| = {err:.2g}, det = "
            f"{np.linalg.det(R):.3g}); scaled or mirrored poses are not supported"
        )
    return _orthonormalize(R)


def _check_principal_point(K: np.ndarray, width: int, height: int, what: str) -> None:
    if not (0 < K[0, 2] + 0.5 < width and 0 < K[1, 2] + 0.5 < height):
        raise InputError(
            f"{what}: principal point ({K[0, 2] + 0.5:.1f}, {K[1, 2] + 0.5:.1f}) lies outside the "
            f"{width}x{height} image: the intrinsics are for another image size"
        )


# ------------------------------------------------------------------------------------------------
# MVSNet
# ------------------------------------------------------------------------------------------------
def parse_mvsnet_cam(text: str, what: str = "cam file") -> tuple[np.ndarray, np.ndarray, list[float]]:
    """(cam_from_world 3 x 4, K in COLMAP's convention 3 x 3, depth-range numbers) of a ``*_cam.txt``."""
    lines = [ln.strip() for ln in text.splitlines()]
    try:
        i = next(k for k, ln in enumerate(lines) if ln.lower().startswith("extrinsic"))
        E = np.array([[float(x) for x in lines[i + 1 + r].split()[:4]] for r in range(4)])
        j = next(k for k, ln in enumerate(lines) if ln.lower().startswith("intrinsic"))
        K = np.array([[float(x) for x in lines[j + 1 + r].split()[:3]] for r in range(3)])
    except (StopIteration, IndexError, ValueError) as exc:
        raise InputError(
            f"{what}: not an MVSNet cam file (need 'extrinsic' 4x4 and 'intrinsic' 3x3)"
        ) from exc
    if E.shape != (4, 4) or K.shape != (3, 3):
        raise InputError(f"{what}: not an MVSNet cam file (need 'extrinsic' 4x4 and 'intrinsic' 3x3)")
    rest = [ln for ln in lines[j + 4 :] if ln]
    depth = [float(x) for x in rest[0].split()] if rest else []
    return E[:3].copy(), K, depth


def read_mvsnet_pairs(path: Path) -> dict[int, list[tuple[int, float]]]:
    """``pair.txt`` -> {index: [(neighbour index, score), ...]} in file order."""
    toks = Path(path).read_text().split()
    try:
        n = int(toks[0])
        pos = 1
        out: dict[int, list[tuple[int, float]]] = {}
        for _ in range(n):
            ref = int(toks[pos])
            k = int(toks[pos + 1])
            vals = toks[pos + 2 : pos + 2 + 2 * k]
            if len(vals) < 2 * k:
                raise IndexError
            out[ref] = [(int(vals[2 * m]), float(vals[2 * m + 1])) for m in range(k)]
            pos += 2 + 2 * k
    except (IndexError, ValueError) as exc:
        raise InputError(
            f"{path} is not an MVSNet pair.txt (count, then per view: id, N, id score ...)"
        ) from exc
    return out


def _mvsnet_folders(folder: Path) -> tuple[Path, Path]:
    """(cams folder, scan folder) for a cams folder or a scan folder holding ``cams/``."""
    folder = Path(folder)
    if (folder / "cams").is_dir():
        return folder / "cams", folder
    return folder, folder.parent


def read_mvsnet_cams(folder: Path, images_dir: Path | None = None) -> tuple[list[str], list[Camera]]:
    """Read an MVSNet ``cams/`` folder (or its scan folder).

    Args:
        folder: the ``cams`` folder, or a scan folder with ``cams/`` (and ``images/``).
        images_dir: where the images are (default: the scan folder's ``images/``). Each index's image is
            ``<index:08d>.<ext>`` there, or the name ``image_names.txt`` (beside ``cams/``) gives.

    Returns:
        Image names relative to ``images_dir`` and cameras (array-index K, sized like the images),
        sorted by index.

    Raises:
        InputError: no cam files, unparsable files, or an image that cannot be found or read.
    """
    cams_dir, scan = _mvsnet_folders(folder)
    files = sorted(p for p in cams_dir.glob("*_cam.txt") if re.fullmatch(r"\d+_cam\.txt", p.name))
    if not files:
        raise InputError(f"{cams_dir} holds no MVSNet cam files (<index:08d>_cam.txt)")
    img_dir = Path(images_dir) if images_dir is not None else scan / "images"
    mapping: dict[int, str] = {}
    names_file = scan / "image_names.txt"
    if names_file.is_file():
        for ln in names_file.read_text().splitlines():
            parts = ln.strip().split(maxsplit=1)
            if len(parts) == 2 and parts[0].isdigit():
                mapping[int(parts[0])] = parts[1]
    names: list[str] = []
    cameras: list[Camera] = []
    for f in files:
        idx = int(f.name.split("_")[0])
        pose, Kc, _ = parse_mvsnet_cam(f.read_text(), str(f))
        R = _check_rotation(pose[:, :3], str(f))
        img = _find_with_stem(img_dir, f"{idx:08d}")
        if img is None and idx in mapping and (img_dir / mapping[idx]).is_file():
            img = img_dir / mapping[idx]
        if img is None:
            raise InputError(
                f"{f}: no image {idx:08d}.* in {img_dir} (and no entry in {names_file}); pass the images "
                "folder the cam files belong to"
            )
        w, h = _image_size(img)
        K = K_from_colmap(Kc)
        _check_principal_point(K, w, h, str(f))
        names.append(img.relative_to(img_dir).as_posix())
        cameras.append(Camera(K, np.c_[R, pose[:, 3]], w, h))
    return names, cameras


def write_mvsnet_cam(path: Path, camera: Camera, depth_range: Sequence[float] = ()) -> None:
    """Write one ``*_cam.txt`` (used by tests; ``deepmvs export`` writes the full scan folder)."""
    from ..core.workspace import atomic_path

    E = np.eye(4)
    E[:3] = camera.cam_from_world
    rows = ["extrinsic"] + [" ".join(f"{x:.17g}" for x in r) for r in E]
    rows += ["", "intrinsic"] + [" ".join(f"{x:.17g}" for x in r) for r in K_to_colmap(camera.K)]
    if depth_range:
        rows += ["", " ".join(f"{x:.9g}" for x in depth_range)]
    with atomic_path(Path(path)) as tmp:
        tmp.write_text("\n".join(rows) + "\n")


# ------------------------------------------------------------------------------------------------
# transforms.json
# ------------------------------------------------------------------------------------------------
def _frame_intrinsics(doc: dict, frame: dict, size: tuple[int, int] | None, what: str):  # noqa: ANN202
    """(K in COLMAP's convention, width, height, distortion (k1, k2, p1, p2)) of one frame."""

    def get(key: str):  # noqa: ANN202
        return frame.get(key, doc.get(key))

    w, h = get("w"), get("h")
    if (w is None or h is None) and size is not None:
        w, h = size
    if w is None or h is None:
        raise InputError(f"{what}: no image size ('w', 'h') and the image could not be read")
    w, h = int(round(float(w))), int(round(float(h)))
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and get("camera_angle_x") is not None:
        fx = 0.5 * w / np.tan(0.5 * float(get("camera_angle_x")))
    if fy is None and get("camera_angle_y") is not None:
        fy = 0.5 * h / np.tan(0.5 * float(get("camera_angle_y")))
    if fx is None and fy is None:
        raise InputError(f"{what}: no focal length (fl_x / fl_y or camera_angle_x)")
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    cx = float(get("cx")) if get("cx") is not None else w / 2.0
    cy = float(get("cy")) if get("cy") is not None else h / 2.0
    model = str(get("camera_model") or "OPENCV").upper()
    dist = tuple(float(get(k) or 0.0) for k in ("k1", "k2", "p1", "p2"))
    extra = [k for k in ("k3", "k4") if float(get(k) or 0.0) != 0.0]
    if "FISHEYE" in model or extra or get("is_fisheye"):
        raise InputError(f"{what}: fisheye / k3-k4 distortion is not supported; undistort the images first")
    Kc = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Kc, w, h, dist


def _resolve_frame_image(base: Path, file_path: str, images_dir: Path | None) -> Path | None:
    cand = base / file_path
    found = cand if cand.is_file() else _find_with_stem(cand.parent, cand.name)
    if found is None and images_dir is not None:
        found = _find_with_stem(Path(images_dir), Path(file_path).name)
        if found is None:
            found = _find_with_stem(Path(images_dir), Path(file_path).stem)
    return found


def _read_transforms(path: Path, images_dir: Path | None):  # noqa: ANN202
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {path} as JSON: {exc}") from exc
    frames = doc.get("frames")
    if not isinstance(frames, list) or not frames:
        raise InputError(f"{path} has no 'frames' list")
    names, cameras, dists = [], [], []
    for k, fr in enumerate(frames):
        what = f"{path} frame {k}"
        if "file_path" not in fr or "transform_matrix" not in fr:
            raise InputError(f"{what}: needs 'file_path' and 'transform_matrix'")
        img = _resolve_frame_image(path.parent, str(fr["file_path"]), images_dir)
        size = _image_size(img) if img is not None else None
        Kc, w, h, dist = _frame_intrinsics(doc, fr, size, what)
        if size is not None and size != (w, h):
            raise InputError(
                f"{what}: {img} is {size[0]}x{size[1]} but the intrinsics are for {w}x{h}; point at the "
                "images the transforms.json describes"
            )
        c2w = np.asarray(fr["transform_matrix"], dtype=np.float64)
        if c2w.shape not in ((4, 4), (3, 4)):
            raise InputError(f"{what}: transform_matrix must be 4 x 4 (or 3 x 4), not {c2w.shape}")
        R_wc = _check_rotation(c2w[:3, :3] @ _GL_TO_CV, what)  # world_from_cam, OpenCV camera axes
        C = c2w[:3, 3]
        R = R_wc.T
        pose = np.c_[R, -R @ C]
        if img is None:
            name = Path(str(fr["file_path"])).as_posix().lstrip("./")
        elif images_dir is not None:
            try:
                name = img.resolve().relative_to(Path(images_dir).resolve()).as_posix()
            except ValueError:
                name = img.name
        else:
            name = img.relative_to(path.parent).as_posix() if img.is_relative_to(path.parent) else img.name
        K = K_from_colmap(Kc)
        _check_principal_point(K, w, h, what)
        names.append(name)
        cameras.append(Camera(K, pose, w, h))
        dists.append(dist)
    return names, cameras, dists


def read_transforms_json(path: Path, images_dir: Path | None = None) -> tuple[list[str], list[Camera]]:
    """Read a NeRF-style ``transforms.json`` (file or its folder) into names and cameras.

    Poses are converted once from camera-to-world with OpenGL axes to ``cam_from_world`` with OpenCV
    axes; ``K`` comes back in the array-index convention. Names are relative to ``images_dir`` when
    given (images are looked up by ``file_path`` first, then by file name in ``images_dir``), else
    relative to the JSON's folder. Distortion coefficients, if any, are ignored here; see
    :func:`known_poses_to_model`.
    """
    names, cameras, _ = _read_transforms(path, images_dir)
    return names, cameras


# ------------------------------------------------------------------------------------------------
# Detection and conversion
# ------------------------------------------------------------------------------------------------
def detect_pose_format(path: Path) -> str:
    """``colmap``, ``mvsnet`` or ``transforms`` for a known-poses path.

    Raises:
        InputError: the path exists but is none of them.
    """
    p = Path(path)
    if p.is_file():
        if p.suffix.lower() == ".json":
            return "transforms"
        if re.fullmatch(r"\d+_cam\.txt", p.name):
            return "mvsnet"
    elif p.is_dir():
        if is_colmap_model(p):
            return "colmap"
        if (p / "transforms.json").is_file():
            return "transforms"
        cams, _ = _mvsnet_folders(p)
        if any(re.fullmatch(r"\d+_cam\.txt", q.name) for q in cams.glob("*_cam.txt")):
            return "mvsnet"
    else:
        raise InputError(f"known poses {p} does not exist")
    raise InputError(
        f"known poses {p} is not a COLMAP model folder (cameras/images .bin/.txt), an MVSNet cams/ "
        "folder (<index:08d>_cam.txt) or a NeRF-style transforms.json"
    )


def _write_model_with_distortion(
    out_dir: Path, names: Sequence[str], cameras: Sequence[Camera], dists: Sequence[tuple[float, ...]]
) -> None:
    """Like :func:`deepmvs_cli.io.colmap_model.write_model`, with OPENCV cameras where there is distortion."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for image_id, (name, cam, dist) in enumerate(zip(names, cameras, dists, strict=True), start=1):
        Kc = K_to_colmap(cam.K)
        if any(d != 0.0 for d in dist):
            model, params = "OPENCV", [Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2], *dist]
        else:
            model, params = "PINHOLE", [Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]]
        pc = pycolmap.Camera(
            model=model, width=int(cam.width), height=int(cam.height), params=params, camera_id=image_id
        )
        rec.add_camera_with_trivial_rig(pc)
        im = pycolmap.Image(name=name, camera_id=image_id, image_id=image_id)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(cam.R), cam.t))
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(out_dir))


def known_poses_to_model(path: Path, out_dir: Path, images_dir: Path | None = None) -> Path:
    """Make ``path`` (COLMAP model, MVSNet cams, or transforms.json) usable as ``SfmOptions.known_poses``.

    A COLMAP model folder is returned unchanged. The other formats are converted to a binary COLMAP
    model written to ``out_dir`` (atomically replaced), with image names relative to ``images_dir``
    (the folder given to ``deepmvs sfm``), and ``out_dir`` is returned.

    Raises:
        InputError: unknown format, unreadable files, images that cannot be found.
    """
    from ..core.workspace import atomic_dir
    from .colmap_model import write_model

    fmt = detect_pose_format(path)
    if fmt == "colmap":
        return Path(path)
    if fmt == "mvsnet":
        p = Path(path)
        names, cameras = read_mvsnet_cams(p.parent if p.is_file() else p, images_dir)
        dists = [(0.0,) * 4] * len(names)
    else:
        names, cameras, dists = _read_transforms(Path(path), images_dir)
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise InputError(f"known poses {path}: several poses for the same image: {', '.join(dup[:5])}")
    out_dir = Path(out_dir)
    with atomic_dir(out_dir) as tmp:
        if any(any(d != 0.0 for d in dist) for dist in dists):
            _write_model_with_distortion(tmp, names, cameras, dists)
        else:
            write_model(tmp, names, cameras)
    return out_dir


def pose_format_neighbors(path: Path) -> dict[str, list[str]] | None:
    """Neighbour lists by image name from an MVSNet ``pair.txt`` beside the cams (None if absent)."""
    if detect_pose_format(path) != "mvsnet":
        return None
    p = Path(path)
    cams_dir, scan = _mvsnet_folders(p.parent if p.is_file() else p)
    pair = scan / "pair.txt"
    if not pair.is_file():
        pair = cams_dir / "pair.txt"
    if not pair.is_file():
        return None
    names, _ = read_mvsnet_cams(cams_dir)
    files = sorted(q for q in cams_dir.glob("*_cam.txt") if re.fullmatch(r"\d+_cam\.txt", q.name))
    by_index = {int(q.name.split("_")[0]): n for q, n in zip(files, names, strict=True)}
    return {
        by_index[i]: [by_index[j] for j, _ in lst if j in by_index]
        for i, lst in read_mvsnet_pairs(pair).items()
        if i in by_index
    }
