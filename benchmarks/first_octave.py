"""SIFT's first octave end to end: ``deepmvs run`` per photo set with ``--first-octave -1`` (COLMAP's
default: the image is doubled before the first octave) and ``0`` (it starts at the extraction size),
back to back on the same machine.

Usage: .venv/bin/python benchmarks/first_octave.py [--sets sceaux,sacre_coeur,ET,kermit]
       [--octaves -1,0] [--phone-crops]

``--phone-crops`` adds two phone-sized sets made from sceaux's photos in a temporary folder (never
written into the project): ``sceaux_1920x1080`` (a centred 16:9 crop of each photo, resized to
1920 x 1080, INTER_AREA) and ``sceaux_1080x1920`` (a centred 9:16 crop, resized to 1080 x 1920: a
portrait phone photo's size and a narrower view of the scene).

Prints per set and octave: the wall time of ``deepmvs -q run``, SfM's stages (from
``WS/logs/sfm.json``), registered images, sparse points, the mean reprojection error (px, at the
photos' resolution), depth and fusion seconds, and the fused cloud's points, floaters and coverage
(as ``benchmarks/clouds.py`` measures them), and how far each octave's camera poses are from the
first octave's, free of each model's gauge (``rot``: the largest difference of a relative rotation
between two images, degrees; ``trans``: the largest difference of a relative translation's
direction, degrees; over every pair of images both registered) and, where the true focal length is
known (sceaux and its crops), the median error of the models' focal lengths (``f_err%``).
The load average is printed per row: wall times under
load are comparable only between rows taken back to back. Skips with a reason when ../shared/data is
absent.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from clouds import deepmvs, floaters
from sfm_options import DATA, SETS

from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.io.views import load_views

#: The columns :func:`run_row` measures (after the callers' own leading columns).
RUN_COLUMNS = (
    "wall extract match map undistort depth fuse registered points3D reproj fused floaters coverage load"
)


def camera_poses(ws: Path) -> dict[str, tuple]:
    """Each registered image's (R, centre, f, width) in ``ws``'s sparse model (``cam_from_world``
    rotation, the camera centre in world coordinates, the focal length in pixels of the undistorted
    image, that image's width)."""
    import numpy as np
    import pycolmap

    rec = pycolmap.Reconstruction(str(Workspace(ws).sparse_dir))
    out = {}
    for img in rec.images.values():
        m = np.asarray(img.cam_from_world().matrix(), np.float64)
        cam = rec.cameras[img.camera_id]
        f = float(np.mean(cam.calibration_matrix()[[0, 1], [0, 1]]))
        out[img.name] = (m[:, :3], np.asarray(img.projection_center(), np.float64), f, int(cam.width))
    return out


def focal_error(poses: dict[str, tuple], true_f: float, photo_width: int) -> float:
    """The median relative error (%) of the models' focal lengths against the true one (in pixels of
    photos ``photo_width`` wide). Undistortion keeps SfM's focal length, but scales an image larger
    than ``--max-image-size`` down to it: where the undistorted width differs from the photo's by
    more than 5 %, the focal length is scaled back by the ratio of the widths (approximate: the
    undistorted image is a few pixels larger or smaller than the photo)."""
    import numpy as np

    def scale(width: int) -> float:
        r = photo_width / width
        return r if abs(r - 1.0) > 0.05 else 1.0

    errors = [abs(p[2] * scale(p[3]) - true_f) / true_f * 100.0 for p in poses.values()]
    return float(np.median(errors))


def pose_difference(a: dict[str, tuple], b: dict[str, tuple]) -> tuple[float, float]:
    """How far b's camera poses are from a's, free of the gauge (each model's own world frame and
    scale): over every pair of images both registered, the largest difference of the relative
    rotation (degrees) and of the relative translation's direction (degrees)."""
    import numpy as np

    def angle(r: np.ndarray) -> float:
        return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))

    def direction(u: np.ndarray, v: np.ndarray) -> float:
        c = float(u @ v / max(np.linalg.norm(u) * np.linalg.norm(v), 1e-12))
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    names = sorted(set(a) & set(b))
    if len(names) < 2:
        return float("nan"), float("nan")
    rot = trans = 0.0
    for i, m in enumerate(names):
        for n in names[i + 1 :]:
            # n_from_m = R_n R_m^T; the direction of m's centre seen from n, in n's camera axes
            ra, rb = a[n][0] @ a[m][0].T, b[n][0] @ b[m][0].T
            rot = max(rot, angle(ra @ rb.T))
            ta = a[n][0] @ (a[m][1] - a[n][1])
            tb = b[n][0] @ (b[m][1] - b[n][1])
            trans = max(trans, direction(ta, tb))
    return rot, trans


def run_row(
    images: Path, extra: list[str], src: Path | None = None, poses: dict | None = None
) -> tuple[list[str], dict]:
    """``deepmvs -q run IMAGES [EXTRA]`` in a temporary workspace (with the checkout ``src``, default
    this one): the :data:`RUN_COLUMNS` cells and SfM's ``result`` from ``logs/sfm.json``. Matching and
    mapping include an exhaustive fallback's second pass (``--matcher auto``). ``poses``: a dict that
    receives the run's camera poses (:func:`camera_poses`)."""
    with tempfile.TemporaryDirectory() as tmp:
        ws, cloud = Path(tmp) / "ws", Path(tmp) / "cloud.ply"
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        deepmvs(["-q", "run", str(images), "-w", str(ws), "-o", str(cloud), *extra], src)
        wall = time.perf_counter() - t0
        sfm = json.loads((ws / "logs" / "sfm.json").read_text())
        t, r = sfm["timings_s"], sfm["result"]
        t["match"] = t.get("match", 0.0) + t.get("match_fallback", 0.0)
        t["map"] = t.get("map", 0.0) + t.get("map_fallback", 0.0)
        dep_log = json.loads((ws / "logs" / "depth.json").read_text())
        dep = {"wall": dep_log["wall_s"]} if "wall_s" in dep_log else dep_log["timings_s"]  # older: summed
        fus = json.loads((ws / "logs" / "fuse.json").read_text())["timings_s"]
        n, fl = floaters(cloud)
        first = sorted(e.name for e in load_views(Workspace(ws)))[0]
        png = Path(tmp) / "view.png"
        view = ["preview", str(cloud), "-w", str(ws), "--view", first, "-o", str(png), "--json"]
        cov = json.loads(deepmvs(view, None).stdout).get("coverage", float("nan"))
        if poses is not None:
            poses.update(camera_poses(ws))
    cells = [
        f"{wall:.1f}",
        *(f"{t.get(k, float('nan')):.1f}" for k in ("extract", "match", "map", "undistort")),
        f"{sum(dep.values()):.1f}",
        f"{sum(fus.values()):.1f}",
        f"{r['num_registered']}/{r['num_input_images']}",
        str(r["num_points3D"]),
        f"{r['mean_reproj_error']:.3f}",
        str(n),
        f"{fl:.3f}",
        f"{cov:.3f}",
        f"{load:.1f}",
    ]
    return cells, r


#: sceaux's focal length in its photos' pixels (``images/K.txt``) and the photos' width
SCEAUX_F, SCEAUX_WIDTH = 2905.88, 2832
PHONE_SIZES = ((1920, 1080), (1080, 1920))


def phone_crops(src: Path, out: Path, size: tuple[int, int]) -> tuple[Path, int]:
    """A centred crop of each photo in ``src`` with the aspect of ``size`` (w, h), resized to it; and
    the crops' width before the resize (of the last photo: sceaux's are all one size)."""
    import cv2

    out.mkdir(parents=True, exist_ok=True)
    w, h = size
    cw = w
    for p in sorted(src.glob("*.[jJ][pP][gG]")):
        img = cv2.imread(str(p))
        ih, iw = img.shape[:2]
        cw, ch = (iw, round(iw * h / w)) if iw * h / w <= ih else (round(ih * w / h), ih)
        x0, y0 = (iw - cw) // 2, (ih - ch) // 2
        crop = img[y0 : y0 + ch, x0 : x0 + cw]
        cv2.imwrite(
            str(out / p.name),
            cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA),
            [cv2.IMWRITE_JPEG_QUALITY, 95],
        )
    return out, cw


def phone_sets(tmp: Path) -> dict[str, tuple[Path, float, int]]:
    """sceaux's photos as phone-sized sets under ``tmp``: {name: (folder, true focal length in the
    crops' pixels, their width)} for each of :data:`PHONE_SIZES`."""
    out = {}
    for w, h in PHONE_SIZES:
        folder, cw = phone_crops(SETS["sceaux"], tmp / f"{w}x{h}", (w, h))
        out[f"sceaux_{w}x{h}"] = (folder, SCEAUX_F * w / cw, w)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", default="sceaux,sacre_coeur,ET,kermit")
    ap.add_argument("--octaves", default="-1,0")
    ap.add_argument("--phone-crops", action="store_true", help="add 1920x1080 and 1080x1920 crops of sceaux")
    args = ap.parse_args()
    if not DATA.is_dir():
        sys.exit(f"skipped: {DATA} not found (see ../shared/data/INDEX.md)")
    print(f"# {os.cpu_count()} CPUs")
    print(" | ".join(["set", "octave", *RUN_COLUMNS.split(), "rot", "trans", "f_err%"]))
    with tempfile.TemporaryDirectory() as tmp:
        sets = {name: SETS[name] for name in args.sets.split(",") if name}
        truth = {"sceaux": (SCEAUX_F, SCEAUX_WIDTH)}  # set -> (true focal length, photo width)
        if args.phone_crops:
            for name, (folder, f, width) in phone_sets(Path(tmp)).items():
                sets[name], truth[name] = folder, (f, width)
        for name, images in sets.items():
            first: dict = {}
            for octave in args.octaves.split(","):
                got: dict = {}
                cells, _ = run_row(images, ["--first-octave", octave], poses=got)
                first = first or got
                rot, trans = pose_difference(first, got)
                ferr = focal_error(got, *truth[name]) if name in truth else float("nan")
                row = [name, octave, *cells, f"{rot:.3f}", f"{trans:.3f}", f"{ferr:.2f}"]
                print(" | ".join(row), flush=True)


if __name__ == "__main__":
    main()
