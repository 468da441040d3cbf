"""Structure from motion: photos -> undistorted PINHOLE model, entirely through pycolmap 4.x.

Steps: validate the photos, extract SIFT features (CPU), match them (exhaustive or sequential), run
incremental mapping (or, with known poses, triangulate points with the poses held fixed), undistort
to PINHOLE, then move the results into the workspace (:class:`~deepmvs_cli.core.workspace.Workspace`):
``database.db``, ``images/`` (undistorted, same names as in the model) and ``sparse/`` (binary).

Everything is built in a fresh folder under ``ws.scratch_dir`` and only renamed into place at the
end, so a failure leaves an existing workspace as it was (old results survive a failed overwrite).
The raw (distorted) model is kept in ``ws.scratch_dir / "raw_sparse"``.

COLMAP's own log lines go to ``ws.colmap_log_path("sfm")``, never to the terminal: glog writes to
stderr, and file descriptors 1 and 2 point at the log file while pycolmap runs (the rich console is
pointed at a saved copy of the terminal's stderr meanwhile). The log is also read back, line by line,
to drive the progress bars of the stages that have no pycolmap callback.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import math
import os
import re
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from struct import error as struct_error
from typing import Any

from ..core import console as con
from ..core.errors import InputError, PipelineError
from ..core.settings import SFM_MATCHERS as MATCHERS
from ..core.settings import SfmOptions
from ..core.workspace import Workspace, locked
from ..io.colmap_model import add_camera_copy

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
#: Minimum triangulation angle (degrees) with known poses: small-baseline pairs (video frames, DeMoN-style
#: pairs at 0.5-1 degree) still get points; the range rule's 99th percentile tolerates the noisier ones.
KNOWN_POSES_MIN_ANGLE = 0.25
RAW_MODEL_DIRNAME = "raw_sparse"  # under ws.scratch_dir: the distorted model before undistortion


@dataclass
class SfmResult:
    num_input_images: int
    num_registered: int
    num_points3D: int
    skipped_images: list[str] = field(default_factory=list)
    mean_reproj_error: float = float("nan")
    timings: dict[str, float] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------
# Input validation
# ------------------------------------------------------------------------------------------------
def camera_model_names() -> list[str]:
    """Names of the camera models COLMAP knows (``SIMPLE_RADIAL``, ``PINHOLE``, ``OPENCV``, ...)."""
    import pycolmap

    return [n for n in pycolmap.CameraModelId.__members__ if n != "INVALID"]


def validate_options(options: SfmOptions) -> SfmOptions:
    """Check option values; returns the options with the camera model name normalised to upper case.

    Raises:
        InputError: an option has an unusable value.
    """
    if options.matcher not in MATCHERS:
        raise InputError(f"unknown matcher {options.matcher!r}: use one of {', '.join(MATCHERS)}")
    models = camera_model_names()
    model = str(options.camera_model).strip().upper()
    if model not in models:
        raise InputError(f"unknown camera model {options.camera_model!r}: use one of {', '.join(models)}")
    if int(options.max_image_size) < 1:
        raise InputError(f"max image size must be a positive number of pixels (got {options.max_image_size})")
    if int(options.num_threads) == 0 or int(options.num_threads) < -1:
        raise InputError(
            f"num_threads must be -1 (all cores) or a positive count (got {options.num_threads})"
        )
    return dataclasses.replace(options, camera_model=model)


def list_images(images_dir: Path) -> list[str]:
    """Image files under ``images_dir`` (recursive, case-insensitive extensions), as sorted '/' names.

    Raises:
        InputError: the folder is missing, not a folder, or holds no images.
    """
    images_dir = Path(images_dir)
    if not images_dir.exists():
        raise InputError(f"image folder {images_dir} does not exist: pass the folder that holds your photos")
    if not images_dir.is_dir():
        raise InputError(f"{images_dir} is not a folder: pass the folder that holds your photos")
    names = sorted(
        p.relative_to(images_dir).as_posix()
        for p in images_dir.rglob("*")
        if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()
    )
    if not names:
        raise InputError(
            f"no images in {images_dir}: expected {'/'.join(e[1:] for e in IMAGE_EXTENSIONS)} files "
            "(subfolders are searched too)"
        )
    return names


def _image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of a decodable image (pixels as stored, EXIF orientation ignored), else None."""
    from ..core.images import image_size

    return image_size(path)


def check_images(images_dir: Path, names: Sequence[str], num_threads: int = -1) -> dict[str, tuple[int, int]]:
    """Decode every image; returns ``{name: (width, height)}`` of the readable ones (decoder noise muted)."""
    workers = (os.cpu_count() or 1) if num_threads < 1 else num_threads
    with _muted_fds(), ThreadPoolExecutor(max_workers=max(1, min(workers, 16))) as pool:
        sizes = list(pool.map(lambda n: _image_size(Path(images_dir) / n), names))
    return {n: s for n, s in zip(names, sizes, strict=True) if s is not None}


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _name_list(names: Sequence[str], limit: int = 8) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


# ------------------------------------------------------------------------------------------------
# COLMAP output -> log file, progress from the log
# ------------------------------------------------------------------------------------------------
def _fflush_all() -> None:
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def _muted_fds() -> Iterator[None]:
    """Send fds 1 and 2 to /dev/null (C-level decoder warnings), for blocks that print nothing we need."""
    with _fds_to(os.devnull, mode=os.O_WRONLY):
        yield


def _stderr_is_fd2() -> bool:
    try:
        return sys.stderr is not None and sys.stderr.fileno() == 2
    except (AttributeError, OSError, ValueError):
        return False


@contextlib.contextmanager
def _fds_to(path: str | os.PathLike[str], mode: int) -> Iterator[None]:
    """Point fds 1 and 2 at ``path``; the rich console keeps writing to the terminal's stderr."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    _fflush_all()
    target = os.open(path, mode, 0o644)
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    redirect_console = _stderr_is_fd2()
    term = None
    prev_file = getattr(con.console, "_file", None)
    try:
        if redirect_console:
            term = open(os.dup(saved[2]), "w", buffering=1, encoding="utf-8", errors="replace")  # noqa: SIM115
            con.console.file = term
        for fd in (1, 2):
            os.dup2(target, fd)
        yield
    finally:
        _fflush_all()
        for fd in (1, 2):
            os.dup2(saved[fd], fd)
            os.close(saved[fd])
        os.close(target)
        if redirect_console:
            con.console.file = prev_file  # None restores rich's "whatever sys.stderr is now"
            if term is not None:
                term.close()


@contextlib.contextmanager
def colmap_output_to(log_path: Path) -> Iterator[None]:
    """Route all of COLMAP's output (glog, std::cout/cerr) to ``log_path`` (truncated) for the block."""
    import pycolmap

    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    glog = pycolmap.logging
    flags = ("logtostderr", "alsologtostderr", "colorlogtostderr", "stderrthreshold", "minloglevel")
    saved = {}
    for name in flags:
        with contextlib.suppress(Exception):
            saved[name] = getattr(glog, name)
    try:
        glog.logtostderr = True  # glog writes only to stderr (= the log file), never to files of its own
        glog.colorlogtostderr = False
        glog.minloglevel = 0
        with _fds_to(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC):
            yield
    finally:
        for name, value in saved.items():
            with contextlib.suppress(Exception):
                setattr(glog, name, value)


class _LogProgress:
    """Tails the COLMAP log and turns known lines into progress updates of the current stage."""

    def __init__(self, log_path: Path, progress: Any) -> None:
        self._path = Path(log_path)
        self._progress = progress
        self._lock = threading.Lock()
        self._stage: tuple[int, re.Pattern[str], Callable[[re.Match[str]], tuple[float, float | None]]] | None
        self._stage = None
        self._count = 0
        self._pos = 0
        self._partial = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="colmap-log-progress", daemon=True)

    def __enter__(self) -> _LogProgress:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def watch(
        self, task_id: int, pattern: str, parse: Callable[[re.Match[str]], tuple[float, float | None]]
    ) -> None:
        with self._lock:
            self._stage = (task_id, re.compile(pattern), parse)
            self._count = 0

    def unwatch(self) -> None:
        self.poll()
        with self._lock:
            self._stage = None

    def count(self) -> int:
        with self._lock:
            self._count += 1
            return self._count

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self.poll()
        self.poll()

    def poll(self) -> None:
        with self._lock:
            try:
                with open(self._path, encoding="utf-8", errors="replace") as f:
                    f.seek(self._pos)
                    chunk = f.read()
                    self._pos = f.tell()
            except OSError:
                return
            text = self._partial + chunk
            lines = text.split("\n")
            self._partial = lines.pop()
            stage = self._stage
        if stage is None:
            return
        task_id, pattern, parse = stage
        for line in lines:
            m = pattern.search(line)
            if m:
                completed, total = parse(m)
                if total is not None:
                    self._progress.update(task_id, completed=completed, total=total)
                else:
                    self._progress.update(task_id, completed=completed)


# ------------------------------------------------------------------------------------------------
# Workspace transactions
# ------------------------------------------------------------------------------------------------
def _install(moves: Sequence[tuple[Path, Path]], backup_dir: Path) -> None:
    """Rename each staged path onto its target; on any failure put every target back as it was."""
    done: list[tuple[Path, Path, Path | None]] = []  # (staged, target, backup)
    try:
        for i, (staged, target) in enumerate(moves):
            backup = None
            if target.exists() or target.is_symlink():
                backup = backup_dir / f"old-{i}-{target.name}"
                os.replace(target, backup)
            done.append((staged, target, backup))
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(staged, target)
    except BaseException:
        for staged, target, backup in reversed(done):
            with contextlib.suppress(OSError):
                if (target.exists() or target.is_symlink()) and not staged.exists():
                    os.replace(target, staged)
                if backup is not None:
                    os.replace(backup, target)
        raise


def _existing_model_summary(ws: Workspace) -> tuple[int, int, float]:
    import pycolmap

    try:
        rec = pycolmap.Reconstruction(str(ws.sparse_dir))
        return rec.num_reg_images(), rec.num_points3D(), float(rec.compute_mean_reprojection_error())
    except Exception:  # an unreadable model is reported by the steps that read it
        return 0, 0, float("nan")


LOW_DISK_BYTES = 64 * 2**20  # below this much free space a COLMAP failure is reported as a full disk


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[-1].strip() if text else type(exc).__name__


@contextlib.contextmanager
def _colmap_call(what: str, log_path: Path) -> Iterator[None]:
    """Turn pycolmap's exceptions into a one-line :class:`PipelineError` that points at the log."""
    try:
        yield
    except (InputError, PipelineError):
        raise
    except Exception as exc:
        # COLMAP reports a full disk as "std::bad_alloc", "No registered database factory" and the
        # like: say what happened when the workspace's file system is (nearly) full
        try:
            free = shutil.disk_usage(Path(log_path).parent).free
        except OSError:
            free = None
        if free is not None and free < LOW_DISK_BYTES:
            raise PipelineError(
                f"{what} failed: the disk holding {Path(log_path).parent} is full ({free / 2**20:.0f} MiB "
                f"free); free space or choose another -w, then rerun (COLMAP said: {_first_line(exc)})"
            ) from exc
        raise PipelineError(f"{what} failed: {_first_line(exc)} (COLMAP log: {log_path})") from exc


# ------------------------------------------------------------------------------------------------
# Known poses
# ------------------------------------------------------------------------------------------------
def raw_quaternions(path: Path) -> dict[str, tuple[float, float, float, float]]:
    """The stored (unnormalised) rotation quaternion of each image of a COLMAP model folder.

    Read by hand because pycolmap normalises quaternions on load, so a zero (or NaN) quaternion would
    silently become a rotation; COLMAP's images.txt / images.bin layouts are documented and stable.
    """
    import struct

    path = Path(path)
    out: dict[str, tuple[float, float, float, float]] = {}
    if (path / "images.txt").is_file():
        # two lines per image (the second, its 2D points, may be empty): keep empty lines for pairing
        lines = (path / "images.txt").read_text(errors="replace").splitlines()
        data = [ln for ln in lines if not ln.lstrip().startswith("#")]
        for ln in data[0::2]:
            f = ln.split()
            if len(f) >= 10:
                try:
                    out[" ".join(f[9:])] = tuple(float(x) for x in f[1:5])  # type: ignore[assignment]
                except ValueError:
                    continue
        return out
    raw = (path / "images.bin").read_bytes()
    (n,), o = struct.unpack_from("<Q", raw, 0), 8
    for _ in range(n):
        q = struct.unpack_from("<4d", raw, o + 4)
        o += 4 + 56 + 4  # image_id, qvec + tvec, camera_id
        end = raw.index(b"\0", o)
        name = raw[o:end].decode("utf-8", "replace")
        o = end + 1
        (npts,) = struct.unpack_from("<Q", raw, o)
        o += 8 + 24 * npts
        out[name] = q
    return out


def _load_known_poses(path: Path, names: Sequence[str], sizes: dict[str, tuple[int, int]], images_dir: Path):
    """Read the trusted model; returns a clean reconstruction (posed images, trivial rigs, no points).

    Raises:
        InputError: not a model, no posed images, images missing from ``images_dir``, or size mismatches.
    """
    import pycolmap

    from ..io.colmap_model import require_colmap_model

    path = require_colmap_model(path, "known poses ")
    try:
        model = pycolmap.Reconstruction(str(path))
    except Exception as exc:
        raise InputError(f"cannot read the known-poses model {path}: {_first_line(exc)}") from exc
    posed = sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.name)
    if len(posed) < 2:
        raise InputError(f"known-poses model {path} has {len(posed)} posed images; it needs at least 2")
    import numpy as np

    try:
        quats = raw_quaternions(path)
    except (OSError, ValueError, struct_error) as exc:
        raise InputError(f"cannot read the known-poses model {path}: {_first_line(exc)}") from exc
    bad = [n for n, q in quats.items() if not (np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6)]
    if bad:
        raise InputError(
            f"known-poses model {path}: {_plural(len(bad), 'image')} with a zero or non-finite rotation "
            f"quaternion ({_name_list(bad)}); write QW QX QY QZ of a unit quaternion (identity: 1 0 0 0)"
        )
    listed = set(names)
    missing = [im.name for im in posed if im.name not in listed]
    if missing:
        raise InputError(
            f"{_plural(len(missing), 'image')} of the known-poses model {path} not found in {images_dir}: "
            f"{_name_list(missing)} (image names in the model must be paths relative to the image folder)"
        )
    rec = pycolmap.Reconstruction()
    for im in posed:
        if im.name not in sizes:  # unreadable: warned about and skipped by the caller
            continue
        cam = model.camera(im.camera_id)
        if (cam.width, cam.height) != sizes[im.name]:
            w, h = sizes[im.name]
            raise InputError(
                f"known-poses camera {im.camera_id} ({path}) is {cam.width}x{cam.height} but {im.name} is "
                f"{w}x{h}: the model must describe the images at the size they have on disk"
            )
        add_camera_copy(rec, cam)
        new = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(new, im.cam_from_world())
    if rec.num_reg_images() < 2:
        raise InputError(f"fewer than 2 images of the known-poses model {path} are readable in {images_dir}")
    return rec


def _write_database_layout(rec: Any, database_path: Path) -> None:
    """Add the reconstruction's rigs, cameras, frames and images to a new database with the same ids.

    Feature extraction then reuses these entries (it matches images by name), so the database ids equal
    the model's ids, which ``triangulate_points`` requires.
    """
    import pycolmap

    db = pycolmap.Database.open(str(database_path))
    try:
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for cam in rec.cameras.values():
            db.write_camera(cam, use_camera_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for im in rec.images.values():
            db.write_image(im, use_image_id=True)
    finally:
        db.close()


def _database_image_names(database_path: Path) -> set[str]:
    import pycolmap

    db = pycolmap.Database.open(str(database_path))
    try:
        return {im.name for im in db.read_all_images() if db.exists_keypoints(im.image_id)}
    finally:
        db.close()


# ------------------------------------------------------------------------------------------------
# The step
# ------------------------------------------------------------------------------------------------
def _block(m: re.Match[str]) -> tuple[float, float | None]:
    i, n, j, k = (int(g) for g in m.groups())
    return (i - 1) * k + (j - 1), n * k


def _indexed(m: re.Match[str]) -> tuple[float, float | None]:
    return int(m.group(1)) - 1, int(m.group(2))


def _done(m: re.Match[str]) -> tuple[float, float | None]:
    return int(m.group(1)), int(m.group(2))


def check_input_folder(images_dir: Path, ws: Workspace) -> None:
    """Inputs are read-only: refuse a photo folder that ``sfm`` would write into (the workspace's
    ``images/`` holds undistorted re-encodes with the same names) or that holds the workspace (its own
    outputs would be read back as photos on the next run)."""
    src, wimg, root = images_dir.resolve(), ws.images_dir.resolve(), ws.root.resolve()
    if src == wimg or wimg in src.parents:
        where = "is" if src == wimg else "is inside"
        raise InputError(
            f"the photo folder {images_dir} {where} the workspace's images folder {ws.images_dir}, which sfm "
            "fills with undistorted copies under the same names: your photos would be overwritten. Move the "
            f"photos elsewhere (e.g. {ws.root / 'photos'}) or choose another workspace with -w"
        )
    if src == root or src in root.parents:
        raise InputError(
            f"the workspace {ws.root} is inside the photo folder {images_dir} (or is it): sfm would write "
            "its images/ among your photos and read its own outputs as photos next time; use a workspace "
            "folder outside the photos"
        )


@locked("sfm", create=True)
def run_sfm(images_dir: Path, ws: Workspace, options: SfmOptions = SfmOptions()) -> SfmResult:  # noqa: B008
    """Photos in ``images_dir`` -> ``ws.database_path``, ``ws.images_dir``, ``ws.sparse_dir``.

    Raises:
        InputError: missing/empty folder, fewer than 2 readable images, bad options or known-poses model.
        PipelineError: COLMAP failed or registered fewer than 2 images (the workspace is left unchanged).
    """
    import pycolmap

    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    images_dir = Path(images_dir)
    options = validate_options(options)
    check_input_folder(images_dir, ws)
    names = list_images(images_dir)

    if ws.has_model() and not options.overwrite:
        n_reg, n_pts, err = _existing_model_summary(ws)
        if n_reg >= 2:
            con.info(
                f"sfm: {ws.sparse_dir} already holds a model ({_plural(n_reg, 'image')}, {n_pts} points); "
                "skipping (overwrite to recompute)"
            )
            return SfmResult(len(names), n_reg, n_pts, [], err, {"total": time.perf_counter() - t_start})
        # a truncated or empty model (a full disk, a killed copy) is not a finished step: redo it
        con.warn(
            f"sfm: {ws.sparse_dir} holds no usable model ({_plural(n_reg, 'registered image')}); "
            "recomputing it"
        )
        options = dataclasses.replace(options, overwrite=True)

    # -- readable images ---------------------------------------------------------------------------
    t0 = time.perf_counter()
    sizes = check_images(images_dir, names, options.num_threads)
    skipped = [n for n in names if n not in sizes]
    if len(sizes) < 2:
        if not skipped:  # every image reads: there are just too few
            raise InputError(
                f"{images_dir} holds {_plural(len(names), 'image')}; SfM needs at least 2 overlapping photos"
            )
        what = f"only {len(sizes)} of {_plural(len(names), 'image')}" if sizes else "none of the images"
        raise InputError(
            f"{what} in {images_dir} can be read; unreadable or corrupt: {_name_list(skipped)} "
            "(replace them with valid jpg/png/tif files; SfM needs at least 2 overlapping photos)"
        )
    for name in skipped:
        con.warn(f"skipping unreadable or corrupt image {images_dir / name}")

    known = None
    if options.known_poses is not None:
        from ..io.pose_import import known_poses_to_model

        model_dir = known_poses_to_model(Path(options.known_poses), ws.imported_poses_dir, images_dir)
        known = _load_known_poses(model_dir, names, sizes, images_dir)
        use = sorted(known.images[i].name for i in known.reg_image_ids())
        if len(use) < len(sizes):
            con.info(
                f"sfm: known poses cover {_plural(len(use), 'image')}; "
                f"ignoring the other {len(sizes) - len(use)} in {images_dir}"
            )
    else:
        use = [n for n in names if n in sizes]
        if options.single_camera and len({sizes[n] for n in use}) > 1:
            by_size: dict[tuple[int, int], str] = {}
            for n in use:
                by_size.setdefault(sizes[n], n)
            examples = ", ".join(f"{n} is {w}x{h}" for (w, h), n in list(by_size.items())[:3])
            raise InputError(
                f"single camera needs images of one size, but in {images_dir} {examples}: "
                "drop the single-camera option or resize the photos"
            )
    timings["validate"] = time.perf_counter() - t0

    # -- work in scratch -----------------------------------------------------------------------------
    log_path = ws.colmap_log_path("sfm")
    created = [p for p in (ws.root, ws.scratch_dir) if not p.exists()]
    ws.scratch_dir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="sfm-", dir=ws.scratch_dir))
    try:
        extracted = _run_colmap(images_dir, use, known, options, work, log_path, timings)
        skipped += [n for n in use if n not in extracted]

        # -- install -------------------------------------------------------------------------------
        t0 = time.perf_counter()
        und = work / "undistorted"
        staged_sparse = work / "sparse"
        with _colmap_call("reading the undistorted model", log_path):
            rec = pycolmap.Reconstruction(str(und / "sparse"))
            staged_sparse.mkdir()
            rec.write_binary(str(staged_sparse))  # binary, whatever the undistorter wrote
        moves = [
            (work / "database.db", ws.database_path),
            (und / "images", ws.images_dir),
            (work / "raw", ws.scratch_dir / RAW_MODEL_DIRNAME),
            (staged_sparse, ws.sparse_dir),  # last: has_model() is true only once everything is in place
        ]
        backups = work / "backup"
        backups.mkdir()
        _install(moves, backups)
        timings["install"] = time.perf_counter() - t0
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        for p in reversed(created):  # folders this run created, if empty (the COLMAP log stays)
            with contextlib.suppress(OSError):
                p.rmdir()
        raise
    # Outputs of later steps were computed from the replaced model (other ids, poses, scale): drop them.
    stale = [
        p for p in (ws.views_path, ws.sweep_dir, ws.probs_dir, ws.depth_dir, ws.fused_path) if p.exists()
    ]
    if stale:
        con.warn(f"removed outputs of the previous model: {', '.join(p.name for p in stale)}")
        for p in stale:
            os.replace(p, work / f"stale-{p.name}")
    shutil.rmtree(work, ignore_errors=True)

    timings["total"] = time.perf_counter() - t_start
    result = SfmResult(
        num_input_images=len(names),
        num_registered=int(rec.num_reg_images()),
        num_points3D=int(rec.num_points3D()),
        skipped_images=skipped,
        mean_reproj_error=float(rec.compute_mean_reprojection_error()),
        timings=timings,
    )
    opts = {**dataclasses.asdict(options), "images_dir": str(images_dir)}
    ws.write_log("sfm", opts, timings, result=dataclasses.asdict(result), colmap_log=str(log_path))
    con.info(
        f"sfm: registered {result.num_registered}/{len(use)} images, {result.num_points3D} points, "
        f"mean reprojection error {result.mean_reproj_error:.2f} px"
    )
    return result


def _run_colmap(
    images_dir: Path,
    use: list[str],
    known: Any,
    options: SfmOptions,
    work: Path,
    log_path: Path,
    timings: dict[str, float],
) -> set[str]:
    """Extraction, matching, mapping/triangulation and undistortion inside ``work``.

    Writes ``work/database.db``, ``work/raw`` (the distorted model) and ``work/undistorted/{images,sparse}``;
    returns the names of the images whose features were extracted.
    """
    import pycolmap

    db_path = work / "database.db"
    raw = work / "raw"
    raw.mkdir()
    nthreads = int(options.num_threads)
    n = len(use)

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.use_gpu = False
    extraction.max_image_size = int(options.max_image_size)
    extraction.num_threads = nthreads
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = nthreads
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = nthreads
    if known is not None:
        # Posed few-view input (pairs, short clips, RGB-D rigs): COLMAP's defaults drop every track
        # seen by only two images and every point under 1.5 degrees of triangulation angle, which
        # leaves 0 points for two or three frames with small baselines. Poses are trusted here, so
        # two-view tracks are kept and the angle floor lowered (see KNOWN_POSES_MIN_ANGLE).
        mapping.triangulation.ignore_two_view_tracks = False
        mapping.triangulation.min_angle = KNOWN_POSES_MIN_ANGLE
        mapping.mapper.filter_min_tri_angle = KNOWN_POSES_MIN_ANGLE
        con.info(
            f"sfm: known poses: keeping two-view tracks, minimum triangulation angle "
            f"{KNOWN_POSES_MIN_ANGLE} deg (COLMAP default 1.5)"
        )
    camera_mode = pycolmap.CameraMode.SINGLE if options.single_camera else pycolmap.CameraMode.AUTO

    with colmap_output_to(log_path), con.progress() as bar, _LogProgress(log_path, bar) as logp:
        # -- features ------------------------------------------------------------------------------
        t0 = time.perf_counter()
        task = bar.add_task("extracting features", total=n)
        logp.watch(task, r"Processed file \[(\d+)/(\d+)\]", _done)
        with _colmap_call("feature extraction", log_path):
            if known is not None:
                _write_database_layout(known, db_path)
            pycolmap.extract_features(
                db_path,
                images_dir,
                image_names=use,
                camera_mode=camera_mode,
                reader_options=reader,
                extraction_options=extraction,
                device=pycolmap.Device.cpu,
            )
            extracted = _database_image_names(db_path)
        logp.unwatch()
        bar.update(task, completed=n)
        timings["extract"] = time.perf_counter() - t0
        failed = [x for x in use if x not in extracted]
        for x in failed:
            con.warn(f"COLMAP could not read {images_dir / x}; skipping it")
        if len(extracted) < 2:
            raise PipelineError(
                f"features could be extracted from only {len(extracted)} images in {images_dir}: "
                f"convert the photos to plain 8-bit jpg/png (COLMAP log: {log_path})"
            )

        # -- matching ------------------------------------------------------------------------------
        t0 = time.perf_counter()
        task = bar.add_task(f"matching ({options.matcher})", total=None)
        with _colmap_call("feature matching", log_path):
            if options.matcher == "sequential":
                seq = pycolmap.SequentialPairingOptions()
                seq.overlap = int(options.overlap)
                logp.watch(task, r"Processing image \[(\d+)/(\d+)\]", _indexed)
                pycolmap.match_sequential(
                    db_path, matching_options=matching, pairing_options=seq, device=pycolmap.Device.cpu
                )
            elif options.matcher == "spatial" and known is not None:
                pairs = work / "spatial_pairs.txt"
                n_pairs = write_spatial_pairs(known, sorted(extracted), options.overlap, pairs)
                con.info(f"sfm: spatial matching, {n_pairs} pairs ({options.overlap} nearest per image)")
                imported = pycolmap.ImportedPairingOptions()
                imported.match_list_path = str(pairs)
                pycolmap.match_image_pairs(
                    db_path, matching_options=matching, pairing_options=imported, device=pycolmap.Device.cpu
                )
            elif options.matcher == "spatial":
                with pycolmap.Database.open(db_path) as db:
                    n_priors = db.num_pose_priors()
                if n_priors < 2:
                    raise InputError(
                        f"--matcher spatial needs camera positions: the photos in {images_dir} carry no GPS "
                        "(EXIF); give --known-poses, or use --matcher sequential (video) or exhaustive"
                    )
                spatial = pycolmap.SpatialPairingOptions()
                spatial.max_num_neighbors = int(options.overlap)
                pycolmap.match_spatial(
                    db_path, matching_options=matching, pairing_options=spatial, device=pycolmap.Device.cpu
                )
            else:
                pairing = pycolmap.ExhaustivePairingOptions()
                pairing.block_size = max(10, min(50, math.ceil(len(extracted) / 4)))  # finer progress
                logp.watch(task, r"Processing block \[(\d+)/(\d+), (\d+)/(\d+)\]", _block)
                pycolmap.match_exhaustive(
                    db_path, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
                )
        logp.unwatch()
        bar.update(task, total=1, completed=1)
        timings["match"] = time.perf_counter() - t0

        # -- poses and points ----------------------------------------------------------------------
        t0 = time.perf_counter()
        if known is not None:
            task = bar.add_task("triangulating (known poses)", total=known.num_reg_images())
            logp.watch(task, r"Triangulating image #\d+", lambda m: (logp.count(), None))
            with _colmap_call("triangulation with known poses", log_path):
                rec = pycolmap.triangulate_points(
                    known,
                    db_path,
                    images_dir,
                    raw,
                    clear_points=True,
                    options=mapping,
                    refine_intrinsics=False,
                )
            logp.unwatch()
            bar.update(task, completed=known.num_reg_images())
            timings["triangulate"] = time.perf_counter() - t0
        else:
            task = bar.add_task("mapping", total=len(extracted))
            registered = [0]

            def initial_pair() -> None:
                registered[0] += 2
                bar.update(task, completed=min(registered[0], len(extracted)))

            def next_image() -> None:
                registered[0] += 1
                bar.update(task, completed=min(registered[0], len(extracted)))

            with _colmap_call("incremental mapping", log_path):
                models = pycolmap.incremental_mapping(
                    db_path,
                    images_dir,
                    work / "mapping",
                    options=mapping,
                    initial_image_pair_callback=initial_pair,
                    next_image_callback=next_image,
                )
            rec = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
            n_reg = 0 if rec is None else rec.num_reg_images()
            bar.update(task, completed=n_reg)
            timings["map"] = time.perf_counter() - t0
            if n_reg < 2:
                raise PipelineError(
                    f"SfM registered {n_reg} of {len(extracted)} images from {images_dir}: the photos need "
                    "more overlap (take more photos, each sharing most of its view with the next), use the "
                    "sequential matcher for video frames, try the single-camera option if one camera took "
                    f"them all, or a larger max image size (COLMAP log: {log_path})"
                )
            if len(models) > 1:
                con.warn(
                    f"SfM split the photos into {len(models)} models; keeping the largest "
                    f"({n_reg} of {len(extracted)} images)"
                )
        with _colmap_call("writing the sparse model", log_path):
            rec.write_binary(str(raw))

        # -- undistortion --------------------------------------------------------------------------
        t0 = time.perf_counter()
        task = bar.add_task("undistorting", total=rec.num_reg_images())
        logp.watch(task, r"Undistorting image \[(\d+)/(\d+)\]", _indexed)
        undistort = pycolmap.UndistortCameraOptions()
        undistort.max_image_size = int(options.max_image_size)
        with _colmap_call("image undistortion", log_path):
            pycolmap.undistort_images(
                work / "undistorted",
                raw,
                images_dir,
                output_type="COLMAP",
                undistort_options=undistort,
                num_threads=nthreads,
            )
        logp.unwatch()
        bar.update(task, completed=rec.num_reg_images())
        timings["undistort"] = time.perf_counter() - t0
    return extracted


def write_spatial_pairs(model: Any, names: list[str], k: int, path: Path) -> int:
    """Write the pairs file of the spatial matcher for known poses: each image with its ``k`` nearest
    images by camera centre (a pair once). Returns the number of pairs. Brute force in blocks of 1024
    rows (memory 1024 x N distances): 10,000 images take well under a second."""
    import numpy as np

    by_name = {model.images[i].name: model.images[i] for i in model.reg_image_ids()}
    use = [n for n in names if n in by_name]
    centers = np.array([by_name[n].projection_center() for n in use], np.float64)
    kk = min(int(k), len(use) - 1)
    pairs: set[tuple[int, int]] = set()
    for a in range(0, len(use), 1024):
        d = np.linalg.norm(centers[a : a + 1024, None] - centers[None], axis=-1)
        for r, row in enumerate(d):
            i = a + r
            row[i] = np.inf
            for j in np.argpartition(row, kk - 1)[:kk] if kk > 0 else []:
                pairs.add((min(i, int(j)), max(i, int(j))))
    with open(path, "w", encoding="utf-8") as f:
        for i, j in sorted(pairs):
            f.write(f"{use[i]} {use[j]}\n")
    return len(pairs)
