"""One training sample from a sequence of frames, the same way for every source (see
:mod:`deepmvs_cli.learning.sources` for the steps and the sample's tensors): frames, crops, neighbours,
plane homographies, photometric augmentation, collate."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from ..core.camera import Camera
from ..core.errors import InputError
from ..core.settings import SelectOptions
from ..mvs.sweep import disparity_to_label, plane_disparities, sweep_homographies
from ..sfm.select import max_disparity_from_depths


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
    # posed-rgbd sequences drawn in proportion to their frame counts ("frames", as the original) or to
    # its square root ("sqrt": one long sequence does not dominate a set of few scenes)
    sequence_weighting: str = "frames"
    min_neighbors: int = 1
    max_neighbors: int = 4
    min_valid: float = 0.8  # reject crops with less valid GT than this
    # where crops are cut: "uniform" (every position alike: a frame's outermost rows and columns are
    # then covered up to h x less often than its interior) or "cover" (see :func:`crop_origin`)
    crop_position: str = "uniform"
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
    # with this probability draw them from every frame that passes select's overlap rule instead: more
    # pixels whose true point is outside the neighbours' view (on ScanNet most gross errors are there)
    select_wide_prob: float = 0.0
    fixed_range_prob: float = 0.3
    fixed_range: tuple[float, float] = (0.5, 4.0)
    # with this probability the whole sample is mirrored left-right (every view, the labels and the
    # homographies): the geometry of a mirrored world, as consistent as the original; more variety
    # from few real scenes. Drawn last, so a mirrored sample is exactly the flip of the plain one.
    mirror_prob: float = 0.0
    # with this probability a smooth shading field darkens parts of the scene (down to a factor drawn
    # in ``aug_shade_min``) before the other augmentations, so the noise then lies on dark regions as a
    # camera's does in shadow; drawn on the reference and carried into each neighbour through the
    # homography of the crop's median label plane (the same surfaces shaded in every view, as a shadow)
    aug_shade_prob: float = 0.0
    aug_shade_min: tuple[float, float] = (0.12, 0.5)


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


def shade_field(shape: tuple[int, int], rng: np.random.Generator, opt: SampleOptions) -> np.ndarray:
    """(H, W) float32 in [m, 1]: a smooth random shading (a 3 x 4 grid of Gaussian draws, upsampled
    bicubically), scaled so that its darkest point is the factor m drawn in ``aug_shade_min``."""
    H, W = shape
    g = rng.standard_normal((3, 4)).astype(np.float32)
    f = cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC)
    lo, hi = float(f.min()), float(f.max())
    m = float(rng.uniform(*opt.aug_shade_min))
    t = (f - lo) / max(hi - lo, 1e-6)  # 0 at the darkest point, 1 at the brightest
    return np.exp(np.float32(np.log(m)) * (1.0 - t)).astype(np.float32)


def photometric(
    image: np.ndarray, rng: np.random.Generator, opt: SampleOptions, shade: np.ndarray | None = None
) -> np.ndarray:
    """Per-view shading (``shade``, (H, W) factors) / exposure / white balance / gamma / offset / blur /
    noise. uint8 -> float32 in [0, 1]."""
    x = image.astype(np.float32)
    x *= np.float32(1.0 / 255.0)
    if not opt.photometric:
        return x
    if shade is not None:
        x *= shade[..., None]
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


def crop_origin(rng: np.random.Generator, size: int, patch: int, mode: str = "uniform") -> int:
    """First row (or column) of a ``patch``-long crop of a ``size``-long frame axis.

    ``uniform``: every origin alike, so the frame's first and last rows are inside a crop only when
    the crop touches that border (1 / (size - patch + 1) of the draws, against patch / (size - patch
    + 1) for an interior row: 96x less for 96-pixel crops of 480 rows). ``cover``: an origin uniform
    in [-patch + 1, size - 1], clipped to the frame, so the border rows are covered as often as an
    interior row (rows within a patch of the border up to twice as often). The frame's borders are
    where a neighbour's view ends at near planes (ScanNet's and kinect_ch5's gross errors lie in bands
    along them, docs/benchmarks.md); uniform crops almost never showed them to the network."""
    if mode == "uniform":
        return int(rng.integers(0, size - patch + 1))
    if mode == "cover":
        return int(np.clip(rng.integers(-patch + 1, size), 0, size - patch))
    raise InputError(f"crop_position must be 'uniform' or 'cover', not {mode!r}")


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
        y0, x0 = crop_origin(rng, H, h, opt.crop_position), crop_origin(rng, W, w, opt.crop_position)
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
            wide = opt.select_wide_prob > 0 and rng.random() < opt.select_wide_prob
            pool = ranked if wide else ranked[: num_neighbors + opt.select_pool]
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
        shades: list[np.ndarray | None] = [None] * (1 + len(nbr_frames))
        if opt.photometric and opt.aug_shade_prob > 0 and rng.random() < opt.aug_shade_prob:
            shades = _shades(fr, nbr_frames, hom, label, x0, y0, rng, opt)
        ref_full = _to_tensor(photometric(fr.image, rng, opt, shades[0]))
        sample = {
            "ref": ref_full[:, y0 : y0 + h, x0 : x0 + w].clone(),
            "ref_full": ref_full,
            "crop_offset": torch.tensor([y0, x0], dtype=torch.int64),
            "nbrs": torch.stack(
                [
                    _to_tensor(photometric(f.image, rng, opt, sh))
                    for f, sh in zip(nbr_frames, shades[1:], strict=True)
                ]
            ),
            "homographies": torch.from_numpy(hom.astype(np.float32)),
            "label": torch.from_numpy(label.astype(np.int64)),
            "disparity": torch.from_numpy(np.where(vc, dc, 0.0).astype(np.float32)),
            "valid": torch.from_numpy(vc.copy()),
            "max_disparity": torch.tensor(max_disp, dtype=torch.float32),
            "ref_index": torch.tensor(r, dtype=torch.int64),
            "nbr_index": torch.tensor(nbr_idx, dtype=torch.int64),
        }
        if opt.mirror_prob > 0 and rng.random() < opt.mirror_prob:
            sample = mirror_sample(sample)
        return sample
    return None


def _shades(
    fr: Frame,
    nbr_frames: Sequence[Frame],
    hom: np.ndarray,
    label: np.ndarray,
    x0: int,
    y0: int,
    rng: np.random.Generator,
    opt: SampleOptions,
) -> list[np.ndarray | None]:
    """The reference's :func:`shade_field` and its warps into each neighbour through the homography
    of the crop's median label plane (neighbour pixels outside the reference take its border)."""
    ref = shade_field(fr.valid.shape, rng, opt)
    labels = label[label >= 0]
    k = int(np.median(labels)) if labels.size else opt.num_planes // 2
    T_inv = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])  # full ref -> crop pixels
    out: list[np.ndarray | None] = [ref]
    for n, f in enumerate(nbr_frames):
        Hn, Wn = f.valid.shape
        M = hom[n, min(k, hom.shape[1] - 1)] @ T_inv  # full ref pixel -> neighbour pixel
        out.append(
            cv2.warpPerspective(ref, M, (Wn, Hn), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        )
    return out


def _mirror_matrix(width: int) -> np.ndarray:
    """u -> width - 1 - u in the array-index convention (pixel centres at integers); its own inverse."""
    return np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def mirror_sample(sample: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The sample of the left-right mirrored world: every image flipped, the crop's origin mirrored and
    each homography ``M_nbr @ H @ M_crop`` (crop pixel -> neighbour pixel in the flipped images)."""
    h, w = sample["label"].shape
    W = sample["ref_full"].shape[-1]
    Wn = sample["nbrs"].shape[-1]
    y0, x0 = (int(v) for v in sample["crop_offset"])
    hom = sample["homographies"].double().numpy()
    hom = _mirror_matrix(Wn) @ hom @ _mirror_matrix(w)
    out = dict(sample)
    for k in ("ref", "ref_full", "nbrs", "label", "disparity", "valid"):
        out[k] = sample[k].flip(-1).contiguous()
    out["crop_offset"] = torch.tensor([y0, W - x0 - w], dtype=torch.int64)
    out["homographies"] = torch.from_numpy(hom.astype(np.float32))
    return out


def collate(samples: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack samples (same N and image sizes) into a batch with a leading B dimension."""
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


TRAIN_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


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
