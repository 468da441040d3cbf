"""Training data for the DeepMVS network (REFERENCE section 3): sources, patch sampling, streams.

Every source yields *sequences*: frames with an RGB image, a true camera and ground-truth disparity
(inverse z-depth, model units) with a validity mask. One sampler turns a sequence into a training
sample, the same way for every source:

1. pick a reference frame and a ``patch`` crop with at least ``min_valid`` (80 %) valid GT;
2. pick a valid pixel of the crop; the candidate neighbours are the other frames in which its 3-D point
   (a point at infinity for disparity 0, e.g. sky) projects inside the image with z > 0; draw N of them;
3. the maximum disparity is the image's maximum GT disparity times N(1.2, 0.2) (clipped);
4. labels ``round(disp / max * (D - 1))`` clipped to [0, D - 1], ``-1`` where the GT is invalid;
5. per neighbour, the D plane homographies of :func:`deepmvs_cli.mvs.sweep.sweep_homographies`, composed
   with the crop offset so that they map **crop** pixels to neighbour pixels;
6. photometric augmentation per view (exposure, white balance, gamma, blur, noise), then [-0.5, 0.5].

Pixel convention: array-index (top-left pixel centre at (0, 0)) for every K and homography here.

A sample is a dict of tensors::

    ref (3, h, w)            reference crop in [-0.5, 0.5]
    ref_full (3, H, W)       the whole (augmented) reference image (VGG branch of the full network)
    crop_offset (2,)         int64 (top, left) = (y0, x0) of the crop in ref_full (the network's order)
    nbrs (N, 3, Hn, Wn)      whole neighbour images in [-0.5, 0.5]
    homographies (N, D, 3, 3) float32, crop pixel -> neighbour pixel, plane k at k * max / (D - 1)
    label (h, w)             int64, -1 = no ground truth
    disparity (h, w)         float32 GT disparity (0 where invalid or at infinity)
    valid (h, w)             bool
    max_disparity ()         float32
    ref_index (), nbr_index (N,)  int64 frame indices in the sequence

Sources: the built-in synthetic generator (:class:`SynthSource`), MVS-Synth folders
(:class:`MVSSynthSource`), DPSNet/DeMoN-format folders (:class:`DemonSource`) and a COLMAP workspace
with a folder of GT depth maps (:class:`ColmapGTSource`). :class:`TrainStream` is a torch
``IterableDataset`` of whole batches whose content is a pure function of (seed, batch position,
number of loader workers), so a resumed run continues with exactly the batches it would have seen.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # for OpenCV builds with OpenEXR

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from ..core.camera import Camera, K_from_colmap  # noqa: E402
from ..core.errors import InputError  # noqa: E402
from ..core.images import read_bgr, read_exr, read_rgb, read_unchanged, try_read_rgb  # noqa: E402
from ..evaluation.samples import GT_FILE_NAMES, gt_path, read_gt_depth
from .sampling import (
    Frame,
    FrameSequence,
    InferenceSelector,
    SampleOptions,
    Source,
    depth_to_disparity,
    fit_camera,
    fit_frame,
    resize_frame,
)
from .synth_source import SynthOptions, SynthSource


class _FileSource(Source):
    """Sequences listed up front; sampled in proportion to their frame counts (as the original)."""

    def __init__(self, entries: list[tuple[str, int]], size: tuple[int, int] | None) -> None:
        if not entries:
            raise InputError(f"{self.name}: no usable sequences found")
        self.entries = entries
        counts = np.array([max(n, 1) for _, n in entries], np.float64)
        self.p = counts / counts.sum()
        self.size = size

    def key(self, block: int, rng: np.random.Generator, attempt: int = 0) -> Any:
        return int(rng.choice(len(self.entries), p=self.p))


class MVSSynthSource(_FileSource):
    """MVS-Synth: ``<root>/<seq>/images/<i>.png``, ``depths/<i>.exr``, ``poses/<i>.json`` with
    ``extrinsic`` (4 x 4 world-to-camera), ``f_x``, ``f_y``, ``c_x``, ``c_y``.

    The principal point is taken in the pixel-edge convention (c_x = W / 2 for a centred one) and
    converted to array-index once. Depth ``+inf`` (sky) is a valid point at infinity; 0 / NaN invalid.
    """

    name = "mvs-synth"
    cache_size = 4

    def __init__(self, root: Path, size: tuple[int, int] | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"MVS-Synth folder {self.root} does not exist")
        seqs = [self.root] if (self.root / "poses").is_dir() else sorted(self.root.iterdir())
        entries = []
        for s in seqs:
            if (s / "images").is_dir() and (s / "depths").is_dir() and (s / "poses").is_dir():
                n = len([p for p in (s / "poses").iterdir() if p.suffix == ".json"])
                if n >= 2:
                    entries.append((str(s), n))
        super().__init__(entries, size)

    @staticmethod
    def _ids(seq: Path) -> list[str]:
        def order(stem: str) -> tuple[int, str]:
            return (int(stem), stem) if stem.isdigit() else (1 << 62, stem)

        stems = [p.stem for p in (seq / "poses").iterdir() if p.suffix == ".json"]
        return sorted((s for s in stems if (seq / "images" / f"{s}.png").exists()), key=order)

    def sequence(self, key: Any) -> FrameSequence:
        seq = Path(self.entries[key][0])
        ids = self._ids(seq)
        H, W = read_bgr(seq / "images" / f"{ids[0]}.png").shape[:2]
        native = []
        for i in ids:
            try:
                js = json.loads((seq / "poses" / f"{i}.json").read_text())
                K = np.array([[js["f_x"], 0, js["c_x"]], [0, js["f_y"], js["c_y"]], [0, 0, 1.0]])
                ext = np.asarray(js["extrinsic"], np.float64).reshape(4, 4)
            except (OSError, ValueError, KeyError) as exc:
                raise InputError(f"{seq / 'poses' / (i + '.json')}: not an MVS-Synth pose ({exc})") from exc
            native.append(Camera(K_from_colmap(K), ext[:3], W, H))
        cams = native if self.size is None else [c.resized(self.size[1], self.size[0]) for c in native]

        def load(k: int) -> Frame:
            i = ids[k]
            rgb = read_rgb(seq / "images" / f"{i}.png")
            depth = read_exr(seq / "depths" / f"{i}.exr")
            if rgb.shape[:2] != (H, W) or depth.shape != (H, W):
                raise InputError(f"{seq}: frame {i} is not {W}x{H} like frame {ids[0]}")
            disp, valid = depth_to_disparity(depth)
            return resize_frame(Frame(rgb, native[k], disp, valid), self.size)

        return FrameSequence(f"{self.name}:{seq.name}", cams, load)


class DemonSource(_FileSource):
    """DPSNet/DeMoN-format folders (:func:`deepmvs_cli.evaluation.samples.load_demon_sample`): ``root`` is one
    sample or holds sample folders (any number of views each; depth :func:`~evaluation.samples.gt_path`,
    0 = invalid)."""

    name = "demon"

    def __init__(self, root: Path, size: tuple[int, int] | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"DeMoN-format folder {self.root} does not exist")
        if (self.root / "cam.txt").is_file():
            dirs = [self.root]
        else:
            dirs = sorted(p for p in self.root.iterdir() if (p / "cam.txt").is_file())
        entries = []
        for d in dirs:
            n = sum(1 for p in d.iterdir() if p.suffix.lower() in (".jpg", ".png"))
            if n >= 2:
                entries.append((str(d), n))
        super().__init__(entries, size)

    def sequence(self, key: Any) -> FrameSequence:
        from ..evaluation.samples import load_demon_sample

        folder = Path(self.entries[key][0])
        s = load_demon_sample(folder)
        frames = []
        for img, cam, depth in zip(s.images, s.cameras, s.depths, strict=True):
            if depth is None:
                depth = np.zeros(img.shape[:2], np.float32)
            disp, valid = depth_to_disparity(depth)
            frames.append(resize_frame(Frame(img, cam, disp, valid), self.size))
        return FrameSequence(f"{self.name}:{folder.name}", [f.camera for f in frames], frames.__getitem__)


class ColmapGTSource(_FileSource):
    """A deepmvs/COLMAP workspace (``sparse/`` + ``images/``) with GT z-depth maps
    ``<gt>/<image name>.npy`` (or ``<stem>.npy``), model units, 0 = invalid. One sequence."""

    name = "colmap"

    def __init__(self, workspace: Path, gt_dir: Path, size: tuple[int, int] | None = None) -> None:
        from ..core.workspace import Workspace
        from ..io.colmap_model import read_model

        self.ws = Workspace(workspace)
        self.ws.require_model()
        self.gt_dir = Path(gt_dir)
        model = read_model(self.ws.sparse_dir)
        self.views = [v for v in model.views if gt_path(self.gt_dir, v.name) is not None]
        if len(self.views) < 2:
            raise InputError(
                f"{self.gt_dir}: fewer than 2 workspace images have a GT depth map {GT_FILE_NAMES}"
            )
        super().__init__([(str(self.ws.root), len(self.views))], size)

    def sequence(self, key: Any) -> FrameSequence:
        views = self.views
        cams = [
            v.camera if self.size is None else v.camera.resized(self.size[1], self.size[0]) for v in views
        ]

        def load(k: int) -> Frame:
            v = views[k]
            c = v.camera
            rgb = read_rgb(self.ws.image_path(v.name), (c.width, c.height))
            depth = read_gt_depth(self.gt_dir, v.name)
            if depth.shape != (c.height, c.width):
                depth = cv2.resize(depth, (c.width, c.height), interpolation=cv2.INTER_NEAREST)
            disp, valid = depth_to_disparity(depth)
            return resize_frame(Frame(rgb, c, disp, valid), self.size)

        return FrameSequence(f"{self.name}:{self.ws.root.name}", cams, load)


class PosedRGBDSource(_FileSource):
    """Posed RGB-D sequences in the ``train/`` format of the shared data: ``<seq>/rgb/*.jpg``,
    ``depth/*.png`` (uint16 millimetres, 0 = invalid, pixel-aligned), ``K.txt`` (one 3x3 for all
    frames, array-index convention), ``cam_from_world.txt`` (one row-major 3x4 ``[R|t]`` per frame,
    OpenCV axes, metres). ``root`` is one sequence or a folder of them; ``exclude`` names sequences to
    leave out (the held-out validation sequence). Frames are fitted to ``size`` (scaled to cover it,
    centre-cropped) so a batch can mix sequences; neighbours and range follow inference's rules
    (:class:`InferenceSelector`)."""

    name = "posed-rgbd"
    cache_size = 4

    def __init__(
        self,
        root: Path,
        size: tuple[int, int] | None = None,
        options: SampleOptions | None = None,
        exclude: Sequence[str] = (),
        only: Sequence[str] | None = None,
        seed: int = 0,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"posed-rgbd folder {self.root} does not exist")
        seqs = [self.root] if (self.root / "K.txt").is_file() else sorted(self.root.iterdir())
        entries = []
        for q in seqs:
            if not (q / "K.txt").is_file() or q.name in exclude or (only is not None and q.name not in only):
                continue
            n = len(self._frames(q))
            if n >= 2:
                entries.append((str(q), n))
        self.options = options or SampleOptions()
        self.seed = seed
        super().__init__(entries, tuple(size) if size else (480, 640))
        if self.options.sequence_weighting == "sqrt":
            w = np.sqrt(np.array([max(n, 1) for _, n in entries], np.float64))
            self.p = w / w.sum()
        elif self.options.sequence_weighting != "frames":
            raise InputError(
                f"sequence_weighting must be 'frames' or 'sqrt', not {self.options.sequence_weighting!r}"
            )

    @staticmethod
    def _frames(seq: Path) -> list[str]:
        rgb = seq / "rgb"
        if not rgb.is_dir():
            return []
        return sorted(p.stem for p in rgb.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))

    def sequence(self, key: Any) -> FrameSequence:
        seq = Path(self.entries[key][0])
        stems = self._frames(seq)
        try:
            K = np.loadtxt(seq / "K.txt", dtype=np.float64).reshape(3, 3)
            poses = np.loadtxt(seq / "cam_from_world.txt", dtype=np.float64, ndmin=2)
        except (OSError, ValueError) as exc:
            raise InputError(f"{seq}: bad K.txt or cam_from_world.txt ({exc})") from exc
        if poses.shape != (len(stems), 12):
            raise InputError(
                f"{seq / 'cam_from_world.txt'}: {poses.shape[0]} rows of {poses.shape[1]} numbers for "
                f"{len(stems)} frames; write one row of 12 (row-major [R|t]) per frame"
            )
        rgb_files = {p.stem: p for p in (seq / "rgb").iterdir()}
        H0, W0 = read_bgr(rgb_files[stems[0]]).shape[:2]
        size = self.size
        assert size is not None
        cams = [fit_camera(Camera(K, p.reshape(3, 4), W0, H0), size)[0] for p in poses]

        def load(k: int) -> Frame:
            f_rgb, f_d = rgb_files[stems[k]], seq / "depth" / f"{stems[k]}.png"
            rgb = try_read_rgb(f_rgb)
            mm = read_unchanged(f_d)
            if rgb is None or mm is None or mm.dtype != np.uint16:
                raise InputError(f"cannot read {f_rgb} or {f_d} (a uint16 PNG in millimetres)")
            if rgb.shape[:2] != (H0, W0) or mm.shape != (H0, W0):
                raise InputError(f"{seq}: frame {stems[k]} is not {W0}x{H0} like the first frame")
            disp, valid = depth_to_disparity(mm.astype(np.float32) / 1000.0)
            cam = Camera(K, poses[k].reshape(3, 4), W0, H0)
            return fit_frame(Frame(rgb, cam, disp, valid), size)

        return FrameSequence(
            f"{self.name}:{seq.name}", cams, load, selector=InferenceSelector(cams, self.options, self.seed)
        )


def make_source(
    spec: str, sample: SampleOptions, synth: SynthOptions, seed: int, exclude: Sequence[str] = ()
) -> Source:
    """``synth`` | ``posed-rgbd:DIR`` | ``mvs-synth:DIR`` | ``demon:DIR`` | ``colmap:WS:GTDIR`` -> a
    :class:`Source`; ``exclude`` (posed-rgbd) names held-out sequences."""
    kind, _, rest = spec.partition(":")
    if kind == "synth":
        return SynthSource(synth, seed)
    if kind == "posed-rgbd" and rest:
        return PosedRGBDSource(Path(rest), sample.image_size, sample, exclude=exclude, seed=seed)
    if kind == "mvs-synth" and rest:
        return MVSSynthSource(Path(rest), sample.image_size)
    if kind == "demon" and rest:
        return DemonSource(Path(rest), sample.image_size)
    if kind == "colmap" and rest:
        ws, sep, gt = rest.rpartition(":")
        if not sep:
            raise InputError(f"data source {spec!r}: write colmap:WORKSPACE:GT_DEPTH_DIR")
        return ColmapGTSource(Path(ws), Path(gt), sample.image_size)
    raise InputError(
        f"unknown data source {spec!r}; use synth, posed-rgbd:DIR, mvs-synth:DIR, demon:DIR or "
        "colmap:WORKSPACE:GT_DIR"
    )
