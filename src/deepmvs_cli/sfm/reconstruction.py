"""Structure from motion: photos -> undistorted PINHOLE model through pycolmap 4.x.

Steps: validate the photos, extract SIFT features (CPU), match them (exhaustive or sequential), run
incremental mapping (or, with known poses, triangulate points with the poses held fixed), undistort
to PINHOLE (COLMAP's cameras, OpenCV's warp: :mod:`.undistort`), then move the results into the
workspace (:class:`~deepmvs_cli.core.workspace.Workspace`): ``database.db``, ``images/``
(undistorted, same names as in the model) and ``sparse/`` (binary).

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
import dataclasses
import functools
import math
import os
import shutil
import statistics
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..core import console as con
from ..core.console import name_list, plural
from ..core.errors import InputError, PipelineError
from ..core.images import capture_time
from ..core.settings import AUTO_OCTAVE0_MIN_PIXELS, FIRST_OCTAVES, PAIR_STRATEGIES, SfmOptions
from ..core.workspace import Workspace, locked, refuse_links
from . import pairing as pair_rules
from .colmap_log import (
    LogProgress,
    block_progress,
    colmap_call,
    colmap_output_to,
    done_progress,
    indexed_progress,
)
from .known_poses import database_image_names, load_known_poses, write_database_layout
from .photos import check_images, list_images
from .undistort import undistort_model

#: Minimum triangulation angle (degrees) with known poses: small-baseline pairs (video frames, DeMoN-style
#: pairs at 0.5-1 degree) still get points; the range rule's 99th percentile tolerates the noisier ones.
KNOWN_POSES_MIN_ANGLE = 0.25
RAW_MODEL_DIRNAME = "raw_sparse"  # under ws.scratch_dir: the distorted model before undistortion


#: Global bundle adjustment each time the model grows by this factor (COLMAP: 1.1; 50 images: 6 global
#: adjustments instead of 34). 1.5 first: on the same matches of 50 frames of a real sequence (both
#: cores, idle) 14.3 / 16.7 s against COLMAP's 18.6 / 22.4 s, the same registration and reprojection
#: error. 2.0 since issue 25's last stop: the 50-photo stand-in 11.4 s against 14.1 / 15.3 s at 1.5
#: (reprojection 1.169 against 1.168 / 1.171 px), and every photo set here registers the same with the
#: same or a lower error (sceaux 0.697 against 0.704 px): docs/benchmarks.md "Mapping options".
BA_GLOBAL_RATIO = 2.0


def mapping_options(num_threads: int = -1) -> Any:
    """pycolmap.IncrementalPipelineOptions of ``deepmvs sfm``: COLMAP's, with the global bundle
    adjustment run every :data:`BA_GLOBAL_RATIO` growth of the model (images and points)."""
    import pycolmap

    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = int(num_threads)
    mapping.ba_global_frames_ratio = BA_GLOBAL_RATIO
    mapping.ba_global_points_ratio = BA_GLOBAL_RATIO
    # the points' colours come from the undistortion, which decodes every photo anyway
    # (sfm.undistort.undistort_model; COLMAP's own undistorter path extracts them first)
    mapping.extract_colors = False
    return mapping


@dataclass
class SfmResult:
    num_input_images: int
    num_registered: int
    num_points3D: int
    skipped_images: list[str] = field(default_factory=list)
    mean_reproj_error: float = float("nan")
    timings: dict[str, float] = field(default_factory=dict)
    pairing: str = ""  # the pair strategy used (``--matcher auto`` resolved; "+exhaustive": the fallback)
    first_octave: int | None = None  # SIFT's first octave used (``--first-octave auto`` resolved)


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
    if options.matcher not in PAIR_STRATEGIES:
        raise InputError(f"unknown matcher {options.matcher!r}: use one of {', '.join(PAIR_STRATEGIES)}")
    models = camera_model_names()
    model = str(options.camera_model).strip().upper()
    if model not in models:
        raise InputError(f"unknown camera model {options.camera_model!r}: use one of {', '.join(models)}")
    if int(options.max_image_size) < 1:
        raise InputError(f"max image size must be a positive number of pixels (got {options.max_image_size})")
    if int(options.max_num_features) < 1:
        raise InputError(f"--max-num-features must be a positive count (got {options.max_num_features})")
    if str(options.first_octave) not in FIRST_OCTAVES:
        raise InputError(f"--first-octave must be auto, -1, 0 or 1 (got {options.first_octave})")
    if int(options.num_threads) == 0 or int(options.num_threads) < -1:
        raise InputError(
            f"num_threads must be -1 (all cores) or a positive count (got {options.num_threads})"
        )
    return dataclasses.replace(options, camera_model=model, first_octave=str(options.first_octave))


def resolve_first_octave(
    option: str, sizes: Sequence[tuple[int, int]], max_image_size: int
) -> tuple[int, str]:
    """SIFT's first octave for photos of these (width, height) sizes: (octave, why). ``option`` "-1",
    "0" or "1" is used as given; "auto" gives 0 when the median photo, scaled down to
    ``max_image_size`` as extraction scales it, has at least ``AUTO_OCTAVE0_MIN_PIXELS`` pixels,
    else -1 (COLMAP's default: the image doubled first, which small photos need to register)."""
    if option != "auto":
        return int(option), "--first-octave"
    if not sizes:
        return -1, "no images"
    pixels = []
    for w, h in sizes:
        s = min(1.0, float(max_image_size) / float(max(w, h)))
        pixels.append(round(w * s) * round(h * s))
    median = float(statistics.median(pixels))
    size = f"photos of {median / 1e6:.1f} MP at extraction size"
    limit = f"{AUTO_OCTAVE0_MIN_PIXELS / 1e6:.0f} MP"
    if median >= AUTO_OCTAVE0_MIN_PIXELS:
        return 0, f"{size}, at least {limit}"
    return -1, f"{size}, below {limit}"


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
                f"sfm: {ws.sparse_dir} already holds a model ({plural(n_reg, 'image')}, {n_pts} points); "
                "skipping (overwrite to recompute)"
            )
            return SfmResult(len(names), n_reg, n_pts, [], err, {"total": time.perf_counter() - t_start})
        # a truncated or empty model (a full disk, a killed copy) is not a finished step: redo it
        con.warn(
            f"sfm: {ws.sparse_dir} holds no usable model ({plural(n_reg, 'registered image')}); "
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
                f"{images_dir} holds {plural(len(names), 'image')}; SfM needs at least 2 overlapping photos"
            )
        what = f"only {len(sizes)} of {plural(len(names), 'image')}" if sizes else "none of the images"
        raise InputError(
            f"{what} in {images_dir} can be read; unreadable or corrupt: {name_list(skipped)} "
            "(replace them with valid jpg/png/tif files; SfM needs at least 2 overlapping photos)"
        )
    for name in skipped:
        con.warn(f"skipping unreadable or corrupt image {images_dir / name}")

    known = None
    if options.known_poses is not None:
        from ..io.pose_import import known_poses_to_model

        model_dir = known_poses_to_model(Path(options.known_poses), ws.imported_poses_dir, images_dir)
        known = load_known_poses(model_dir, names, sizes, images_dir)
        use = sorted(known.images[i].name for i in known.reg_image_ids())
        if len(use) < len(sizes):
            con.info(
                f"sfm: known poses cover {plural(len(use), 'image')}; "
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
    octave, why = resolve_first_octave(
        options.first_octave, [sizes[n] for n in use if n in sizes], options.max_image_size
    )
    if options.first_octave == "auto":
        con.info(f"sfm: SIFT's first octave {octave} ({why})")
    options = dataclasses.replace(options, first_octave=str(octave))

    # -- work in scratch -----------------------------------------------------------------------------
    log_path = ws.colmap_log_path("sfm")
    for p in (ws.scratch_dir, log_path):
        refuse_links(p)  # COLMAP writes into these itself (not through atomic_path)
    created = [p for p in (ws.root, ws.scratch_dir) if not p.exists()]
    ws.scratch_dir.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="sfm-", dir=ws.scratch_dir))
    try:
        extracted, pairing = _run_colmap(images_dir, use, known, options, work, log_path, timings)
        skipped += [n for n in use if n not in extracted]

        # -- install -------------------------------------------------------------------------------
        t0 = time.perf_counter()
        und = work / "undistorted"
        staged_sparse = work / "sparse"
        with colmap_call("reading the undistorted model", log_path):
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
        pairing=pairing,
        first_octave=octave,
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
) -> tuple[set[str], str]:
    """Extraction, matching, mapping/triangulation and undistortion inside ``work``.

    Writes ``work/database.db``, ``work/raw`` (the distorted model) and ``work/undistorted/{images,sparse}``;
    returns the names of the images whose features were extracted and the pair strategy used.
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
    extraction.sift.max_num_features = int(options.max_num_features)
    extraction.sift.first_octave = int(options.first_octave)
    extraction.num_threads = nthreads
    matching = pycolmap.FeatureMatchingOptions()
    matching.use_gpu = False
    matching.num_threads = nthreads
    mapping = mapping_options(nthreads)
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

    with colmap_output_to(log_path), con.progress() as bar, LogProgress(log_path, bar) as logp:
        # -- features ------------------------------------------------------------------------------
        t0 = time.perf_counter()
        task = bar.add_task("extracting features", total=n)
        logp.watch(task, r"Processed file \[(\d+)/(\d+)\]", done_progress)
        with colmap_call("feature extraction", log_path):
            if known is not None:
                write_database_layout(known, db_path)
            pycolmap.extract_features(
                db_path,
                images_dir,
                image_names=use,
                camera_mode=camera_mode,
                reader_options=reader,
                extraction_options=extraction,
                device=pycolmap.Device.cpu,
            )
            extracted = database_image_names(db_path)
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
        strategy = options.matcher
        times: dict[str, str | None] = {}
        if strategy == "auto":
            times = (
                {x: capture_time(images_dir / x) for x in extracted}
                if len(extracted) > pair_rules.AUTO_EXHAUSTIVE_MAX and known is None
                else {}
            )
            strategy, why = pair_rules.auto_pairing(sorted(extracted), known is not None, times)
            con.info(f"sfm: matching {strategy}: {why}")
        order = (
            sorted(extracted, key=lambda x: (times.get(x) or "", x)) if strategy == "sequential-time" else ()
        )
        match = functools.partial(
            _match,
            order=order,
            db_path=db_path,
            images_dir=images_dir,
            work=work,
            known=known,
            extracted=extracted,
            options=options,
            matching=matching,
            log_path=log_path,
            bar=bar,
            logp=logp,
        )
        match(strategy)
        timings["match"] = time.perf_counter() - t0
        pairing = strategy

        # -- poses and points ----------------------------------------------------------------------
        t0 = time.perf_counter()
        if known is not None:
            task = bar.add_task("triangulating (known poses)", total=known.num_reg_images())
            logp.watch(task, r"Triangulating image #\d+", lambda m: (logp.count(), None))
            with colmap_call("triangulation with known poses", log_path):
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
            out_dir = work / "mapping"

            def incremental() -> tuple[Any, int, int]:
                task = bar.add_task("mapping", total=len(extracted))
                registered = [0]

                def initial_pair() -> None:
                    registered[0] += 2
                    bar.update(task, completed=min(registered[0], len(extracted)))

                def next_image() -> None:
                    registered[0] += 1
                    bar.update(task, completed=min(registered[0], len(extracted)))

                if out_dir.exists():
                    shutil.rmtree(out_dir)
                with colmap_call("incremental mapping", log_path):
                    models = pycolmap.incremental_mapping(
                        db_path,
                        images_dir,
                        out_dir,
                        options=mapping,
                        initial_image_pair_callback=initial_pair,
                        next_image_callback=next_image,
                    )
                rec = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
                n_reg = 0 if rec is None else rec.num_reg_images()
                bar.update(task, completed=n_reg)
                return rec, n_reg, len(models)

            rec, n_reg, n_models = incremental()
            timings["map"] = time.perf_counter() - t0
            if options.matcher == "auto" and strategy != "exhaustive" and n_reg < len(extracted):
                # the cheap pairs missed some views (photos out of order, a second pass): match the
                # remaining pairs (COLMAP skips the pairs already in the database) and map again
                con.info(
                    f"sfm: {strategy} pairs registered {n_reg} of {len(extracted)} images; "
                    "matching every pair and mapping again"
                )
                t0 = time.perf_counter()
                match("exhaustive")
                timings["match_fallback"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                rec, n_reg, n_models = incremental()
                timings["map_fallback"] = time.perf_counter() - t0
                pairing = f"{strategy}+exhaustive"
            if n_reg < 2:
                raise PipelineError(
                    f"SfM registered {n_reg} of {len(extracted)} images from {images_dir}: the photos need "
                    "more overlap (take more photos, each sharing most of its view with the next), use the "
                    "sequential matcher for video frames, try the single-camera option if one camera took "
                    f"them all, or a larger max image size (COLMAP log: {log_path})"
                )
            if n_models > 1:
                con.warn(
                    f"SfM split the photos into {n_models} models; keeping the largest "
                    f"({n_reg} of {len(extracted)} images)"
                )
        with colmap_call("writing the sparse model", log_path):
            rec.write_binary(str(raw))

        # -- undistortion --------------------------------------------------------------------------
        t0 = time.perf_counter()
        task = bar.add_task("undistorting", total=rec.num_reg_images())
        logp.watch(task, r"Undistorting image \[(\d+)/(\d+)\]", indexed_progress)
        with colmap_call("image undistortion", log_path):
            fast = undistort_model(
                raw,
                images_dir,
                work / "undistorted",
                int(options.max_image_size),
                nthreads,
                progress=lambda k: bar.update(task, completed=k),
            )
            if not fast:  # a camera model OpenCV does not express (fisheye, FOV, thin prism): COLMAP's own
                rec.extract_colors_for_all_images(str(images_dir))  # (the mapper extracted none)
                rec.write_binary(str(raw))
                undistort = pycolmap.UndistortCameraOptions()
                undistort.max_image_size = int(options.max_image_size)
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
    return extracted, pairing


def _match(
    strategy: str,
    db_path: Path,
    images_dir: Path,
    work: Path,
    known: Any,
    extracted: set[str],
    options: SfmOptions,
    matching: Any,
    log_path: Path,
    bar: Any,
    logp: LogProgress,
    order: Sequence[str] = (),
) -> None:
    """Match the image pairs of one strategy into the database (pycolmap's CPU matchers).
    ``order``: the images in capture-time order (``sequential-time``)."""
    import pycolmap

    task = bar.add_task(f"matching ({strategy})", total=None)
    with colmap_call("feature matching", log_path):
        if strategy == "sequential-time":
            pairs = work / "time_pairs.txt"
            got = pair_rules.sequential_pairs(order, options.overlap)
            pairs.write_text("".join(f"{a} {b}\n" for a, b in got), encoding="utf-8")
            con.info(f"sfm: sequential matching by capture time, {len(got)} pairs")
            imported = pycolmap.ImportedPairingOptions()
            imported.match_list_path = str(pairs)
            pycolmap.match_image_pairs(
                db_path, matching_options=matching, pairing_options=imported, device=pycolmap.Device.cpu
            )
        elif strategy == "sequential":
            seq = pycolmap.SequentialPairingOptions()
            seq.overlap = int(options.overlap)
            logp.watch(task, r"Processing image \[(\d+)/(\d+)\]", indexed_progress)
            pycolmap.match_sequential(
                db_path, matching_options=matching, pairing_options=seq, device=pycolmap.Device.cpu
            )
        elif strategy == "spatial" and known is not None:
            pairs = work / "spatial_pairs.txt"
            n_pairs = pair_rules.write_spatial_pairs(known, sorted(extracted), options.overlap, pairs)
            con.info(f"sfm: spatial matching, {n_pairs} pairs ({options.overlap} nearest per image)")
            imported = pycolmap.ImportedPairingOptions()
            imported.match_list_path = str(pairs)
            pycolmap.match_image_pairs(
                db_path, matching_options=matching, pairing_options=imported, device=pycolmap.Device.cpu
            )
        elif strategy == "spatial":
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
            logp.watch(task, r"Processing block \[(\d+)/(\d+), (\d+)/(\d+)\]", block_progress)
            pycolmap.match_exhaustive(
                db_path, matching_options=matching, pairing_options=pairing, device=pycolmap.Device.cpu
            )
    logp.unwatch()
    bar.update(task, total=1, completed=1)
