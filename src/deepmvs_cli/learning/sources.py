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
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")  # for OpenCV builds with OpenEXR

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.data import IterableDataset, get_worker_info  # noqa: E402

from ..core.camera import Camera, K_from_colmap  # noqa: E402
from ..core.errors import InputError  # noqa: E402
from ..core.images import read_bgr, read_exr, read_rgb, read_unchanged, try_read_rgb  # noqa: E402
from ..core.settings import SelectOptions  # noqa: E402
from ..evaluation.samples import GT_FILE_NAMES, gt_path, read_gt_depth
from ..mvs.sweep import disparity_to_label, plane_disparities, sweep_homographies  # noqa: E402
from ..sfm.select import max_disparity_from_depths  # noqa: E402

#: Scene seeds of the training stream are below 2**31; validation scenes use 2**31 + i (disjoint).
VAL_SEED_BASE = 2**31
_IMAGE_EXT = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


# --------------------------------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SampleOptions:
    """How a training sample is cut from a sequence (every value of REFERENCE section 3)."""

    patch: tuple[int, int] = (64, 64)  # (h, w) of the reference crop
    num_planes: int = 100
    # per batch, D uniform in this range instead of ``num_planes`` (networks that take any D: a plane
    # index then carries no depth prior); validation keeps ``num_planes``
    plane_range: tuple[int, int] | None = None
    min_neighbors: int = 1
    max_neighbors: int = 4
    min_valid: float = 0.8  # reject crops with less valid GT than this
    max_disp_mean: float = 1.2  # max disparity = image max GT disparity x N(mean, std) ...
    max_disp_std: float = 0.2
    max_disp_clip: tuple[float, float] = (0.8, 2.0)  # ... with the factor clipped to this range
    max_disp_quantile: float = 1.0  # 1.0 = the maximum (paper); < 1 is robust to GT outliers
    # With this probability the factor is instead log-uniform in ``max_disp_wide``: a range fixed by the
    # user (``--min-depth``, ``--max-disparity``) leaves the scene in the lowest planes, which the paper
    # rule (nearest point near the last plane) never shows the network.
    max_disp_wide_prob: float = 0.0
    max_disp_wide: tuple[float, float] = (1.0, 10.0)
    image_size: tuple[int, int] | None = None  # (H, W) every frame is resized to (None: native)
    photometric: bool = True
    aug_gain: tuple[float, float] = (0.7, 1.35)  # exposure factor per view
    aug_channel: float = 0.08  # std of the per-channel (white balance) factor
    aug_gamma: tuple[float, float] = (0.8, 1.25)
    aug_offset: float = 0.04  # max |brightness offset| in [0, 1] units
    aug_noise: float = 0.02  # max std of Gaussian noise in [0, 1] units
    aug_blur: float = 0.15  # probability of a Gaussian blur (sigma 0.3 .. 1.0 px)
    max_tries: int = 60
    # Sources with an inference-like selection (posed-rgbd): neighbours ranked by overlap as ``select``
    # ranks by shared points, the range by the sparse-point rule on ``select_points`` GT points, or --
    # with ``fixed_range_prob`` -- a user-fixed max disparity, log-uniform in ``fixed_range`` (1 / m).
    select_points: int = 1000
    select_min_overlap: float = 0.3  # share of the reference's points a neighbour must see
    select_min_baseline: float = 0.01  # camera distance / median depth below which a frame adds nothing
    select_pool: int = 2  # draw N neighbours from the best N + select_pool
    fixed_range_prob: float = 0.3
    fixed_range: tuple[float, float] = (0.5, 4.0)


@dataclass(frozen=True)
class SynthOptions:
    """The streaming synthetic generator (:func:`evaluation.synthetic.make_scene` plus re-renders)."""

    size: tuple[int, int] = (240, 320)  # (H, W) rendered
    views: tuple[int, int] = (4, 8)  # views on the scene's camera arc
    extra_views: tuple[int, int] = (2, 5)  # extra views from jittered poses (forward motion, zoom ...)
    spread_deg: tuple[float, float] = (4.0, 60.0)  # total angular spread of the arc
    jitter: float = 0.12  # max translation of an extra view, as a fraction of the median depth
    rotate_deg: float = 6.0  # max rotation of an extra view
    zoom: tuple[float, float] = (0.8, 1.25)  # focal length factor of an extra view
    room_prob: float = 0.35
    photo_prob: float = 0.6  # photographic texture mosaic instead of the procedural tile
    mix_prob: float = 0.3  # of those: blended with the procedural tile
    pattern_prob: float = 0.15  # per mosaic cell: a repetitive grating / checker instead of a photo
    low_contrast_prob: float = 0.15  # weak texture: contrast x 0.15 .. 0.5
    plain_prob: float = 0.0  # per object: untextured (smooth shading only), like a white wall or a table top
    supersample: int = 2
    reuse: int = 4  # consecutive batches cut from one scene (per loader worker)
    textures: str | None = None  # a folder of the user's photos, added to scikit-image's samples


# --------------------------------------------------------------------------------------------------
# Frames and sequences
# --------------------------------------------------------------------------------------------------
@dataclass
class Frame:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    camera: Camera
    disparity: np.ndarray  # (H, W) float32 inverse depth, 0 = at infinity (or invalid)
    valid: np.ndarray  # (H, W) bool


def depth_to_disparity(depth: np.ndarray, zero_is_sky: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(disparity, valid) of a z-depth map. ``+inf`` is a valid point at infinity (disparity 0); NaN,
    negatives and 0 are invalid -- unless ``zero_is_sky`` (the synthetic renderer's convention)."""
    d = np.asarray(depth, np.float64)
    valid = (d >= 0) & ~np.isnan(d) if zero_is_sky else (d > 0) & ~np.isnan(d)
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = np.where(valid & (d > 0) & np.isfinite(d), 1.0 / d, 0.0)
    return disp.astype(np.float32), valid


def resize_frame(frame: Frame, size: tuple[int, int] | None) -> Frame:
    """Resize to (H, W): image INTER_AREA (LINEAR when enlarging), GT nearest (no mixed depths)."""
    if size is None or tuple(frame.image.shape[:2]) == tuple(size):
        return frame
    H, W = size
    h, w = frame.image.shape[:2]
    interp = cv2.INTER_AREA if h * w > H * W else cv2.INTER_LINEAR
    img = cv2.resize(frame.image, (W, H), interpolation=interp)
    disp = cv2.resize(frame.disparity, (W, H), interpolation=cv2.INTER_NEAREST)
    valid = cv2.resize(frame.valid.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST) > 0
    return Frame(img, frame.camera.resized(W, H), disp, valid)


class FrameSequence:
    """Cameras of every frame (for neighbour selection) and lazily loaded, cached frames."""

    def __init__(
        self,
        name: str,
        cameras: Sequence[Camera],
        load: Callable[[int], Frame],
        max_cached: int = 16,
        selector: InferenceSelector | None = None,
    ) -> None:
        self.name = name
        self.cameras = list(cameras)
        self._load = load
        self._cache: OrderedDict[int, Frame] = OrderedDict()
        self._max = max_cached
        self.selector = selector

    def __len__(self) -> int:
        return len(self.cameras)

    def frame(self, i: int) -> Frame:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        f = self._load(i)
        self._cache[i] = f
        while len(self._cache) > self._max:
            self._cache.popitem(last=False)
        return f


class InferenceSelector:
    """Neighbours and disparity range for a training sample by the rules ``select`` applies at inference.

    * Neighbours: ``select`` ranks views by the sparse points they share with the reference; here
      ``select_points`` valid GT points of the reference stand in for its sparse points, and a frame
      "shares" those that project inside it in front of it. Frames seeing less than
      ``select_min_overlap`` of them, or closer to the reference than ``select_min_baseline`` x the median
      depth (no parallax), are dropped; the rest are ranked by the share, most first.
    * Range: with probability ``fixed_range_prob`` a user-fixed ``--max-disparity`` (log-uniform in
      ``fixed_range``; metric data: 1 / metres); otherwise the sparse-point rule of
      :func:`deepmvs_cli.sfm.select.max_disparity_from_depths` on the GT points that project into at
      least one chosen neighbour (SfM points are seen by two views or more).
    """

    def __init__(self, cameras: Sequence[Camera], opt: SampleOptions, seed: int = 0) -> None:
        self.cameras = list(cameras)
        self.opt = opt
        self.seed = seed
        self._points: dict[int, np.ndarray] = {}
        self._ranked: dict[int, list[int]] = {}

    def points(self, r: int, frame: Frame) -> np.ndarray:
        """(P, 3) world points of a fixed random subset of the reference's valid GT pixels (finite depth)."""
        if r not in self._points:
            ok = frame.valid & (frame.disparity > 0)
            vy, vx = np.nonzero(ok)
            rng = np.random.default_rng([self.seed, r, 17])
            k = min(len(vy), self.opt.select_points)
            idx = rng.choice(len(vy), size=k, replace=False) if k else np.zeros(0, np.int64)
            uv = np.stack([vx[idx], vy[idx]], 1).astype(np.float64)
            z = 1.0 / frame.disparity[vy[idx], vx[idx]].astype(np.float64)
            self._points[r] = frame.camera.unproject(uv, z) if k else np.zeros((0, 3))
        return self._points[r]

    def neighbors(self, r: int, frame: Frame) -> list[int]:
        if r not in self._ranked:
            pts = self.points(r, frame)
            ranked: list[tuple[float, int]] = []
            if len(pts) >= 10:
                rc = self.cameras[r]
                depth = float(np.median(rc.to_cam(pts)[:, 2]))
                for i, c in enumerate(self.cameras):
                    if i == r or np.linalg.norm(c.center - rc.center) < self.opt.select_min_baseline * depth:
                        continue
                    share = float(c.sees(pts).mean())
                    if share >= self.opt.select_min_overlap:
                        ranked.append((-share, i))
            self._ranked[r] = [i for _, i in sorted(ranked)]
        return self._ranked[r]

    def max_disparity(
        self, r: int, frame: Frame, nbr_idx: Sequence[int], rng: np.random.Generator
    ) -> float | None:
        o = self.opt
        if o.fixed_range_prob > 0 and rng.random() < o.fixed_range_prob:
            lo, hi = np.log(o.fixed_range[0]), np.log(o.fixed_range[1])
            return float(np.exp(rng.uniform(lo, hi)))
        pts = self.points(r, frame)
        seen = np.zeros(len(pts), bool)
        for i in nbr_idx:
            seen |= self.cameras[i].sees(pts)
        if seen.sum() < SelectOptions.min_points:
            return None
        sel = SelectOptions()
        return max_disparity_from_depths(frame.camera.to_cam(pts[seen])[:, 2], sel.quantile, sel.stretch)


def fit_camera(camera: Camera, size: tuple[int, int]) -> tuple[Camera, tuple[int, int], tuple[int, int]]:
    """The camera of an image scaled to cover (H, W) (aspect kept) and centre-cropped to it; also the
    scaled (h, w) and the crop's (x0, y0). Array-index convention."""
    H, W = size
    h, w = camera.height, camera.width
    s = max(H / h, W / w)
    sw, sh = max(W, round(w * s)), max(H, round(h * s))
    x0, y0 = (sw - W) // 2, (sh - H) // 2
    K = camera.resized(sw, sh).K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    return Camera(K, camera.cam_from_world, W, H), (sh, sw), (x0, y0)


def fit_frame(frame: Frame, size: tuple[int, int]) -> Frame:
    """:func:`fit_camera` for a whole frame: the image INTER_AREA (LINEAR when enlarging), the GT nearest."""
    H, W = size
    cam, scaled, (x0, y0) = fit_camera(frame.camera, size)
    f = resize_frame(frame, scaled)
    return Frame(
        np.ascontiguousarray(f.image[y0 : y0 + H, x0 : x0 + W]),
        cam,
        np.ascontiguousarray(f.disparity[y0 : y0 + H, x0 : x0 + W]),
        np.ascontiguousarray(f.valid[y0 : y0 + H, x0 : x0 + W]),
    )


# --------------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------------
def visible_neighbors(cameras: Sequence[Camera], ref: int, u: float, v: float, disparity: float) -> list[int]:
    """Frames other than ``ref`` in which the point of reference pixel (u, v) at ``disparity`` (0: the
    point at infinity along the ray) projects inside the image with z > 0."""
    rc = cameras[ref]
    ray = np.linalg.inv(rc.K) @ np.array([u, v, 1.0])
    out = []
    for i, c in enumerate(cameras):
        if i == ref:
            continue
        R, t = c.relative_to(rc)
        x = R @ ray + (t * disparity)  # homogeneous: [ray / d, 1] scaled by d
        if x[2] <= 1e-12:
            continue
        p = c.K @ (x / x[2])
        if 0 <= p[0] <= c.width - 1 and 0 <= p[1] <= c.height - 1:
            out.append(i)
    return out


def crop_homographies(
    ref: Camera, nbr: Camera, max_disparity: float, num_planes: int, x0: int, y0: int
) -> np.ndarray:
    """(D, 3, 3) homographies mapping crop pixels (crop origin at reference pixel (x0, y0)) to
    neighbour pixels, array-index convention."""
    T = np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    return sweep_homographies(ref, nbr, plane_disparities(max_disparity, num_planes)) @ T


def photometric(image: np.ndarray, rng: np.random.Generator, opt: SampleOptions) -> np.ndarray:
    """Per-view exposure / white balance / gamma / offset / blur / noise. uint8 -> float32 in [0, 1]."""
    x = image.astype(np.float32)
    x *= np.float32(1.0 / 255.0)
    if not opt.photometric:
        return x
    gamma = np.exp(rng.uniform(np.log(opt.aug_gamma[0]), np.log(opt.aug_gamma[1])))
    np.power(x, np.float32(gamma), out=x)
    gain = rng.uniform(*opt.aug_gain) * np.clip(rng.normal(1.0, opt.aug_channel, 3), 0.7, 1.3)
    x *= gain.astype(np.float32)
    x += np.float32(rng.uniform(-opt.aug_offset, opt.aug_offset))
    if rng.random() < opt.aug_blur:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.0)))
    sigma = rng.uniform(0.0, opt.aug_noise)
    if sigma > 0:
        noise = rng.standard_normal(x.shape, dtype=np.float32)
        noise *= np.float32(sigma)
        x += noise
    return np.clip(x, 0.0, 1.0, out=x)


def _to_tensor(x01: np.ndarray) -> torch.Tensor:
    """(H, W, 3) float32 in [0, 1] -> (3, H, W) in [-0.5, 0.5] (modifies ``x01``)."""
    x01 -= np.float32(0.5)
    return torch.from_numpy(np.ascontiguousarray(x01.transpose(2, 0, 1)))


def draw_sample(
    seq: FrameSequence, num_neighbors: int, rng: np.random.Generator, opt: SampleOptions
) -> dict[str, torch.Tensor] | None:
    """One training sample from ``seq`` with exactly ``num_neighbors`` neighbours (None if no valid
    crop with enough visible neighbours was found in ``opt.max_tries`` tries)."""
    h, w = opt.patch
    if len(seq) < num_neighbors + 1:
        return None
    for _ in range(opt.max_tries):
        r = int(rng.integers(len(seq)))
        fr = seq.frame(r)
        H, W = fr.valid.shape
        if h > H or w > W:
            raise InputError(
                f"{seq.name}: frame {r} is {W}x{H}, smaller than the {w}x{h} patch; "
                "use a smaller patch or a larger image size"
            )
        y0, x0 = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
        vc = fr.valid[y0 : y0 + h, x0 : x0 + w]
        if vc.mean() < opt.min_valid:
            continue
        vy, vx = np.nonzero(vc)
        k = int(rng.integers(len(vy)))
        py, px = int(vy[k]) + y0, int(vx[k]) + x0
        if seq.selector is not None:  # inference's rules: ranked neighbours, sparse-point / fixed range
            ranked = seq.selector.neighbors(r, fr)
            if len(ranked) < num_neighbors:
                continue
            pool = ranked[: num_neighbors + opt.select_pool]
            nbr_idx = [int(i) for i in rng.choice(pool, size=num_neighbors, replace=False)]
            got = seq.selector.max_disparity(r, fr, nbr_idx, rng)
            if got is None:
                continue
            max_disp = got
        else:
            cands = visible_neighbors(seq.cameras, r, px, py, float(fr.disparity[py, px]))
            if len(cands) < num_neighbors:
                continue
            gt = fr.disparity[fr.valid]
            top = float(gt.max() if opt.max_disp_quantile >= 1 else np.quantile(gt, opt.max_disp_quantile))
            if not top > 0:
                continue  # everything at infinity: no range to learn
            if opt.max_disp_wide_prob > 0 and rng.random() < opt.max_disp_wide_prob:
                lo, hi = np.log(opt.max_disp_wide[0]), np.log(opt.max_disp_wide[1])
                factor = float(np.exp(rng.uniform(lo, hi)))
            else:
                factor = float(np.clip(rng.normal(opt.max_disp_mean, opt.max_disp_std), *opt.max_disp_clip))
            max_disp = top * factor
            nbr_idx = [int(i) for i in rng.choice(cands, size=num_neighbors, replace=False)]
        nbr_frames = [seq.frame(i) for i in nbr_idx]
        shapes = {f.image.shape for f in nbr_frames}
        if len(shapes) > 1:
            raise InputError(
                f"{seq.name}: frames of different sizes {sorted(shapes)}; set an image size to resize them"
            )
        dc = fr.disparity[y0 : y0 + h, x0 : x0 + w]
        label = np.where(vc, disparity_to_label(dc, max_disp, opt.num_planes), -1)
        hom = np.stack(
            [crop_homographies(fr.camera, f.camera, max_disp, opt.num_planes, x0, y0) for f in nbr_frames]
        )
        ref_full = _to_tensor(photometric(fr.image, rng, opt))
        return {
            "ref": ref_full[:, y0 : y0 + h, x0 : x0 + w].clone(),
            "ref_full": ref_full,
            "crop_offset": torch.tensor([y0, x0], dtype=torch.int64),
            "nbrs": torch.stack([_to_tensor(photometric(f.image, rng, opt)) for f in nbr_frames]),
            "homographies": torch.from_numpy(hom.astype(np.float32)),
            "label": torch.from_numpy(label.astype(np.int64)),
            "disparity": torch.from_numpy(np.where(vc, dc, 0.0).astype(np.float32)),
            "valid": torch.from_numpy(vc.copy()),
            "max_disparity": torch.tensor(max_disp, dtype=torch.float32),
            "ref_index": torch.tensor(r, dtype=torch.int64),
            "nbr_index": torch.tensor(nbr_idx, dtype=torch.int64),
        }
    return None


def collate(samples: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack samples (same N and image sizes) into a batch with a leading B dimension."""
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


# --------------------------------------------------------------------------------------------------
# Sources
# --------------------------------------------------------------------------------------------------
class Source:
    """A set of sequences. ``key(block, rng)`` names the sequence a sample is cut from (synthetic
    sources: one scene per block of batches; file sources: a random sequence per sample) and
    ``sequence(key)`` builds it (deterministically)."""

    name = "source"
    cache_size = 8

    def key(self, block: int, rng: np.random.Generator, attempt: int = 0) -> Any:
        raise NotImplementedError

    def sequence(self, key: Any) -> FrameSequence:
        raise NotImplementedError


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


# --- synthetic ------------------------------------------------------------------------------------
_PHOTO_CACHE: dict[str, list[np.ndarray]] = {}
_SKIP_PHOTOS = {"page.png"}  # libpng warns about its colour profile on every read


def photo_textures(folder: str | None = None, max_side: int = 1024) -> list[np.ndarray]:
    """RGB uint8 photographs for textures: the sample images shipped in scikit-image's
    ``skimage/data`` (read directly with OpenCV; not imported) plus every image in ``folder``."""
    key = str(folder)
    if key in _PHOTO_CACHE:
        return _PHOTO_CACHE[key]
    paths: list[Path] = []
    import importlib.util

    spec = importlib.util.find_spec("skimage")
    if spec is not None and spec.origin:
        d = Path(spec.origin).parent / "data"
        if d.is_dir():
            paths += sorted(p for p in d.iterdir() if p.suffix.lower() in (".png", ".jpg"))
    if folder:
        f = Path(folder)
        if not f.is_dir():
            raise InputError(f"--textures {folder}: not a folder")
        paths += sorted(p for p in f.rglob("*") if p.suffix.lower() in _IMAGE_EXT)
    out = []
    for p in paths:
        if p.parent.name == "data" and p.name in _SKIP_PHOTOS:
            continue
        img = try_read_rgb(p)
        if img is None or min(img.shape[:2]) < 64:
            continue
        s = max_side / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        if float(img.std()) < 8.0:  # nearly flat images teach nothing
            continue
        out.append(img)
    _PHOTO_CACHE[key] = out
    return out


def _pattern(rng: np.random.Generator, n: int) -> np.ndarray:
    """A repetitive (n, n, 3) uint8 grating or checkerboard in two random colours."""
    v, u = np.mgrid[0:n, 0:n].astype(np.float32)
    a = rng.uniform(0, np.pi)
    period = rng.uniform(6, 60)
    if rng.random() < 0.5:
        s = np.sin((u * np.cos(a) + v * np.sin(a)) * (2 * np.pi / period)) > 0
    else:
        s = (np.floor(u / period) + np.floor(v / period)) % 2 > 0
    c0, c1 = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
    return np.where(s[..., None], c0, c1).astype(np.uint8)


def texture_tile(
    rng: np.random.Generator, procedural: np.ndarray, photos: list[np.ndarray], opt: SynthOptions
) -> np.ndarray:
    """A texture tile like the renderer's (square uint8 RGB, periodic by wrap-around): the procedural
    tile, or a mosaic of random photo crops (some cells repetitive patterns), possibly blended with the
    procedural tile, possibly with a weak contrast."""
    size = procedural.shape[0]
    tile = procedural
    if photos and rng.random() < opt.photo_prob:
        g = int(rng.choice([1, 2, 4], p=[0.2, 0.5, 0.3]))
        cell = size // g
        mosaic = np.empty((g * cell, g * cell, 3), np.uint8)
        for i in range(g):
            for j in range(g):
                if rng.random() < opt.pattern_prob:
                    patch = _pattern(rng, cell)
                else:
                    p = photos[int(rng.integers(len(photos)))]
                    side = int(min(p.shape[:2]) * rng.uniform(0.35, 1.0))
                    y, x = (
                        int(rng.integers(0, p.shape[0] - side + 1)),
                        int(rng.integers(0, p.shape[1] - side + 1)),
                    )
                    patch = np.rot90(p[y : y + side, x : x + side], int(rng.integers(4)))
                    if rng.random() < 0.5:
                        patch = patch[:, ::-1]
                    patch = cv2.resize(
                        np.ascontiguousarray(patch), (cell, cell), interpolation=cv2.INTER_LINEAR
                    )
                mosaic[i * cell : (i + 1) * cell, j * cell : (j + 1) * cell] = patch
        if mosaic.shape[0] != size:
            mosaic = cv2.resize(mosaic, (size, size), interpolation=cv2.INTER_LINEAR)
        if rng.random() < opt.mix_prob:
            a = float(rng.uniform(0.3, 0.7))
            mosaic = cv2.addWeighted(mosaic, a, procedural, 1.0 - a, 0.0)
        tile = mosaic
    if rng.random() < opt.low_contrast_prob:
        c = float(rng.uniform(0.15, 0.5))
        m = tile.reshape(-1, 3).mean(0)
        tile = np.clip(m + (tile.astype(np.float32) - m) * c, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(tile)


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0, max_deg))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx


def synth_sequence(
    scene_seed: int, opt: SynthOptions, photos: list[np.ndarray] | None = None
) -> FrameSequence:
    """A synthetic sequence: :func:`make_scene` (its camera arc, rendered tiny only to get the
    cameras and depths), a texture swapped in (:func:`texture_tile`), extra cameras jittered from the
    arc (sideways, forward / backward, rotation, zoom); frames are rendered lazily at ``opt.size``.
    Sky is depth 0 in the renderer, i.e. valid disparity 0."""
    from ..evaluation.synthetic import make_scene

    rng = np.random.default_rng([scene_seed, 7])
    kind = "room" if rng.random() < opt.room_prob else "outdoor"
    H, W = opt.size
    n_arc = int(rng.integers(opt.views[0], opt.views[1] + 1))
    sw = 32
    sh = max(8, int(round(sw * H / W)))
    scene = make_scene(
        seed=int(scene_seed),
        num_views=n_arc,
        width=sw,
        height=sh,
        kind=kind,
        baseline=float(rng.uniform(*opt.spread_deg)),
        supersample=1,
    )
    ren = scene.renderer
    ren.supersample = int(opt.supersample)
    ren.tile = texture_tile(
        rng, ren.tile, photos if photos is not None else photo_textures(opt.textures), opt
    )
    if opt.plain_prob > 0:
        # textureless surfaces at finite depth, so that "no texture" does not mean "sky"; a separate
        # stream keeps every other draw of the scene unchanged
        prng = np.random.default_rng([scene_seed, 11])
        n = len(ren.textured) - 1  # the last entry is the sky
        ren.textured[:n] &= prng.random(n) >= opt.plain_prob
    cams = [v.camera.resized(W, H) for v in scene.views]
    for _ in range(int(rng.integers(opt.extra_views[0], opt.extra_views[1] + 1))):
        b = int(rng.integers(n_arc))
        base, dsmall = cams[b], scene.views[b].depth
        pos = dsmall[dsmall > 0]
        med = float(np.median(pos)) if len(pos) else 5.0
        near = float(np.quantile(pos, 0.05)) if len(pos) else med
        R = base.R
        side = med * opt.jitter * (rng.uniform(-1, 1) * R[0] + 0.5 * rng.uniform(-1, 1) * R[1])
        reach = 2.0 * opt.jitter * med  # forward never closer than 70 % of the near depth
        move = side + R[2] * rng.uniform(-reach, min(reach, 0.3 * near))
        Rn = _small_rotation(rng, opt.rotate_deg) @ R
        C = base.center + move
        K = base.K.copy()
        z = rng.uniform(*opt.zoom)
        K[0, 0] *= z
        K[1, 1] *= z
        cams.append(Camera(K, np.concatenate([Rn, (-Rn @ C)[:, None]], axis=1), W, H))

    def load(k: int) -> Frame:
        img, depth = ren.render(cams[k])
        disp, valid = depth_to_disparity(depth, zero_is_sky=True)
        return Frame(img, cams[k], disp, valid)

    return FrameSequence(f"synth:{kind}:{scene_seed}", cams, load, max_cached=len(cams))


class SynthSource(Source):
    """The procedural generator, streaming: one new scene per block of batches (scene seeds < 2**31,
    derived from the stream seed and the block; validation uses :data:`VAL_SEED_BASE` + i)."""

    name = "synth"
    cache_size = 2

    def __init__(self, options: SynthOptions = SynthOptions(), seed: int = 0) -> None:
        self.options = options
        self.seed = int(seed)

    def key(self, block: int, rng: np.random.Generator, attempt: int = 0) -> Any:
        return int(np.random.SeedSequence([self.seed, block, 11, attempt]).generate_state(1)[0] >> 1)

    def sequence(self, key: Any) -> FrameSequence:
        return synth_sequence(int(key), self.options)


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


# --------------------------------------------------------------------------------------------------
# The stream
# --------------------------------------------------------------------------------------------------
class TrainStream(IterableDataset):
    """Endless stream of training batches (dicts of tensors with a leading batch dimension).

    Batch ``p`` (0-based position in the stream) is a pure function of (``seed``, p, the loader's
    worker count): all its samples share N (uniform in [min_neighbors, max_neighbors]) and a source;
    with W workers, worker lane ``p % W`` cuts ``reuse`` consecutive batches of its lane from one
    synthetic scene. ``start`` skips the first batches without computing them (resume).
    """

    def __init__(
        self,
        sources: Sequence[Source],
        options: SampleOptions,
        batch_size: int,
        seed: int = 0,
        start: int = 0,
        reuse: int = 4,
        weights: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        if not sources:
            raise InputError("no training data source")
        self.sources = list(sources)
        self.options = options
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.start = int(start)
        self.reuse = max(1, int(reuse))
        w = np.ones(len(self.sources)) if weights is None else np.asarray(weights, np.float64)
        self.weights = w / w.sum()
        self._caches: list[OrderedDict[Any, FrameSequence]] = [OrderedDict() for _ in self.sources]

    def _sequence(self, si: int, key: Any) -> FrameSequence:
        cache = self._caches[si]
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        seq = self.sources[si].sequence(key)
        cache[key] = seq
        while len(cache) > self.sources[si].cache_size:
            cache.popitem(last=False)
        return seq

    def batch(self, position: int, num_workers: int = 1) -> dict[str, torch.Tensor]:
        """The batch at ``position`` of a stream read by ``num_workers`` loader workers."""
        nw = max(1, num_workers)
        lane, count = position % nw, position // nw
        block = lane + nw * (count // self.reuse)
        rng = np.random.default_rng([self.seed, position, 3])
        si = int(rng.choice(len(self.sources), p=self.weights))
        src = self.sources[si]
        n = int(rng.integers(self.options.min_neighbors, self.options.max_neighbors + 1))
        opt = self.options
        if opt.plane_range is not None:
            opt = replace(opt, num_planes=int(rng.integers(opt.plane_range[0], opt.plane_range[1] + 1)))
        samples: list[dict[str, torch.Tensor]] = []
        failures = 0
        while len(samples) < self.batch_size:
            key = src.key(block, rng, failures)
            s = draw_sample(self._sequence(si, key), n, rng, opt)
            if s is None:
                failures += 1
                if failures > 50:
                    raise InputError(
                        f"{src.name}: no crop with {self.options.min_valid:.0%} valid GT and {n} neighbours "
                        "seeing it after 50 sequences; check the data or lower the neighbour count"
                    )
                continue
            samples.append(s)
        return collate(samples)

    def __iter__(self):  # noqa: ANN204
        info = get_worker_info()
        w, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        if info is not None:
            cv2.setNumThreads(1)
        i = w
        while True:
            yield self.batch(self.start + i, nw)
            i += nw


def holdout_batches(
    root: Path,
    sequence: str,
    options: SampleOptions,
    count: int,
    patch: tuple[int, int] | None = None,
    seed: int = 0,
) -> list[dict[str, torch.Tensor]]:
    """``count`` fixed single-sample batches from the posed-rgbd ``sequence`` under ``root`` (held out of
    training): no photometric augmentation, the sparse-point range rule only, N cycling through the
    neighbour range."""
    import dataclasses

    opt = dataclasses.replace(
        options, patch=tuple(patch) if patch else options.patch, photometric=False, fixed_range_prob=0.0
    )
    source = PosedRGBDSource(root, opt.image_size, opt, only=[sequence], seed=seed)
    seq = source.sequence(0)
    span = options.max_neighbors - options.min_neighbors + 1
    out = []
    for i in range(count):
        rng = np.random.default_rng([VAL_SEED_BASE, 7, i])
        s = draw_sample(seq, options.min_neighbors + i % span, rng, opt)
        if s is not None:
            out.append(collate([s]))
    if not out:
        raise InputError(f"{root / sequence}: no held-out validation sample could be cut (too little GT?)")
    return out


def validation_batches(
    options: SampleOptions, synth: SynthOptions, count: int, patch: tuple[int, int] | None = None
) -> list[dict[str, torch.Tensor]]:
    """``count`` fixed single-sample validation batches from synthetic scenes with seeds
    ``VAL_SEED_BASE + i`` (never used for training), no photometric augmentation, max disparity
    factor fixed at its mean, N cycling through [min_neighbors, max_neighbors]."""
    import dataclasses

    opt = dataclasses.replace(
        options,
        patch=tuple(patch) if patch else options.patch,
        photometric=False,
        max_disp_std=0.0,
    )
    out = []
    span = options.max_neighbors - options.min_neighbors + 1
    for i in range(count):
        rng = np.random.default_rng([VAL_SEED_BASE, i])
        n = options.min_neighbors + i % span
        for attempt in range(20):
            seq = synth_sequence(VAL_SEED_BASE + i + attempt * 1000, synth)
            s = draw_sample(seq, n, rng, opt)
            if s is not None:
                out.append(collate([s]))
                break
        else:
            raise InputError("could not build a validation sample; the validation patch may be too large")
    return out
