"""The options of every pipeline stage: one frozen dataclass per stage, each value declared once.

A field that is also a command-line option carries its declaration (flags, range, help) in its
metadata (:func:`cli_field`); :mod:`deepmvs_cli.cli.options` derives the click options from these
fields and turns the parsed values back into the dataclass. So an option's name, default, range and
help live here only, and the stage functions take the dataclass (no click anywhere in the stages).

This module imports neither torch nor click nor numpy: ``deepmvs --help`` reads it and stays fast.
Every stage imports its dataclass from here, its one home (no re-exports).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

#: The matcher ``deepmvs depth`` uses unless ``--method`` says otherwise: the DeepMVS network with
#: the shipped ``residual`` weights (a learned correction on top of the classical evidence; they won
#: issue 23's bar: docs/benchmarks.md, docs/model-card.md). ``--method classical`` is the ZNCC alone.
DEFAULT_METHOD = "deepmvs"
#: The network ``--method deepmvs`` uses unless ``--model`` says otherwise.
DEFAULT_MODEL = "residual"
METHODS = ("classical", "deepmvs")
DEVICES = ("auto", "cpu", "cuda")
AGGREGATIONS = ("none", "sgm", "guided")
PAIR_STRATEGIES = (
    "auto",
    "exhaustive",
    "sequential",
    "spatial",
)  # `sfm --matcher`: which image pairs SfM matches
#: ``sfm --first-octave``: "auto" picks 0 or -1 by the photos' size (sfm.reconstruction.resolve_first_octave)
FIRST_OCTAVES = ("auto", "-1", "0", "1")
#: "auto" starts SIFT at the image's own size from this median pixel count at extraction size up
#: (a 1920 x 1080 phone photo is 2.07 MP): on 1920 x 1080 and 1080 x 1920 phone-sized photos and
#: on 2000 x 1503 ones every photo registered, the clouds as complete and the focal lengths as close
#: to the true one as with -1, in 40 % less time; below 1 MP, 0 lost photos (docs/benchmarks.md,
#: "SIFT's first octave").
AUTO_OCTAVE0_MIN_PIXELS = 2_000_000
MATCH_STRIDE = 2  # the classical matcher's grid (matching.ClassicalMatcher.stride)
#: depth maps of at most this many million pixels: 864 x 486 from a 1920 x 1080 photo, 486 x 864 from a
#: portrait one, 748 x 561 from a 4:3 one (issue 25 asks for at least 0.4 MP; 0.52 until 2026-12-24:
#: with the network as the matcher, 0.42 MP and 64 planes cost about half as much per view,
#: docs/benchmarks.md "Planes and map size with the network")
DEFAULT_MAX_MEGAPIXELS = 0.42
CRF_STRIDE = 4  # the DenseCRF iterations' grid (crf.refine; its 80 px wide messages are smooth there)


@dataclass(frozen=True)
class CliSpec:
    """How a settings field appears on the command line.

    Attributes:
        decls: click declarations, e.g. ``("--neighbors",)``, ``("-o", "--output")`` or a boolean pair
            ``("--crf/--no-crf",)``. The click parameter name is always the field name.
        help: the help line.
        type: ``int``, ``float``, ``str``, ``path``, ``file`` or ``dir``; default: from the default value.
        min, max, min_open, max_open: range of a number.
        choices: allowed strings.
        exists: a path that must exist.
        zero_is_none: 0 on the command line means ``None`` (``--image-height 0``: keep the size).
        group: which commands show it (e.g. ``refine`` options only on commands that refine).
    """

    decls: tuple[str, ...]
    help: str | None = None
    type: str | None = None
    min: float | None = None
    max: float | None = None
    min_open: bool = False
    max_open: bool = False
    choices: tuple[str, ...] | None = None
    exists: bool = False
    zero_is_none: bool = False
    group: str = ""


def cli_field(default: Any, *decls: str, help: str | None = None, **spec: Any) -> Any:  # noqa: A002
    """A dataclass field with a command-line declaration (see :class:`CliSpec`)."""
    return field(default=default, metadata={"cli": CliSpec(tuple(decls), help, **spec)})


def cli_fields(cls: type, group: str | None = None) -> list[tuple[str, Any, CliSpec]]:
    """(name, default, spec) of the fields of ``cls`` that are command-line options (of ``group``)."""
    out = []
    for f in fields(cls):
        spec = f.metadata.get("cli")
        if spec is not None and (group is None or spec.group == group):
            out.append((f.name, f.default, spec))
    return out


@dataclass(frozen=True)
class SfmOptions:
    """Options of :func:`deepmvs_cli.sfm.reconstruction.run_sfm`.

    Attributes:
        matcher: "auto" (``sfm.pairing.auto_pairing``: exhaustive up to 30 images; above, spatial
            with known poses, sequential for names of one numbered sequence with an exhaustive pass
            if that leaves a photo unregistered, else exhaustive), "exhaustive" (every pair: N^2 / 2
            pairs), "sequential" (each image with the next
            ``overlap`` in name order, plus quadratic steps: video; N x overlap pairs) or "spatial"
            (each image with its ``overlap`` nearest by position: the known poses' camera centres, else
            GPS in the photos' EXIF; N x overlap pairs).
        camera_model: COLMAP camera model name used for extraction (see ``sfm.camera_model_names``).
        single_camera: all photos share one camera (they must all have the same size).
        max_image_size: SIFT extraction and undistortion maximum image side, in pixels.
        known_poses: COLMAP model folder (text or binary) whose cameras and poses are trusted; points
            are triangulated with these poses and intrinsics held fixed instead of running incremental
            mapping. Only the model's images are used; ``camera_model`` and ``single_camera`` are ignored.
        overlap: sequential / spatial matchers: how many other images each image is matched with.
        max_num_features: SIFT features kept per image (COLMAP's default 8192); matching costs grow
            with its square.
        first_octave: SIFT's first octave (COLMAP's ``sift.first_octave``): "-1" upsamples the image
            2x before the first octave, "0" starts at the extraction size, "1" at half of it; "auto"
            (``sfm.reconstruction.resolve_first_octave``): "0" when the photos' median pixel count at
            the extraction size is at least ``AUTO_OCTAVE0_MIN_PIXELS``, else "-1".
        num_threads: CPU threads (-1: all cores).
        overwrite: recompute even if the workspace already holds a sparse model.
    """

    matcher: str = cli_field(
        "auto",
        "--matcher",
        choices=PAIR_STRATEGIES,
        help="Pairs to match: auto (every pair up to 30 images; above, sequential for numbered names such "
        "as IMG_0001.jpg, spatial with --known-poses, else every pair), exhaustive (cost grows as N^2), "
        "sequential (video frames in name order) or spatial (nearest camera positions: --known-poses or "
        "GPS EXIF); the last two grow as N x --overlap.",
    )
    camera_model: str = cli_field("SIMPLE_RADIAL", "--camera-model", help="COLMAP camera model for SfM.")
    single_camera: bool = cli_field(False, "--single-camera", help="All images share one camera.")
    max_image_size: int = cli_field(2000, "--max-image-size", min=100, help="SIFT and undistortion size.")
    max_num_features: int = cli_field(
        8192, "--max-num-features", min=64, help="SIFT features kept per image (the strongest)."
    )
    first_octave: str = cli_field(
        "auto",
        "--first-octave",
        choices=FIRST_OCTAVES,
        help="SIFT's first octave: auto (0 when the photos are at least 2 MP at extraction size, else "
        "-1), -1 doubles the image first (COLMAP's default: finer features), 0 starts at the image's "
        "size (about 3x faster extraction, half the keypoints).",
    )
    known_poses: Path | None = cli_field(
        None,
        "--known-poses",
        type="path",
        exists=True,
        help="Trusted poses (COLMAP model folder, MVSNet cams/ folder or transforms.json): "
        "triangulate instead of mapping.",
    )
    overlap: int = cli_field(
        10, "--overlap", min=1, help="sequential / spatial matcher: images each image is matched with."
    )
    num_threads: int = -1
    overwrite: bool = False


@dataclass(frozen=True)
class SelectOptions:
    """Options of :func:`deepmvs_cli.sfm.select.run_select`."""

    max_neighbors: int = cli_field(16, "--max-neighbors", min=1, help="Neighbours kept per view.")
    quantile: float = cli_field(
        0.99, "--quantile", min=0, max=1, min_open=True, help="Quantile of the sparse disparities."
    )
    stretch: float = cli_field(
        1.333333, "--stretch", min=0, min_open=True, help="Max disparity = quantile x stretch."
    )
    min_shared: int = 10  # below this for every candidate, fall back to the pose rule
    min_points: int = 10  # fewer points in front of the camera: no disparity estimate


@dataclass(frozen=True)
class CRFOptions:
    """DenseCRF constants (REFERENCE section 4)."""

    sxy: float = 80.0
    srgb: float = 15.0
    compat_sigma: float = 10.0
    iterations: int = 5


@dataclass(frozen=True)
class DepthOptions:
    """Options of the dense stages (:mod:`deepmvs_cli.mvs.stages`: sweep, infer, refine, depth)."""

    method: str = cli_field(
        DEFAULT_METHOD, "--method", choices=METHODS, help="Matcher: the DeepMVS network or classical ZNCC."
    )
    model: str = cli_field(
        DEFAULT_MODEL,
        "--model",
        help="deepmvs: preset (residual: the shipped default; lite, lite2, paper, paper-stage1) or a weights "
        "file PATH.",
    )
    mode: str = cli_field(
        "full",
        "--mode",
        choices=("full", "tiled"),
        help="deepmvs paper presets: whole-image patch matching, or the paper's 128/64 tiles.",
    )
    vgg_weights: Path | None = cli_field(
        None,
        "--vgg-weights",
        type="file",
        exists=True,
        help="deepmvs paper preset: torchvision VGG-19 weights file (default: the torch hub cache).",
    )
    vgg_input: str | None = cli_field(
        None,
        "--vgg-input",
        choices=("imagenet", "raw"),
        help="deepmvs: VGG input normalisation (raw for the authors' released checkpoint).",
    )
    method_options: dict[str, Any] = field(default_factory=dict)  # more matcher parameters (e.g. window)
    # None: the matcher's own default (its ``default_planes``: 64 for the residual network, the trained
    # count for the other networks, 100 classical), filled in by ``mvs.stages.with_default_planes``
    num_disparities: int | None = cli_field(
        None,
        "--num-disparities",
        type="int",
        min=2,
        help="Sweep planes D (default: the matcher's: 64 with the residual network, 100 with classical "
        "and the other networks).",
    )
    # the map size: at most max_megapixels pixels whichever way the photo was held (issue 25,
    # docs/benchmarks.md "Map size"); an explicit --image-height wins (the height cap of old)
    max_megapixels: float | None = cli_field(
        DEFAULT_MAX_MEGAPIXELS,
        "--max-megapixels",
        type="float",
        min=0,
        zero_is_none=True,
        help="Shrink larger images to at most this many million pixels, aspect kept (portrait and "
        "landscape alike; never enlarges; 0: keep), intrinsics scaled. --image-height, if given, wins.",
    )
    image_height: int | None = cli_field(
        None,
        "--image-height",
        type="int",
        min=0,
        help="Instead of --max-megapixels (this wins when given): shrink taller images to this height "
        "(never enlarges; 0: keep the size), intrinsics scaled.",
    )
    max_disparity: float | None = cli_field(
        None, "--max-disparity", type="float", help="Override the estimated maximum disparity (1/depth)."
    )
    num_neighbors: int = cli_field(
        4, "--neighbors", min=1, max=16, help="Neighbours used per reference (best ranked first)."
    )
    device: str = cli_field("auto", "--device", choices=DEVICES, help="Where the dense stages run.")
    # views computed at once by one process (issue 25): the per-view work is threaded over planes, but
    # its serial parts (the CRF, loading, writing) leave a core idle; two views in flight on a CPU with
    # half the threads each fill it (docs/benchmarks.md "Two views at once")
    jobs: int = cli_field(
        0,
        "--jobs",
        min=0,
        help="Views computed at once in this process, each on 1/N of torch's threads (0: auto, 2 on a "
        "CPU with 2 or more threads and the memory for two, else 1). Maps are the same either way.",
    )
    # cost aggregation before the refinement: guided (cost filter, the default: it wins on every
    # measured set, docs/experiments.md), sgm (semi-global, 8 paths) or none
    aggregate: str = cli_field(
        "guided",
        "--aggregate",
        choices=AGGREGATIONS,
        group="refine",
        help="Cost aggregation before the CRF/argmax: guided cost filtering, semi-global (8 paths) or none.",
    )
    use_crf: bool = cli_field(
        True, "--crf/--no-crf", group="refine", help="DenseCRF refinement (--no-crf: the posterior's argmax)."
    )
    subplane: bool = cli_field(
        True, "--subplane/--no-subplane", group="refine", help="Sub-plane disparity (--no-subplane: planes)."
    )
    match_stride: int = cli_field(
        MATCH_STRIDE,
        "--match-stride",
        min=1,
        help="classical: match on a grid this much coarser than the image (1: every pixel, ~4x slower).",
    )
    crf_stride: int = cli_field(
        CRF_STRIDE,
        "--crf-stride",
        min=1,
        group="refine",
        help="DenseCRF iterations on a grid this much coarser.",
    )
    overwrite: bool = False
    crf: CRFOptions = field(default_factory=CRFOptions)
    # Two-pass range: after a first pass over [0, max], sweep again over [0, margin x the quantile of the
    # first pass's answered disparities] when that is much narrower (a coarse-to-fine search, like
    # cascade MVS networks): a wide user-fixed range then gets the plane density of a tight one.
    two_pass_range: bool = cli_field(
        False,
        "--two-pass-range/--one-pass-range",
        "--refine-range/--no-refine-range",  # the old spelling
        group="range",
        help="Second pass over the disparity range the first pass answered (when much narrower).",
    )
    # where the per-view work runs: part I of N of the views (job arrays), and/or one Ray task per view
    shard: str | None = cli_field(
        None,
        "--shard",
        type="str",
        group="shard",
        help="Only part I of N of the views (0 <= I < N, e.g. $SLURM_ARRAY_TASK_ID/8): job arrays.",
    )
    ray: str | None = cli_field(
        None,
        "--ray",
        type="str",
        group="ray",
        help="One Ray task per view: 'auto' (the running cluster, else a local one) or ADDRESS.",
    )
    ray_cpus: float = cli_field(
        1.0, "--ray-cpus", min=0, min_open=True, group="ray", help="CPUs per Ray task (its torch threads)."
    )
    ray_gpus: float = cli_field(0.0, "--ray-gpus", min=0, group="ray", help="GPUs per Ray task (e.g. 1).")
    two_pass_quantile: float = 0.98
    two_pass_margin: float = 1.25
    memory_guard: bool = True  # refuse maps estimated not to fit in the available memory
    consistency: bool = True  # fold multi-view consistency into the confidence where neighbours have maps
    pose_check: bool = cli_field(
        True,
        "--pose-check/--no-pose-check",
        group="range",
        help="Check each neighbour's given pose against SIFT matches with the reference; where it "
        "clearly misses them (SLAM/RGB-D poses), sweep with the re-estimated relative pose (given scale).",
    )

    @property
    def planes(self) -> int:
        """The sweep's plane count D, once ``mvs.stages.with_default_planes`` filled it in."""
        if self.num_disparities is None:
            raise ValueError("num_disparities not resolved: mvs.stages.with_default_planes(options, matcher)")
        return int(self.num_disparities)

    def matcher_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``matchers.get_matcher(self.method, ...)``."""
        if self.method != "deepmvs":
            return {"stride": self.match_stride, **self.method_options}
        base = {"model": self.model, "mode": self.mode, "device": self.device}
        if self.vgg_weights is not None:
            base["vgg_weights"] = self.vgg_weights
        if self.vgg_input is not None:
            base["vgg_input"] = self.vgg_input
        return {**base, **self.method_options}


@dataclass(frozen=True)
class FuseOptions:
    """Options of :func:`deepmvs_cli.fusion.fuse.run_fuse` (and the COLMAP backend)."""

    min_views: int = cli_field(2, "--min-views", min=0, help="Other views that must agree with a point.")
    max_reproj_error: float = cli_field(2.0, "--max-reproj-error", min=0, help="Pixels.")
    max_depth_error: float = cli_field(
        0.02,
        "--max-depth-error",
        min=0,
        help="Relative depth error (COLMAP's fusion uses 0.01; deepmvs fuses maps on the matching grid).",
    )
    min_confidence: float = cli_field(0.0, "--min-confidence", min=0, max=1, help="Pixels below are skipped.")
    free_space: bool = cli_field(
        True,
        "--free-space/--no-free-space",
        help="Drop agreed points that more checked views see through (nearer than the surface they "
        "answer there) than confirm them (floaters two views agree on).",
    )
    disparity: str = cli_field(
        "unrefined",
        "--disparity",
        choices=("unrefined", "refined"),
        help="Which stored map to fuse: unrefined = the matcher's evidence before the CRF smooths and "
        "fills it (its errors rarely agree across views, so the multi-view test removes them); refined "
        "= the dense CRF map (its fill-ins agree across views: more floaters). Maps without an "
        "unrefined one are fused as they are.",
    )
    free_space_margin: float = cli_field(
        0.1,
        "--free-space-margin",
        min=0,
        help="Relative depth by which a point must lie in front of a view's surface for that view to see "
        "through it (--free-space).",
    )
    voxel_size: float | None = cli_field(
        None, "--voxel-size", type="float", min=0, min_open=True, help="Voxel down-sampling of the cloud."
    )
    normals_knn: int = 30
    max_memory: float = cli_field(
        2048.0,
        "--max-memory",
        min=1,
        help="MB fusion may hold besides one view's work arrays: a quarter caches depth maps, half gives "
        "the cloud its normals (in slabs when larger).",
    )
    fallback_neighbors: int = cli_field(
        32,
        "--fallback-neighbors",
        min=1,
        help="Without views.json: each view is checked against this many nearest cameras (all if fewer).",
    )
    normals: str = cli_field(
        "auto",
        "--normals",
        choices=("auto", "cloud", "view"),
        help="cloud: k nearest fused points (slow on big clouds); view: each depth map's own, as it is "
        "fused (fast, as COLMAP's fusion); auto: view (cloud with --voxel-size).",
    )
    threads: int = 0  # neighbour checks run in parallel on this many threads (0: one per core)
    max_normal_error: float = cli_field(
        10.0,
        "--max-normal-error",
        min=0,
        group="colmap",
        help="COLMAP fusion (--backend colmap / export --fuse): normal consistency in degrees.",
    )


@dataclass(frozen=True)
class ExportOptions:
    """Options of :func:`deepmvs_cli.io.export.run_export`.

    Attributes:
        min_confidence: pixels below it are written as "no depth" (0).
        input_type: COLMAP map type in the file names (``geometric`` is what fusion reads by default).
        interpolation: resampling to the image size (COLMAP maps, ``full_resolution``): ``linear``
            (bilinear in disparity where the four samples agree within 5 %, nearest elsewhere, so
            surfaces are never mixed) or ``nearest``.
        colmap_pixel_shift: sample the COLMAP maps on the rays COLMAP's MVS code uses (see module doc).
        full_resolution: write pfm/png16/npy at the images' size instead of the depth maps' size.
        png16_scale: model units per PNG count (default per image: max depth / 65000).
        mvsnet_depth_num: DEPTH_NUM in the MVSNet cam files (DEPTH_INTERVAL = range / (num - 1)).
        jpeg_quality: quality of re-encoded MVSNet images (JPEG inputs are copied unchanged).
    """

    min_confidence: float = 0.0  # the command line shares fuse's --min-confidence
    input_type: str = "geometric"
    interpolation: str = cli_field(
        "linear",
        "--interpolation",
        choices=("linear", "nearest"),
        help="Resampling to the image size (colmap, --full-resolution); linear never mixes surfaces.",
    )
    colmap_pixel_shift: bool = cli_field(
        True,
        "--colmap-pixel-shift/--no-colmap-pixel-shift",
        help="Sample COLMAP maps on the rays COLMAP's MVS code uses (--no-...: at pixel centres).",
    )
    full_resolution: bool = cli_field(
        False, "--full-resolution", help="pfm/png16/npy at the images' size, not the maps'."
    )
    png16_scale: float | None = cli_field(
        None,
        "--png16-scale",
        type="float",
        min=0,
        min_open=True,
        help="Model units per PNG16 count (default per image: max depth / 65000).",
    )
    mvsnet_depth_num: int = cli_field(192, "--mvsnet-depth-num", min=2, help="DEPTH_NUM of MVSNet cams.")
    jpeg_quality: int = 95


@dataclass(frozen=True)
class MeshOptions:
    """Options of :func:`deepmvs_cli.fusion.mesh.run_mesh` (see that module's docstring for the defaults)."""

    method: str = cli_field("tsdf", "--method", choices=("tsdf", "poisson"), help="Meshing method.")
    voxel_size: float | None = cli_field(
        None,
        "--voxel-size",
        type="float",
        min=0,
        min_open=True,
        help="Default: max(scene extent / 512, median pixel footprint).",
    )
    sdf_trunc: float | None = cli_field(
        None, "--sdf-trunc", type="float", min=0, min_open=True, help="Default: 4 voxels."
    )
    min_confidence: float = cli_field(0.0, "--min-confidence", min=0, max=1, help="Pixels below are skipped.")
    confidence_weights: bool = cli_field(
        True,
        "--confidence-weights/--no-confidence-weights",
        help="TSDF: weigh each pixel by its confidence (--no-...: every pixel weighs 1).",
    )
    min_weight: float = cli_field(
        1.0, "--min-weight", min=0, help="TSDF: voxels with less summed confidence are not meshed."
    )
    max_depth: float | None = cli_field(
        None,
        "--max-depth",
        type="float",
        min=0,
        min_open=True,
        help="TSDF: skip farther pixels (default: each map's first sweep plane, (D-1)/max_disparity).",
    )
    density_quantile: float = cli_field(
        0.05,
        "--density-quantile",
        min=0,
        max=1,
        max_open=True,
        help="Poisson: drop vertices below this quantile of the Poisson density.",
    )
    poisson_depth: int | None = cli_field(
        None, "--poisson-depth", type="int", min=4, max=14, help="Default from the voxel size."
    )
    min_views: int = cli_field(2, "--min-views", min=0, help="In-memory fusion (Poisson without a cloud).")
    cloud: Path | None = cli_field(
        None,
        "--cloud",
        type="file",
        exists=True,
        help="Poisson input (default WS/fused.ply, else fused in memory).",
    )
