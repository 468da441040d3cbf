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
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch

from ..core import console
from ..core.camera import Camera
from ..core.devices import resolve_device, reused_large_allocations
from ..core.errors import DeepMVSError, InputError, PipelineError, WorkspaceError
from ..core.images import workspace_rgb
from ..core.settings import AGGREGATIONS, DepthOptions
from ..core.workspace import Workspace, locked, refuse_links, write_npz
from ..io.colmap_model import SparseModel, read_model
from ..io.depthmap import map_problem, restore_preview, write_depth
from ..io.views import ViewEntry, check_views, load_views, parse_shard, resolve_refs, shard_entries
from .consistency import update_consistency
from .matchers import get_matcher
from .memory import available_memory, check_memory, estimated_bytes
from .posecheck import checked_cameras, poses_from_mapping
from .ranges import narrowed_range, view_max_disparity
from .refine.crf import aggregate_and_refine
from .status import consistency_pending
from .sweep import PlaneSweep, build_sweep, decode_volume, encode_volume, fit_image, map_size, normalize_image

SWEEP_SIZE_WARNING_BYTES = 200 * 1024 * 1024
MIN_IMAGE_HEIGHT = 16  # --image-height below this gives maps no later step can use (1 x 1: mesh died)


def map_pixels(options: DepthOptions) -> float | None:
    """The pixel cap of a map: ``--max-megapixels`` unless ``--image-height`` was given (it wins; 0
    keeps the images' size); None: no pixel cap."""
    if options.image_height is not None or not options.max_megapixels:
        return None
    return options.max_megapixels * 1e6


class _ImageCache:
    """The last decoded workspace images, read-only, up to ``budget`` bytes: a view's neighbours are
    the next views' neighbours and references too, so `depth --all` decodes each photo about once
    instead of N + 1 times (a 2.8 MP JPEG read and shrunk to 0.52 MP: ~50 ms on one loaded core), and
    shrinks it to the map size once (an INTER_AREA resize of a 1080 x 1920 photo: ~8 ms). Keyed by
    path, size and the file's mtime and length, so a rewritten image is read again."""

    def __init__(self, budget: int = 256 * 1024 * 1024) -> None:
        self.budget = budget
        self.items: OrderedDict[tuple, tuple[np.ndarray, Any]] = OrderedDict()
        self.nbytes = 0  # of the items' images
        self.lock = threading.Lock()

    def _key(self, ws: Workspace, name: str, camera: Camera) -> tuple | None:
        path = ws.image_path(name)
        try:
            st = path.stat()
        except OSError:
            return None  # workspace_rgb names the unreadable file
        return (str(path), camera.width, camera.height, st.st_mtime_ns, st.st_size)

    def _lookup(
        self, key: tuple | None, make: Callable[[], tuple[np.ndarray, Any]]
    ) -> tuple[np.ndarray, Any]:
        with self.lock:
            if key is not None and key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        item = make()
        item[0].flags.writeable = False  # shared between sweeps: no one may paint on it
        if key is not None and item[0].nbytes <= self.budget:
            with self.lock:
                if key not in self.items:  # (another thread may have made it meanwhile)
                    self.items[key] = item
                    self.nbytes += item[0].nbytes
                while self.nbytes > self.budget:
                    self.nbytes -= self.items.popitem(last=False)[1][0].nbytes
        return item

    def get(self, ws: Workspace, name: str, camera: Camera) -> np.ndarray:
        """The image at its camera's size."""
        return self._lookup(self._key(ws, name, camera), lambda: (workspace_rgb(ws, name, camera), None))[0]

    def fitted(
        self, ws: Workspace, name: str, camera: Camera, image_height: int | None, max_pixels: float | None
    ) -> tuple[np.ndarray, Camera]:
        """The image shrunk to its map size and its camera scaled with it (:func:`sweep.fit_image`)."""
        key = self._key(ws, name, camera)
        fit_key = None if key is None else (*key, "fit", image_height, max_pixels)

        def make() -> tuple[np.ndarray, Camera]:
            with self.lock:  # the full-size image if the pose check read it already; not kept otherwise
                item = self.items.get(key) if key is not None else None
            full = item[0] if item is not None else workspace_rgb(ws, name, camera)
            return fit_image(full, camera, image_height, max_pixels)

        return self._lookup(fit_key, make)


_IMAGES = _ImageCache()


def _image_for(ws: Workspace, name: str, camera: Camera) -> np.ndarray:
    return _IMAGES.get(ws, name, camera)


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
    height, pixels = options.image_height or None, map_pixels(options)
    cams = [v.camera for v in nviews]
    checked = options.pose_check and not poses_from_mapping(ws)
    if checked:  # the feature check works on the images at their cameras' size
        fixed = {} if pose_check is None else pose_check
        ref_rgb = _image_for(ws, ref.name, ref.camera)
        nbr_rgbs = [_image_for(ws, v.name, v.camera) for v in nviews]
        cams = checked_cameras(ref, ref_rgb, nviews, nbr_rgbs, fixed, ws.pose_check_features_dir)

    def matched() -> np.ndarray:
        from .posecheck import matched_depths

        cache = ws.pose_check_features_dir
        full = _image_for(ws, ref.name, ref.camera)
        pairs = zip((_image_for(ws, v.name, v.camera) for v in nviews), cams, strict=True)
        z = [matched_depths(full, ref.camera, rgb, cam, cache) for rgb, cam in pairs]
        return np.concatenate(z) if z else np.zeros(0)

    max_disparity = view_max_disparity(entry, options, ref.camera, cams, matched)
    # the images at their map size, each shrunk once for every sweep it is in (build_sweep's own
    # fit_image then keeps them as they are); a neighbour's corrected camera is scaled the same way
    ref_fit, ref_cam = _IMAGES.fitted(ws, ref.name, ref.camera, height, pixels)
    nbr_fit = []
    for v, cam in zip(nviews, cams, strict=True):
        img, fit_cam = _IMAGES.fitted(ws, v.name, v.camera, height, pixels)
        nbr_fit.append((img, fit_cam if cam is v.camera else cam.resized(fit_cam.width, fit_cam.height)))
    return build_sweep(
        ref_fit,
        ref_cam,
        [im for im, _ in nbr_fit],
        [cam for _, cam in nbr_fit],
        max_disparity,
        options.planes,
        height,
        resolve_device(options.device),
        pixels,
    )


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


def views_at_once(options: DepthOptions, model: SparseModel, todo: list[ViewEntry]) -> int:
    """How many views one process computes at once: ``--jobs``, else (0) 2 on a CPU with at least two
    torch threads when the first view's estimated peak (``memory.estimated_bytes``) fits twice in
    half the available memory, else 1. One view's plane loops keep about 1.7 of 2 cores busy; its
    serial parts (the DenseCRF's iterations, decoding, writing) leave the rest."""
    n = len(todo)
    if options.jobs:
        return max(1, min(options.jobs, n))
    if n < 2 or resolve_device(options.device).type != "cpu" or torch.get_num_threads() < 2:
        return 1
    avail = available_memory()
    if avail is not None and options.memory_guard:
        cam = model.view(todo[0].id).camera
        h, w = map_size(cam.height, cam.width, options.image_height or None, map_pixels(options))
        if 2 * estimated_bytes(h, w, options.planes, options) > 0.5 * avail:
            return 1
    return 2


def _local_views(work, model: SparseModel, todo: list[ViewEntry], single: bool, jobs: int):  # noqa: ANN001, ANN201
    """:func:`_local_view` of each view, in order; ``jobs`` > 1: that many at once in threads, each with
    1/jobs of torch's threads (its plane loops size their pools from it; the plane chunks do not
    depend on the thread count, so the maps equal a one-at-a-time run bit for bit)."""
    if jobs <= 1:
        yield from (_local_view(work, model, e, single) for e in todo)
        return
    from concurrent.futures import ThreadPoolExecutor

    threads = torch.get_num_threads()
    per = max(1, threads // jobs)
    pool = ThreadPoolExecutor(jobs, initializer=torch.set_num_threads, initargs=(per,))
    try:
        yield from pool.map(functools.partial(_local_view, work, model, single=False), todo)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # Ctrl-C: the running views finish, no new ones
        torch.set_num_threads(threads)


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
    problem=None,  # noqa: ANN001 - name -> why its existing output is not finished (None: it is)
) -> StageReport:
    """Shared loop: resolve refs, skip finished outputs (calling ``on_skip(name)`` for each; with
    ``problem``, an existing output it finds fault with is recomputed with a warning), run ``work``
    per reference, log the step."""
    if options.aggregate not in AGGREGATIONS:
        choices = ", ".join(AGGREGATIONS)
        raise InputError(f"unknown aggregation {options.aggregate!r}; choose one of: {choices}")
    if options.image_height and options.image_height < MIN_IMAGE_HEIGHT:  # 0 or None: keep the size
        raise InputError(
            f"--image-height {options.image_height} is too small for a depth map: give at least "
            f"{MIN_IMAGE_HEIGHT} pixels, or 0 to keep the images' size"
        )
    pixels = map_pixels(options)
    if pixels is not None and pixels < MIN_IMAGE_HEIGHT**2:
        raise InputError(
            f"--max-megapixels {options.max_megapixels:g} is too small for a depth map: give at least "
            f"{MIN_IMAGE_HEIGHT**2 / 1e6:g}, or 0 to keep the images' size"
        )
    t_start = time.perf_counter()
    views = load_views(ws)
    entries = resolve_refs(views, refs, all_views)
    shard = parse_shard(options.shard) if options.shard else None
    if shard is not None:
        entries = shard_entries(entries, shard)
        console.info(f"{step}: shard {shard[0]}/{shard[1]}: {len(entries)} view(s)")
    model = read_model(ws.sparse_dir)
    check_views(ws, views, model)
    rep = StageReport()
    errors: list[tuple[str, bool]] = []  # (message, is an input error) of each failed view
    todo = []
    with console.progress() as prog, reused_large_allocations():
        task = prog.add_task(step, total=len(entries))
        for entry in entries:
            done = out_path(entry.name).exists() and not options.overwrite
            why = problem(entry.name) if done and problem is not None else None
            if why is not None:
                console.warn(f"{why}; recomputing it")
                done = False
            if done:
                rep.skipped.append(entry.name)
                if on_skip is not None:
                    on_skip(entry.name)
                prog.advance(task)
            else:
                refuse_links(out_path(entry.name).parent)  # before computing, not when writing
                todo.append(entry)
        jobs = 1
        if options.ray:
            from .distributed import run_views_on_ray

            view = functools.partial(_local_view, work, model, single=False)
            results = run_views_on_ray(view, todo, options.ray, options.ray_cpus, options.ray_gpus)
        else:
            jobs = views_at_once(options, model, todo)
            results = _local_views(work, model, todo, len(entries) == 1, jobs)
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
        jobs=jobs,
        wall_s=time.perf_counter() - t_start,  # timings_s are view-seconds: with jobs > 1 they add up to more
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


def with_default_planes(options: DepthOptions, matcher: Any = None) -> DepthOptions:
    """``options`` with ``num_disparities`` filled in where it is None: the matcher's ``default_planes``
    (built from ``options`` when not given)."""
    if options.num_disparities is not None:
        return options
    if matcher is None:
        matcher = get_matcher(options.method, **options.matcher_kwargs())
    return replace(options, num_disparities=int(matcher.default_planes))


@locked("depth")
def run_depth(
    ws: Workspace, refs: list[str], all_views: bool = False, options: DepthOptions = DepthOptions()
) -> StageReport:
    """Sweep, infer and refine each reference in one process (no stored intermediates)."""
    matcher = get_matcher(options.method, **options.matcher_kwargs())
    options = with_default_planes(options, matcher)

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
        lambda n: map_problem(ws, n),
    )


@locked("sweep")
def run_sweep(
    ws: Workspace, refs: list[str], all_views: bool = False, options: DepthOptions = DepthOptions()
) -> StageReport:
    """Compute and store the plane-sweep volumes (uint8, compressed) in ``WS/sweep``."""
    options = with_default_planes(options)  # the plane count the matcher that will read them takes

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
    options = with_default_planes(options, matcher)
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
        ws,
        "refine",
        refs,
        all_views,
        options,
        ws.depth_path,
        work,
        lambda n: restore_preview(ws, n),
        problem=lambda n: map_problem(ws, n),
    )


def _infer(matcher, sweep: PlaneSweep) -> torch.Tensor:  # noqa: ANN001 - a Matcher
    """The matcher's log-probabilities for ``run_depth``: on the matcher's own coarse grid where it
    has one (the classical matcher; the aggregation brings them to full resolution), else (D, H, W)."""
    grid = getattr(matcher, "grid_log_probs", None)
    return grid(sweep) if grid is not None else matcher(sweep)
