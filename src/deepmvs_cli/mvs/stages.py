"""The dense stages: ``sweep`` -> ``infer`` -> ``refine``, and ``depth`` (all three in one process).

Each stage is a typed function over a :class:`Workspace`. ``depth`` never stores the large
intermediates; ``sweep`` and ``infer`` store theirs (``WS/sweep``, ``WS/probs``) for inspection or for
running the stages separately.

Output ``WS/depth/<image name>.npz`` (see docs/formats.md): ``disparity`` (H x W float32 inverse depth,
model units, 0 = infinity), ``disparity_label`` (plane-only), ``confidence`` (H x W float32 in [0, 1]),
``K`` (3 x 3 at the output resolution, array-index pixel convention), ``cam_from_world`` (3 x 4), and
metadata; plus a colour-mapped ``.png`` preview beside it.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..core import console
from ..core.camera import Camera
from ..core.devices import resolve_device
from ..core.errors import DeepMVSError, InputError, PipelineError, WorkspaceError
from ..core.images import workspace_rgb
from ..core.settings import AGGREGATIONS, DepthOptions, SelectOptions
from ..core.workspace import Workspace, locked, write_npz
from ..io.colmap_model import SparseModel, read_model
from ..io.depthmap import (
    CONFIDENCE,
    CONFIDENCE_PHOTOMETRIC,
    DISAGREEMENT,
    META,
    DepthMap,
    meta_of,
    read_arrays,
    restore_preview,
    write_arrays,
    write_depth,
)
from ..sfm.select import (
    ViewEntry,
    load_views,
    max_disparity_from_baseline,
    max_disparity_from_depths,
    parse_shard,
    resolve_refs,
    shard_entries,
)
from .matchers import get_matcher
from .prior import apply_prior
from .refine.crf import aggregate_and_refine, contiguous_chunks
from .status import consistency_pending
from .sweep import PlaneSweep, build_sweep, decode_volume, encode_volume, normalize_image

SWEEP_SIZE_WARNING_BYTES = 200 * 1024 * 1024


def _image_for(ws: Workspace, name: str, camera: Camera) -> np.ndarray:
    return workspace_rgb(ws, name, camera)


#: A view without a sparse-point range takes one from at least this many triangulated SIFT matches
#: (select's minimum of sparse points), as select's rule takes it from points.
MIN_MATCHED_POINTS = SelectOptions().min_points


def _max_disparity(
    entry: ViewEntry | dict[str, Any],
    options: DepthOptions,
    ref: Camera,
    nbrs: list[Camera],
    matched: Callable[[], np.ndarray] | None = None,
) -> float:
    """The sweep's maximum disparity: ``--max-disparity``, else views.json's (the sparse-point rule),
    else (no points) the same rule on the depths of the images' own SIFT matches triangulated with
    the neighbours (``matched``: a function giving them), else the baseline rule of
    :func:`select_views.max_disparity_from_baseline`; the last two with a warning."""
    entry = ViewEntry.of(entry)
    if options.max_disparity is not None:
        if not (math.isfinite(options.max_disparity) and options.max_disparity > 0):
            raise InputError(f"--max-disparity must be a finite positive number, got {options.max_disparity}")
        return float(options.max_disparity)
    if entry.max_disparity is None and matched is not None:
        z = matched()
        sel = SelectOptions()
        enough = len(z) >= MIN_MATCHED_POINTS
        top = max_disparity_from_depths(z, sel.quantile, sel.stretch) if enough else None
        if top is not None and math.isfinite(top) and top > 0:
            console.warn(
                f"image {entry.name} (id {entry.id}) sees too few sparse points for its disparity range; "
                f"using {top:.4g} from {len(z)} of its SIFT matches with the neighbours, triangulated at "
                f"their poses (nothing nearer than {1 / top:.4g} model units); pass --max-disparity to set it"
            )
            return top
    if entry.max_disparity is None:
        fallback = max_disparity_from_baseline(ref, nbrs)
        if fallback is None:
            raise InputError(
                f"image {entry.name} (id {entry.id}) sees too few sparse points to estimate its "
                "disparity range and shares its camera centre with its neighbours; pass --max-disparity "
                "(inverse depth in model units)"
            )
        console.warn(
            f"image {entry.name} (id {entry.id}) sees too few sparse points for its disparity range; "
            f"using {fallback:.4g} from the neighbours' baseline (nothing nearer than "
            f"{1 / fallback:.4g} model units); pass --max-disparity to set it, "
            "or --two-pass-range to narrow it"
        )
        return fallback
    v = entry.max_disparity
    try:
        ok = math.isfinite(float(v)) and float(v) > 0 and not isinstance(v, bool)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(
            f"views.json: image {entry.name} has max_disparity {v!r}, not a finite positive number; "
            "rerun `deepmvs select` or pass --max-disparity"
        )
    return float(v)


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (Linux MemAvailable), None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def estimated_bytes(height: int, width: int, num_planes: int, options: DepthOptions) -> int:
    """A rough peak of one reference's dense stages: float32 (D, H, W) volumes held at once (the
    matcher's top-k and log-probabilities, the CRF's unary and marginals, the aggregation's scans)."""
    volumes = 8 + (6 if options.aggregate == "sgm" else 2 if options.aggregate == "guided" else 0)
    return 4 * volumes * num_planes * height * width


def check_memory(name: str, hw: tuple[int, int], options: DepthOptions) -> None:
    """Refuse (one clear line, before any work) a map that cannot fit in the available memory."""
    avail = available_memory()
    if avail is None or not options.memory_guard:
        return
    H, W = hw
    need = estimated_bytes(H, W, options.num_disparities, options)
    if need <= 0.9 * avail:
        return
    fit = int(H * math.sqrt(0.9 * avail / need)) // 8 * 8
    raise InputError(
        f"{name}: a {W} x {H} map with {options.num_disparities} planes needs about {need / 2**30:.1f} GiB, "
        f"more than the {avail / 2**30:.1f} GiB available; use --image-height {max(fit, 8)} "
        "(or fewer --num-disparities)"
    )


def narrowed_range(log_probs: torch.Tensor, max_disparity: float, options: DepthOptions) -> float | None:
    """The second-pass max disparity of :attr:`DepthOptions.two_pass_range`, or None to keep the range.

    From the argmax of the first pass: ``margin x`` the ``quantile`` of its non-zero disparities (zero =
    sky / infinity is no evidence of the near end), kept only when below 0.8 x the first range.
    """
    D = log_probs.shape[0]
    labels = log_probs.argmax(0).cpu().numpy()
    pos = labels[labels > 0]
    if pos.size < 0.05 * labels.size:
        return None
    top = float(np.quantile(pos, options.two_pass_quantile)) + 1.0  # the next plane up
    new = min(max_disparity, options.two_pass_margin * top * max_disparity / (D - 1))
    return new if new < 0.8 * max_disparity else None


def poses_from_mapping(ws: Workspace) -> bool:
    """Whether ``deepmvs sfm`` estimated this workspace's poses from its images (incremental mapping
    with bundle adjustment, no ``--known-poses``): they fit the images by construction, so the pose
    check is skipped. Given poses (``--known-poses``, a written posed workspace) are checked."""
    try:
        log = json.loads(ws.log_path("sfm").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(log, dict) and not (log.get("options") or {}).get("known_poses")


def _check_record(chk) -> dict[str, Any]:  # noqa: ANN001 - a posecheck.PoseCheck
    return {
        "given_px": round(chk.given_px, 3),
        "fitted_px": round(chk.fitted_px, 3),
        "inliers": chk.inliers,
        "rotation_change_deg": round(chk.rotation_change, 3),
        "direction_change_deg": round(chk.direction_change, 2),
    }


def _checked_cameras(
    ref,  # noqa: ANN001 - a sparse.View
    ref_rgb: np.ndarray,
    nviews: list,
    nbr_rgbs: list,
    corrected: dict[str, Any],
    cache_dir: Path | None = None,
) -> list[Camera]:
    """The neighbours' cameras for the sweep: the given ones, or where :mod:`posecheck` finds a
    given relative pose that misses the images, the corrected one (logged, and recorded in
    ``corrected``: neighbour name -> its check and the ``cam_from_world`` swept with, which the map's
    meta keeps so the consistency pass compares the views the way they were swept). A given pose that
    misses while no bounded correction fits is kept, warned about and recorded with ``"corrected":
    false`` (no pose)."""
    from .posecheck import GIVEN_MISS_PX, MIN_INLIERS, check_pair, has_baseline

    cams = []
    for v, rgb in zip(nviews, nbr_rgbs, strict=True):
        chk = check_pair(ref_rgb, ref.camera, rgb, v.camera, cache_dir)
        if chk is not None and chk.corrected is not None:
            console.warn(
                f"depth: {ref.name}: the given pose of neighbour {v.name} misses the images by "
                f"{chk.given_px:.2f} px (median Sampson distance, {chk.inliers} SIFT inliers); sweeping with "
                f"the re-estimated relative pose ({chk.fitted_px:.2f} px; rotation {chk.rotation_change:.2f} "
                f"deg, direction {chk.direction_change:.1f} deg changed, given scale; "
                "--no-pose-check keeps it)"
            )
            cams.append(chk.corrected)
            corrected[v.name] = {"corrected": True, "cam_from_world": chk.corrected.cam_from_world.tolist()}
            corrected[v.name].update(_check_record(chk))
        elif chk is not None and chk.given_px > GIVEN_MISS_PX:
            console.warn(
                f"depth: {ref.name}: the given pose of neighbour {v.name} misses the images by "
                f"{chk.given_px:.2f} px (median Sampson distance, {chk.inliers} SIFT inliers) and no small "
                f"correction fits them (the best moves rotation {chk.rotation_change:.2f} deg, direction "
                f"{chk.direction_change:.1f} deg, to {chk.fitted_px:.2f} px); sweeping with the given pose: "
                "the map may be off as a whole (or the matches are wrong: repeated texture)"
            )
            corrected[v.name] = {"corrected": False, **_check_record(chk)}
            cams.append(v.camera)
        else:
            if chk is None and has_baseline(ref.camera, v.camera):  # apart, yet not checkable
                console.warn(
                    f"depth: {ref.name}: the given pose of neighbour {v.name} could not be checked against "
                    f"the images (fewer than {MIN_INLIERS} SIFT matches fit one relative pose); an error "
                    "in it would go unnoticed"
                )
            cams.append(v.camera)
    return cams


def prepare_sweep(
    ws: Workspace,
    model: SparseModel,
    entry: dict[str, Any],
    options: DepthOptions,
    pose_check: dict[str, Any] | None = None,
) -> PlaneSweep:
    """Load the reference and its first ``num_neighbors`` neighbours and set up the plane sweep
    (``options.pose_check``: neighbours whose given pose misses the images are swept with a
    corrected one, recorded into ``pose_check`` by name)."""
    entry = ViewEntry.of(entry)
    nbrs = entry.neighbors[: options.num_neighbors]
    if not nbrs:
        raise InputError(
            f"image {entry.name} (id {entry.id}) has no neighbours in views.json; "
            "it shares no view with another image"
        )
    ref = model.view(entry.id)
    nviews = [model.view(n.id) for n in nbrs]
    ref_rgb = _image_for(ws, ref.name, ref.camera)
    nbr_rgbs = [_image_for(ws, v.name, v.camera) for v in nviews]
    cams = [v.camera for v in nviews]
    if options.pose_check and not poses_from_mapping(ws):
        fixed = {} if pose_check is None else pose_check
        cams = _checked_cameras(ref, ref_rgb, nviews, nbr_rgbs, fixed, ws.pose_check_features_dir)

    def matched() -> np.ndarray:
        from .posecheck import matched_depths

        cache = ws.pose_check_features_dir
        pairs = zip(nbr_rgbs, cams, strict=True)
        z = [matched_depths(ref_rgb, ref.camera, rgb, cam, cache) for rgb, cam in pairs]
        return np.concatenate(z) if z else np.zeros(0)

    return build_sweep(
        ref_rgb,
        ref.camera,
        nbr_rgbs,
        cams,
        _max_disparity(entry, options, ref.camera, cams, matched),
        options.num_disparities,
        options.image_height,
        resolve_device(options.device),
    )


CONSISTENCY_SCALE = 0.05  # relative depth disagreement at which the confidence falls to 1/e
CONSISTENCY_CHUNK = 25  # views per Ray task of the consistency pass (each task reads a map once)


def consistency_plan(ws: Workspace, names: list[str], num_neighbors: int) -> list[tuple[str, list[str]]]:
    """The maps whose confidence :func:`update_consistency` rewrites for ``names``: each (view, its
    first ``num_neighbors`` neighbours that have maps), for the views of ``names`` and the views that
    have one of them as a neighbour; maps without any neighbour map are left out. Sorted by name."""
    views = load_views(ws)
    nbrs = {e.name: e.neighbor_names(num_neighbors) for e in views}
    touched = set(names) | {n for n, nb in nbrs.items() if set(nb) & set(names)}
    plan = []
    for name in sorted(touched):
        others = [n for n in nbrs.get(name, []) if ws.depth_path(n).exists()]
        if ws.depth_path(name).exists() and others:
            plan.append((name, others))
    return plan


def apply_consistency(ws: Workspace, plan: list[tuple[str, list[str]]]) -> list[str]:
    """Fold the consistency into the maps of ``plan`` (:func:`consistency_plan`), each map read once
    however many of the views have it as a neighbour. Each view's update depends only on the
    disparities (which it never changes), so parts of a plan may run in parallel (the Ray path).
    Returns the names updated."""
    from ..fusion.fuse import at_swept_pose, depth_disagreement
    from .posecheck import swept_poses

    maps: dict[str, DepthMap] = {}

    def load(n: str) -> DepthMap:
        if n not in maps:
            maps[n] = DepthMap.load(ws.depth_path(n))
        return maps[n]

    done = []
    for name, others in plan:
        path = ws.depth_path(name)
        arrays = read_arrays(path)
        fixed = swept_poses(meta_of(arrays).get("pose_check", {}))
        # a neighbour swept with a corrected pose is compared at that pose (its map's camera is the given one)
        rel = depth_disagreement(load(name), [at_swept_pose(load(n), fixed) for n in others])
        photo = arrays.get(CONFIDENCE_PHOTOMETRIC, arrays[CONFIDENCE]).astype(np.float32)
        arrays[CONFIDENCE_PHOTOMETRIC] = photo
        arrays[CONFIDENCE] = (photo * np.exp(-rel / CONSISTENCY_SCALE)).astype(np.float32)
        arrays[DISAGREEMENT] = rel.astype(np.float32)
        meta = meta_of(arrays)
        meta["consistency_with"] = others
        arrays[META] = np.str_(json.dumps(meta))
        write_arrays(path, arrays)
        done.append(name)
    return done


def update_consistency(
    ws: Workspace, names: list[str], num_neighbors: int, options: DepthOptions | None = None
) -> list[str]:
    """Fold multi-view consistency into the confidence of the maps of ``names`` and of the maps that
    have one of them as a neighbour: confidence = photometric confidence x exp(-disagreement / 0.05),
    the disagreement being :func:`fuse.depth_disagreement` against the view's first
    ``num_neighbors`` neighbours that have maps. The photometric confidence is kept as
    ``confidence_photometric`` (so this is idempotent) and the disagreement as ``disagreement``.
    Maps without any neighbour map keep their confidence. Returns the names updated. With
    ``options.ray`` the views are split into contiguous chunks run as Ray tasks (the same result).

    On the DeMoN dev samples this halves the gap to an honest confidence: the most confident half of
    the pixels has 0.66x the abs_rel of all pixels, against 0.86x for the CRF marginal alone.
    """
    plan = consistency_plan(ws, names, num_neighbors)
    if options is None or not options.ray or len(plan) < 2:
        return apply_consistency(ws, plan)
    from .distributed import map_on_ray

    n = min(len(plan), max(2, math.ceil(len(plan) / CONSISTENCY_CHUNK)))
    chunks = [plan[r.start : r.stop] for r in contiguous_chunks(len(plan), n)]
    fn = functools.partial(apply_consistency, ws)
    done: list[str] = []
    for part in map_on_ray(fn, chunks, options.ray, options.ray_cpus, 0.0, "consistency"):
        done += part
    return sorted(done)


@dataclass
class StageReport:
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)

    def add_time(self, key: str, seconds: float) -> None:
        self.timings[key] = self.timings.get(key, 0.0) + seconds


def run_view(work, model: SparseModel, entry: Any, rep: StageReport) -> None:  # noqa: ANN001
    """``work(model, entry, rep)`` for one view, allocation failures turned into one PipelineError line
    (the local loop and the Ray tasks both run views through this)."""
    try:
        work(model, entry, rep)
    except (MemoryError, RuntimeError) as exc:  # torch / numpy allocation failures
        if not isinstance(exc, MemoryError) and "memory" not in str(exc).lower():
            raise
        first = (str(exc).splitlines() or ["MemoryError"])[0][:120]
        raise PipelineError(
            f"{entry.name}: out of memory ({first}); "
            "use a smaller --image-height or fewer --num-disparities / --neighbors"
        ) from exc


def _local_view(work, model: SparseModel, entry: Any, single: bool = False):  # noqa: ANN001, ANN201
    """One view in this process: (name, timings, error or None, is an input error). A single view
    re-raises (its traceback chain intact)."""
    rep = StageReport()
    try:
        run_view(work, model, entry, rep)
    except DeepMVSError as exc:
        if single:
            raise
        return entry.name, rep.timings, str(exc), isinstance(exc, InputError)
    return entry.name, rep.timings, None, False


def _run_per_ref(
    ws: Workspace,
    step: str,
    refs: list[str],
    all_views: bool,
    options: DepthOptions,
    out_path,  # noqa: ANN001
    work,  # noqa: ANN001
    on_skip=None,  # noqa: ANN001
    before_log=None,  # noqa: ANN001 - called with the report once every view ran (its timings are logged)
) -> StageReport:
    """Shared loop: resolve refs, skip finished outputs (calling ``on_skip(name)`` for each), run
    ``work`` per reference, log the step."""
    if options.aggregate not in AGGREGATIONS:
        choices = ", ".join(AGGREGATIONS)
        raise InputError(f"unknown aggregation {options.aggregate!r}; choose one of: {choices}")
    views = load_views(ws)
    entries = resolve_refs(views, refs, all_views)
    shard = parse_shard(options.shard) if options.shard else None
    if shard is not None:
        entries = shard_entries(entries, shard)
        console.info(f"{step}: shard {shard[0]}/{shard[1]}: {len(entries)} view(s)")
    model = read_model(ws.sparse_dir)
    rep = StageReport()
    errors: list[tuple[str, bool]] = []  # (message, is an input error) of each failed view
    todo = []
    with console.progress() as prog:
        task = prog.add_task(step, total=len(entries))
        for entry in entries:
            if out_path(entry.name).exists() and not options.overwrite:
                rep.skipped.append(entry.name)
                if on_skip is not None:
                    on_skip(entry.name)
                prog.advance(task)
            else:
                todo.append(entry)
        if options.ray:
            from .distributed import run_views_on_ray

            view = functools.partial(_local_view, work, model, single=False)
            results = run_views_on_ray(view, todo, options.ray, options.ray_cpus, options.ray_gpus)
        else:
            results = (_local_view(work, model, e, len(entries) == 1) for e in todo)
        for name, timings, error, input_error in results:
            for k, v in timings.items():
                rep.add_time(k, v)
            if error is None:
                rep.done.append(name)
            else:
                if len(entries) == 1:  # a Ray task's failure (a local one re-raised in _local_view)
                    raise (InputError if input_error else PipelineError)(error)
                console.warn(error)
                rep.failed.append(name)
                errors.append((error, input_error))
            prog.advance(task)
    if before_log is not None:
        before_log(rep)
    if rep.skipped:
        console.info(f"{step}: skipped {len(rep.skipped)} finished view(s) (use --overwrite to redo)")
    ws.write_log(
        step if shard is None else f"{step}.shard-{shard[0]}-of-{shard[1]}",
        asdict(options),
        rep.timings,
        refs=[e.name for e in entries],
        done=rep.done,
        skipped=rep.skipped,
        failed=rep.failed,
    )
    if errors:
        kind = InputError if all(inp for _, inp in errors) else PipelineError
        raise kind(f"{step} failed for {len(errors)} of {len(entries)} view(s); first: {errors[0][0]}")
    return rep


def _meta(entry: ViewEntry, sweep: PlaneSweep, options: DepthOptions, method: str) -> dict[str, Any]:
    return {
        "image_id": entry.id,
        "image_name": entry.name,
        "method": method,
        "max_disparity": sweep.max_disparity,
        "num_disparities": sweep.num_planes,
        "neighbors": entry.neighbor_names(options.num_neighbors),
        "crf": options.use_crf,
        "subplane": options.subplane,
        "aggregate": options.aggregate,
    }


@locked("depth")
def run_depth(
    ws: Workspace, refs: list[str], all_views: bool = False, options: DepthOptions = DepthOptions()
) -> StageReport:
    """Sweep, infer and refine each reference in one process (no stored intermediates)."""
    matcher = get_matcher(options.method, **options.matcher_kwargs())

    def work(model: SparseModel, entry: dict[str, Any], rep: StageReport) -> None:
        t0 = time.perf_counter()
        checked: dict[str, Any] = {}
        sweep = prepare_sweep(ws, model, entry, options, checked)
        check_memory(entry.name, sweep.hw, options)
        t1 = time.perf_counter()
        lp = _infer(matcher, sweep)
        meta_extra: dict[str, Any] = {"pose_check": checked} if checked else {}
        if options.two_pass_range:
            narrow = narrowed_range(lp, sweep.max_disparity, options)
            meta_extra["first_max_disparity"] = sweep.max_disparity
            if narrow is not None:
                del lp
                sweep = sweep.with_max_disparity(narrow)
                lp = _infer(matcher, sweep)
        lp = apply_prior(lp, model, entry, sweep, options, meta_extra)  # --prior: the sparse points' planes
        t2 = time.perf_counter()
        res, steps = aggregate_and_refine(lp, sweep.ref_rgb, sweep.max_disparity, options)
        t4 = time.perf_counter()
        meta = {**_meta(entry, sweep, options, matcher.name), **meta_extra}
        write_depth(ws, entry, sweep.ref_camera, res, meta)
        rep.add_time("sweep_setup", t1 - t0)
        rep.add_time("infer", t2 - t1)
        for k, v in steps.items():
            rep.add_time(k, v)
        rep.add_time("write", time.perf_counter() - t4)

    def consistency(rep: StageReport) -> None:
        # a shard's neighbours may still be computing elsewhere: the job array's final `depth --all`
        # (everything skipped) folds the consistency into every map still missing some of it
        pending = [] if options.shard else consistency_pending(ws, rep.skipped)
        if options.consistency and not options.shard and (rep.done or pending):
            t0 = time.perf_counter()
            updated = update_consistency(ws, rep.done + pending, options.num_neighbors, options)
            rep.add_time("consistency", time.perf_counter() - t0)
            if updated:
                console.info(
                    f"depth: multi-view consistency folded into the confidence of {len(updated)} map(s)"
                )

    return _run_per_ref(
        ws,
        "depth",
        refs,
        all_views,
        options,
        ws.depth_path,
        work,
        lambda n: restore_preview(ws, n),
        consistency,
    )


@locked("sweep")
def run_sweep(
    ws: Workspace, refs: list[str], all_views: bool = False, options: DepthOptions = DepthOptions()
) -> StageReport:
    """Compute and store the plane-sweep volumes (uint8, compressed) in ``WS/sweep``."""

    def work(model: SparseModel, entry: ViewEntry, rep: StageReport) -> None:
        t0 = time.perf_counter()
        checked: dict[str, Any] = {}
        sweep = prepare_sweep(ws, model, entry, options, checked)
        vols = np.stack([encode_volume(*sweep.warp(n)) for n in range(sweep.num_neighbors)])
        if vols.nbytes > SWEEP_SIZE_WARNING_BYTES:
            console.warn(
                f"sweep volume of {entry.name} is {vols.nbytes / 2**20:.0f} MiB before compression; "
                "`deepmvs depth` runs all stages without storing it"
            )
        write_npz(
            ws.sweep_path(entry.name),
            volumes=vols,
            reference=sweep.ref_rgb,
            disparities=sweep.disparities,
            K=sweep.ref_camera.K,
            cam_from_world=sweep.ref_camera.cam_from_world,
            neighbors=np.array(entry.neighbor_names(options.num_neighbors)),
            pose_check=np.str_(json.dumps(checked)),
        )
        rep.add_time("sweep", time.perf_counter() - t0)

    return _run_per_ref(ws, "sweep", refs, all_views, options, ws.sweep_path, work)


def load_stored_sweep(
    ws: Workspace, name: str, device: torch.device, pose_check: dict[str, Any] | None = None
) -> PlaneSweep:
    """The volumes ``deepmvs sweep`` stored; their pose check (neighbours swept with a corrected
    pose, see :func:`prepare_sweep`) goes into ``pose_check``."""
    with np.load(ws.sweep_path(name)) as z:
        vols, ref_rgb = z["volumes"], z["reference"]
        disp, K, pose = z["disparities"], z["K"], z["cam_from_world"]
        if pose_check is not None and "pose_check" in z.files:
            pose_check.update(json.loads(str(z["pose_check"])))
    h, w = ref_rgb.shape[:2]
    stored = [tuple(t.to(device) for t in decode_volume(v)) for v in vols]
    return PlaneSweep(
        ref_image=normalize_image(ref_rgb).to(device),
        ref_rgb=ref_rgb,
        ref_camera=Camera(K, pose, w, h),
        nbr_images=[],
        nbr_cameras=[],
        disparities=disp,
        homographies=[],
        stored=stored,  # type: ignore[arg-type]
    )


@locked("infer")
def run_infer(
    ws: Workspace, refs: list[str], all_views: bool = False, options: DepthOptions = DepthOptions()
) -> StageReport:
    """Run the matcher on each reference and store log-probabilities (float16) in ``WS/probs``.

    Uses the stored sweep volume when ``deepmvs sweep`` wrote one, else sweeps on the fly.
    """
    matcher = get_matcher(options.method, **options.matcher_kwargs())
    device = resolve_device(options.device)

    def work(model: SparseModel, entry: ViewEntry, rep: StageReport) -> None:
        t0 = time.perf_counter()
        checked: dict[str, Any] = {}
        if ws.sweep_path(entry.name).exists():
            sweep = load_stored_sweep(ws, entry.name, device, checked)
        else:
            sweep = prepare_sweep(ws, model, entry, options, checked)
        lp = matcher(sweep)
        meta = _meta(entry, sweep, options, matcher.name)
        if checked:
            meta["pose_check"] = checked
        write_npz(
            ws.probs_path(entry.name),
            log_probs=lp.cpu().numpy().astype(np.float16),
            reference=sweep.ref_rgb,
            disparities=sweep.disparities,
            K=sweep.ref_camera.K,
            cam_from_world=sweep.ref_camera.cam_from_world,
            meta=np.str_(json.dumps(meta)),
        )
        rep.add_time("infer", time.perf_counter() - t0)

    return _run_per_ref(ws, "infer", refs, all_views, options, ws.probs_path, work)


@locked("refine")
def run_refine(
    ws: Workspace, refs: list[str], all_views: bool = False, options: DepthOptions = DepthOptions()
) -> StageReport:
    """DenseCRF (or argmax with ``use_crf=False``) on stored log-probabilities -> ``WS/depth``."""

    def work(model: SparseModel, entry: ViewEntry, rep: StageReport) -> None:
        path = ws.probs_path(entry.name)
        if not path.exists():
            raise WorkspaceError(
                f"{path} is missing: run `deepmvs infer --ref {entry.id} -w {ws.root}` first"
            )
        t0 = time.perf_counter()
        with np.load(path) as z:
            lp = torch.from_numpy(z["log_probs"].astype(np.float32))
            rgb, disp, K, pose = z["reference"], z["disparities"], z["K"], z["cam_from_world"]
            meta = json.loads(str(z["meta"]))
        res, _ = aggregate_and_refine(lp, rgb, float(disp[-1]), options)
        meta.update(crf=options.use_crf, subplane=options.subplane, aggregate=options.aggregate)
        write_depth(ws, entry, Camera(K, pose, rgb.shape[1], rgb.shape[0]), res, meta)
        rep.add_time("refine", time.perf_counter() - t0)

    return _run_per_ref(
        ws, "refine", refs, all_views, options, ws.depth_path, work, lambda n: restore_preview(ws, n)
    )


def _infer(matcher, sweep: PlaneSweep) -> torch.Tensor:  # noqa: ANN001 - a Matcher
    """The matcher's log-probabilities for ``run_depth``: on the matcher's own coarse grid where it
    has one (the classical matcher; the aggregation brings them to full resolution), else (D, H, W)."""
    grid = getattr(matcher, "grid_log_probs", None)
    return grid(sweep) if grid is not None else matcher(sweep)
