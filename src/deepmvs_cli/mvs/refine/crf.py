"""DenseCRF refinement (REFERENCE section 4) through pydensecrf2, plus a sub-plane estimate.

unary = -log_softmax(logits); one bilateral term, sxy = 80, srgb = 15, label compatibility
(i - j)^2 / (2 * 10^2), full kernel, symmetric normalisation, 5 iterations; label = argmax Q.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from ...core.settings import CRF_STRIDE, CRFOptions, DepthOptions
from .aggregate import GuidedOptions


def label_compatibility(num_labels: int, sigma: float) -> np.ndarray:
    """(D, D) float32 penalty (i - j)^2 / (2 sigma^2)."""
    i = np.arange(num_labels, dtype=np.float32)
    return ((i[:, None] - i[None, :]) ** 2 / (2.0 * sigma**2)).astype(np.float32)


class _BilateralFilter:
    """pydensecrf's permutohedral bilateral filter (symmetric normalisation) applied to two channels.

    pydensecrf exposes the filter only inside a mean-field step, so this is a 3-label CRF with zero
    unary and compatibility -1: one step turns values (x0, x1, 0) into softmax(F x0, F x1, F 0 = 0),
    and log(Q_c / Q_2) recovers F x_c exactly (x in [0, 1], so no overflow).
    """

    def __init__(self, image: np.ndarray, sxy: float, srgb: float) -> None:
        import pydensecrf.densecrf as dcrf
        from pydensecrf import eigen

        self._eigen = eigen
        h, w = image.shape[:2]
        self.n = h * w
        self.crf = dcrf.DenseCRF2D(w, h, 3)
        self.crf.setUnaryEnergy(np.zeros((3, self.n), np.float32))
        self.crf.addPairwiseBilateral(
            sxy=sxy,
            srgb=srgb,
            rgbim=np.ascontiguousarray(image, dtype=np.uint8),
            compat=-np.ones(3, np.float32),
            kernel=dcrf.KernelType.FULL_KERNEL,
            normalization=dcrf.NormalizationType.NORMALIZE_SYMMETRIC,
        )

    def __call__(self, x0: np.ndarray, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.zeros((3, self.n), np.float32)
        q[0], q[1] = x0.reshape(-1), x1.reshape(-1)
        m = self._eigen.matrixXf(q)
        self.crf.stepInference(m, self._eigen.MatrixXf(), self._eigen.MatrixXf())
        lq = np.log(np.maximum(np.array(m, dtype=np.float32), 1e-30))
        return lq[0] - lq[2], lq[1] - lq[2]


def _resize_planes(x: np.ndarray, hw: tuple[int, int], interpolation: int) -> np.ndarray:
    out = np.empty((x.shape[0], *hw), np.float32)
    for d in range(x.shape[0]):
        cv2.resize(x[d], (hw[1], hw[0]), dst=out[d], interpolation=interpolation)
    return out


def _messages(num_labels: int, options: CRFOptions) -> tuple[torch.Tensor, torch.Tensor]:
    """(D, 1, 1) alpha, beta: the message to label i is alpha_i F(1) + beta_i F(mean label)."""
    lab = torch.arange(num_labels, dtype=torch.float32)
    coef = 1.0 / (2.0 * options.compat_sigma**2)
    return (-coef * lab * lab)[:, None, None], (2.0 * coef * lab)[:, None, None]


# images under this many pixels refine on one thread: thread pools cost more than they gain there
# (160 x 120: 0.077 s on one thread, 0.132 s on two; 320 x 240: 0.189 / 0.200; 480 x 360: 0.371 / 0.305)
FUSED_SMALL = 100_000
PLANE_CHUNKS = 8  # the plane loops' fixed split (sums over planes add up in the same order on any threads)


def contiguous_chunks(n: int, parts: int) -> list[range]:
    """range(n) cut into ``parts`` contiguous chunks of near-equal size; the cuts depend on n and
    ``parts`` only (not on how many threads or workers run them)."""
    cuts = np.linspace(0, n, parts + 1).round().astype(int)
    return [range(cuts[i], cuts[i + 1]) for i in range(parts)]


def _over_planes(fn: Callable[[range], Any], num_planes: int, threads: int = 0) -> list[Any]:
    """``fn`` on :data:`PLANE_CHUNKS` contiguous chunks of range(num_planes), in order, spread over
    torch's threads (a Ray task with --ray-cpus 1 sets 1). The chunks do not depend on the thread
    count, so neither do the results (a Ray run equals the serial run bit for bit). OpenCV and numpy
    release the GIL, so the chunks overlap. ``threads``: at most this many (0: torch's count)."""
    n = max(1, min(PLANE_CHUNKS, num_planes))
    chunks = contiguous_chunks(num_planes, n)
    threads = max(1, min(threads or torch.get_num_threads(), n))
    if threads == 1:
        return [fn(c) for c in chunks]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(fn, chunks))


def _expected_label(
    low: np.ndarray,
    alpha: np.ndarray,
    beta: np.ndarray,
    f0: np.ndarray | None,
    f1: np.ndarray | None,
    buf: np.ndarray,
) -> np.ndarray:
    """sum_i i Q_i per pixel, Q = softmax_i(low_i + alpha_i f0 + beta_i f1) ((D, h, w) ``low``; no
    message when ``f0`` is None). Plane by plane (each (h, w) plane stays in cache; a softmax over
    the volume's first axis in torch costs several strided passes); ``buf`` (D, h, w) is scratch."""
    D = low.shape[0]
    x_all = low if f0 is None else buf

    def logits(ds: range) -> np.ndarray:
        m = None
        for d in ds:
            if f0 is not None:
                cv2.scaleAdd(f0, float(alpha[d]), low[d], dst=buf[d])
                cv2.scaleAdd(f1, float(beta[d]), buf[d], dst=buf[d])
            m = x_all[d].copy() if m is None else cv2.max(m, x_all[d], dst=m)
        return m

    threads = 1 if low[0].size < FUSED_SMALL else 0  # the CRF's grid: small planes, one thread
    parts = _over_planes(logits, D, threads)
    m = parts[0]
    for p in parts[1:]:
        cv2.max(m, p, dst=m)

    def moments(ds: range) -> tuple[np.ndarray, np.ndarray]:
        S = np.zeros(m.shape, np.float32)
        M = np.zeros(m.shape, np.float32)
        e = np.empty(m.shape, np.float32)
        for d in ds:
            cv2.exp(cv2.subtract(x_all[d], m, dst=e), dst=e)
            cv2.add(S, e, dst=S)
            cv2.scaleAdd(e, float(d), M, dst=M)
        return S, M

    sums = _over_planes(moments, D, threads)
    S = sum(p[0] for p in sums)
    M = sum(p[1] for p in sums)
    return M / S


def _mean_field(
    low: torch.Tensor, guide: np.ndarray, options: CRFOptions, full_width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The mean-field iterations of :func:`dense_crf_logits` on the (h, w) grid of ``low`` (the
    -unary, (D, h, w)) with the (h, w, 3) uint8 ``guide``; returns the last message's filtered
    channels (F(1), F(mean label)), each (h, w): the log-marginal of label i is
    ``low_i + alpha_i F(1) + beta_i F(mean label)`` (:func:`_messages`). ``full_width``: the
    image width the ``sxy`` of ``options`` refers to."""
    D, h, w = low.shape
    filt = _BilateralFilter(guide, options.sxy * w / full_width, options.srgb)
    al, be = (t.numpy().ravel() for t in _messages(D, options))
    scale = max(D - 1, 1)
    ones = np.ones((h, w), np.float32)
    lo = low.contiguous().numpy()
    buf = np.empty_like(lo)
    f0 = f1 = None
    for _ in range(options.iterations):
        mean_label = _expected_label(lo, al, be, f0, f1, buf) / scale  # in [0, 1]
        a, b = filt(ones, mean_label)
        f0, f1 = a.reshape(h, w), (b * scale).reshape(h, w)
    return torch.from_numpy(f0), torch.from_numpy(f1)


def dense_crf_logits(
    log_probs: torch.Tensor | np.ndarray,
    image: np.ndarray,
    options: CRFOptions = CRFOptions(),
    stride: int = 1,
) -> torch.Tensor:
    """DenseCRF mean field; returns the (D, H, W) float32 log-marginals up to a per-pixel constant.

    The model is pydensecrf's (``tests/mvs/crf_reference.py``): unary -log p (clipped to [0, 1e4]), one
    bilateral kernel, compatibility mu(i, j) = (i - j)^2 / (2 sigma^2). Because mu is quadratic, the
    message sum_j mu(i, j) F(Q_j) = (i^2 F(1) - 2 i F(sum_j j Q_j) + F(sum_j j^2 Q_j)) / (2 sigma^2),
    and the last term does not depend on i: each iteration filters one channel (the mean label) instead
    of D, with no D x D product -- the same fixed point, computed exactly.

    ``stride`` > 1 runs the iterations on a grid that many times coarser (the guide area-resized,
    sxy scaled; the filter is 80 px wide, so its messages are smooth) and applies the last message,
    upsampled bilinearly, to the full-resolution unary.
    """
    lp = torch.as_tensor(log_probs).detach().cpu().float()
    D, H, W = lp.shape
    if image.shape[:2] != (H, W):
        raise ValueError(f"guide image {image.shape[:2]} does not match the volume {(H, W)}")
    neg_u = lp.clamp(-1e4, 0.0)  # -unary, the unary clipped to [0, 1e4]
    if options.iterations == 0:
        return neg_u
    if stride > 1:
        h, w = max(1, round(H / stride)), max(1, round(W / stride))
        guide = cv2.resize(np.ascontiguousarray(image, dtype=np.uint8), (w, h), interpolation=cv2.INTER_AREA)
        low = torch.from_numpy(_resize_planes(neg_u.numpy(), (h, w), cv2.INTER_AREA))
    else:
        h, w, guide, low = H, W, image, neg_u
    f0, f1 = _mean_field(low, guide, options, W)
    if stride > 1:
        f0 = torch.from_numpy(cv2.resize(f0.numpy(), (W, H), interpolation=cv2.INTER_LINEAR))
        f1 = torch.from_numpy(cv2.resize(f1.numpy(), (W, H), interpolation=cv2.INTER_LINEAR))
    alpha, beta = _messages(D, options)
    return torch.addcmul(neg_u, alpha, f0).addcmul_(beta, f1)


def dense_crf(
    log_probs: torch.Tensor | np.ndarray,
    image: np.ndarray,
    options: CRFOptions = CRFOptions(),
    stride: int = 1,
) -> np.ndarray:
    """Run DenseCRF and return the (D, H, W) float32 marginals Q (:func:`dense_crf_logits`).

    Args:
        log_probs: (D, H, W) log-probabilities (the matcher's output; log_softmax of logits).
        image: (H, W, 3) uint8 RGB guide image.
    """
    return torch.softmax(dense_crf_logits(log_probs, image, options, stride), dim=0).numpy()


def subplane_offset(log_probs: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Parabola fit of the log-posterior around each label: an offset in [-0.5, 0.5] plane steps.

    The fit uses the labels' two neighbouring planes; where the label is not a local maximum of
    ``log_probs`` (or lies on the first/last plane) the offset is 0, so the estimate never leaves
    the plane the refinement chose by more than half a step.
    """
    D = log_probs.shape[0]
    lab = np.clip(labels, 1, D - 2)
    l0 = np.take_along_axis(log_probs, lab[None], 0)[0]
    lm = np.take_along_axis(log_probs, (lab - 1)[None], 0)[0]
    lp = np.take_along_axis(log_probs, (lab + 1)[None], 0)[0]
    return _parabola(lm, l0, lp, labels == lab)


def _parabola(lm: np.ndarray, l0: np.ndarray, lp: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """The offset of :func:`subplane_offset` from the log-posterior at label - 1, label, label + 1
    (``inside``: the label is neither the first nor the last plane)."""
    curv = lm - 2.0 * l0 + lp
    peak = (l0 >= lm) & (l0 >= lp) & (curv < -1e-6) & inside
    off = np.where(peak, 0.5 * (lm - lp) / np.where(peak, curv, -1.0), 0.0)
    return np.clip(off, -0.5, 0.5).astype(np.float32)


@dataclass
class Refined:
    """Output of :func:`refine` at the sweep resolution.

    Attributes:
        labels: (H, W) int plane index of the result.
        disparity: (H, W) float32 sub-plane disparity (inverse depth; 0 = infinity).
        disparity_label: (H, W) float32 plane-only disparity, labels * max / (D - 1).
        confidence: (H, W) float32 posterior of the chosen plane, in [0, 1].
    """

    labels: np.ndarray
    disparity: np.ndarray
    disparity_label: np.ndarray
    confidence: np.ndarray
    # (H, W) float32 sub-plane disparity the (aggregated) evidence alone picks, before the CRF fills
    # and smooths: what fusion's multi-view test gets (docs/method.md, step 8); None without a CRF
    # (it is then ``disparity``)
    unrefined: np.ndarray | None = None


# CRF_STRIDE (settings): grid of the mean-field iterations in :func:`refine` (the last message is
# applied at full resolution); 1 = pydensecrf's full-resolution inference exactly.


def refine(
    log_probs: torch.Tensor,
    image: np.ndarray,
    max_disparity: float,
    use_crf: bool = True,
    subplane: bool = True,
    options: CRFOptions = CRFOptions(),
    stride: int = CRF_STRIDE,
) -> Refined:
    """Refine (D, H, W) log-probabilities into a disparity map (DenseCRF; argmax if not ``use_crf``)."""
    lp_t = log_probs.detach().float().cpu()
    D = lp_t.shape[0]
    logits = dense_crf_logits(lp_t, image, options, stride) if use_crf else lp_t
    best, labels_t = logits.max(0)
    conf_t = 1.0 / (logits - best[None]).exp_().sum(0)  # the posterior of the chosen plane
    labels = labels_t.numpy()
    off = subplane_offset(lp_t.numpy(), labels) if subplane else None
    res = _refined(labels, off, conf_t.numpy(), max_disparity, D)
    if use_crf:
        raw = lp_t.argmax(0).numpy()
        raw_off = subplane_offset(lp_t.numpy(), raw) if subplane else None
        res.unrefined = _subplane_disparity(raw, raw_off, max_disparity, D)
    return res


def _subplane_disparity(
    labels: np.ndarray, off: np.ndarray | None, max_disparity: float, num_planes: int
) -> np.ndarray:
    """(labels + sub-plane offset) x the plane step, clipped to [0, max_disparity], float32."""
    step = max_disparity / (num_planes - 1)
    x = labels if off is None else labels + off
    return np.clip(x * step, 0.0, max_disparity).astype(np.float32)


def _refined(
    labels: np.ndarray, off: np.ndarray | None, conf: np.ndarray, max_disparity: float, num_planes: int
) -> Refined:
    step = max_disparity / (num_planes - 1)
    disp_label = (labels * step).astype(np.float32)
    disp = _subplane_disparity(labels, off, max_disparity, num_planes)
    return Refined(labels, disp, disp_label, np.clip(conf, 0.0, 1.0).astype(np.float32))


def guided_crf_refine(
    log_probs: torch.Tensor,
    image: np.ndarray,
    max_disparity: float,
    use_crf: bool = True,
    subplane: bool = True,
    options: CRFOptions = CRFOptions(),
    guided: GuidedOptions | None = None,
    crf_stride: int = CRF_STRIDE,
) -> Refined:
    """Guided aggregation + DenseCRF + sub-plane of a (D, h, w) cost given on a coarse grid, in one
    pass over the full-resolution volume (CPU).

    The same model as ``aggregate_log_probs(..., "guided")`` then :func:`refine` with the CRF on the
    (h, w) grid, computed without materialising the intermediate full-resolution volumes:

    - the guided filter's coefficients (a_d, b_d) are fitted on the grid; the aggregated plane is
      G_d = up(a_d) I + up(b_d) (bilinear ``up``, full-resolution guide I);
    - the mean field runs on the CRF's grid (``crf_stride``) from the unary -log_softmax of the
      planes a_d g + b_d (g the guide on the matching grid) area-resized there -- the generic path
      area-resizes the full-resolution unary instead, which differs at the grid's sub-pixel level
      only;
    - the log-marginal of plane d is G_d + alpha_d F0 + beta_d F1 up to a per-pixel constant (the
      log_softmax normaliser of G cancels in the argmax, the posterior and the parabola). The
      messages F0, F1 are upsampled bilinearly, as in :func:`dense_crf_logits`, and bilinear
      resizing is linear, so each full-resolution plane is ``up(a_d) I + up(b_d + alpha_d F0 +
      beta_d F1)``: two resizes and a multiply-add per plane, written once;
    - the sub-plane parabola uses G at label - 1, label, label + 1 (the log-marginal minus the
      message), as :func:`subplane_offset` on the aggregated log-probabilities does.
    """
    from .aggregate import _grey, guided_coefficients

    lp = log_probs.detach().float().cpu()
    D, h, w = lp.shape
    grey = _grey(image)
    H, W = grey.shape
    threads = 1 if H * W < FUSED_SMALL else 0
    ma = np.empty((D, h, w), np.float32)
    mb = np.empty((D, h, w), np.float32)
    crf = use_crf and options.iterations > 0
    hc, wc = (max(1, round(H / crf_stride)), max(1, round(W / crf_stride))) if crf else (h, w)
    g = cv2.resize(grey, (w, h), interpolation=cv2.INTER_AREA)
    low = np.empty((D, hc, wc), np.float32) if crf else None

    def keep(d: int, a: np.ndarray, b: np.ndarray) -> None:
        # the coefficients arrive in ma[d], mb[d]; the CRF's grid gets the aggregated plane a g + b
        if low is not None:
            gc = cv2.add(cv2.multiply(a, g), b)
            if (hc, wc) == (h, w):
                low[d] = gc
            else:
                cv2.resize(gc, (wc, hc), dst=low[d], interpolation=cv2.INTER_AREA)

    guided_coefficients(lp, grey, guided or GuidedOptions(), (h, w), keep, out=(ma, mb), threads=threads)
    unrefined = None
    if crf:
        unrefined = _unrefined_on_grid(ma, mb, g, subplane, max_disparity, (W, H))
    f0 = f1 = None
    alpha = beta = np.zeros(D, np.float32)
    F0m = F1m = np.zeros((h, w), np.float32)
    if low is not None:
        unary = torch.log_softmax(torch.from_numpy(low), dim=0).clamp_(-1e4, 0.0)
        del low
        guide = cv2.resize(
            np.ascontiguousarray(image, dtype=np.uint8), (wc, hc), interpolation=cv2.INTER_AREA
        )
        f0, f1 = _mean_field(unary, guide, options, W)
        del unary
        F0m, F1m = (
            f.numpy() if (hc, wc) == (h, w) else cv2.resize(f.numpy(), (w, h), interpolation=cv2.INTER_LINEAR)
            for f in (f0, f1)
        )
        alpha, beta = (t.numpy().ravel() for t in _messages(D, options))
    vol = np.empty((D, H, W), np.float32)

    small = D <= 256  # labels fit uint8: two byte-wide OpenCV ops per plane instead of a masked store

    def planes(ds: range) -> tuple[np.ndarray, np.ndarray]:
        a = np.empty((H, W), np.float32)
        bm = np.empty((h, w), np.float32)
        best = lab = None
        for d in ds:
            cv2.resize(ma[d], (W, H), dst=a, interpolation=cv2.INTER_LINEAR)
            # b_d + the CRF message on the grid, then up: upsampling is linear
            cv2.scaleAdd(F1m, float(beta[d]), cv2.scaleAdd(F0m, float(alpha[d]), mb[d], dst=bm), dst=bm)
            x = cv2.resize(bm, (W, H), dst=vol[d], interpolation=cv2.INTER_LINEAR)
            cv2.accumulateProduct(a, grey, x)  # x += a * grey, in one pass
            if best is None:
                best, lab = x.copy(), np.full((H, W), d, np.uint8 if small else np.int64)
            else:
                _keep_max(x, d, best, lab)
        return best, lab

    parts = _over_planes(planes, D, threads)
    best, labels = parts[0]
    for b2, l2 in parts[1:]:  # later chunks win only strictly (the first maximum, as torch.max)
        gt = b2 > best
        labels = np.where(gt, l2, labels)
        best = np.maximum(best, b2)
    labels = labels.astype(np.int64)

    def mass(ds: range) -> np.ndarray:
        S = np.zeros((H, W), np.float32)
        e = np.empty((H, W), np.float32)
        for d in ds:
            cv2.add(S, cv2.exp(cv2.subtract(vol[d], best, dst=e), dst=e), dst=S)
        return S

    conf = 1.0 / sum(_over_planes(mass, D, threads))  # the posterior of the chosen plane
    off = None
    if subplane:
        lab = np.clip(labels, 1, D - 2)
        three = [np.take_along_axis(vol, (lab + k)[None], 0)[0] for k in (-1, 0, 1)]
        if f0 is not None:  # back to the aggregated log-probabilities: minus each plane's message,
            # upsampled the way the planes got it (CRF grid -> matching grid -> full resolution)
            F0 = cv2.resize(F0m, (W, H), interpolation=cv2.INTER_LINEAR)
            F1 = cv2.resize(F1m, (W, H), interpolation=cv2.INTER_LINEAR)
            three = [
                t - (alpha[lab + k] * F0 + beta[lab + k] * F1) for t, k in zip(three, (-1, 0, 1), strict=True)
            ]
        off = _parabola(*three, labels == lab)
    res = _refined(labels, off, conf, max_disparity, D)
    res.unrefined = unrefined
    return res


def _unrefined_on_grid(
    ma: np.ndarray, mb: np.ndarray, g: np.ndarray, subplane: bool, max_disparity: float, size: tuple[int, int]
) -> np.ndarray:
    """The guided-aggregated evidence's own answer (argmax of the planes a_d g + b_d, the sub-plane
    parabola through them) on the matching grid, where the cost was computed, then nearest-upsampled
    to ``size`` (W, H): the map before the CRF. A pass over the (D, h, w) coefficients: a few ms."""
    D = ma.shape[0]
    top = cv2.add(cv2.multiply(ma[0], g), mb[0])
    raw = np.zeros(g.shape, np.uint8 if D <= 256 else np.int64)
    gd = np.empty_like(top)
    for d in range(1, D):
        _keep_max(cv2.add(cv2.multiply(ma[d], g, dst=gd), mb[d], dst=gd), d, top, raw)
    raw = raw.astype(np.int64)
    off = None
    if subplane:
        lab = np.clip(raw, 1, D - 2)
        three = [
            np.take_along_axis(ma, (lab + k)[None], 0)[0] * g + np.take_along_axis(mb, (lab + k)[None], 0)[0]
            for k in (-1, 0, 1)
        ]
        off = _parabola(*three, raw == lab)
    disp = _subplane_disparity(raw, off, max_disparity, D)
    return cv2.resize(disp, size, interpolation=cv2.INTER_NEAREST)


def _keep_max(x: np.ndarray, d: int, best: np.ndarray, lab: np.ndarray) -> None:
    """One step of a streaming argmax over planes in ascending order: where plane ``d``'s values ``x``
    beat ``best`` (strictly: the first maximum wins, as np.argmax), ``lab`` = d and ``best`` = x, in
    place. uint8 labels take two byte-wide OpenCV ops instead of a masked store."""
    gt = cv2.compare(x, best, cv2.CMP_GT)  # 255 where plane d is the new best
    if lab.dtype == np.uint8:  # d exceeds every label so far: label = max(label, d where better)
        cv2.max(lab, cv2.bitwise_and(gt, d), dst=lab)
    else:
        lab[gt.view(bool)] = d
    cv2.max(best, x, dst=best)


def fused_applies(log_probs: torch.Tensor, image: np.ndarray, options: DepthOptions) -> bool:
    """Whether :func:`guided_crf_refine` computes ``aggregate_and_refine`` here: guided aggregation
    on the CPU of a cost given on a coarser grid (the classical matcher's), the CRF (if any) on a
    coarser grid too."""
    H, W = np.asarray(image).shape[:2]
    return (
        options.aggregate == "guided"
        and log_probs.device.type == "cpu"
        and tuple(log_probs.shape[-2:]) != (H, W)
        and options.crf_stride > 1
    )


def aggregate_and_refine(
    log_probs: torch.Tensor, image: np.ndarray, max_disparity: float, options: DepthOptions
) -> tuple[Refined, dict[str, float]]:
    """A matcher's (D, h, w) log-probabilities -> the refined map at the (H, W) of ``image``: the
    aggregation ``options.aggregate``, then :func:`refine` (DenseCRF / argmax, sub-plane). Returns
    the result and the seconds of each step (``aggregate``, ``refine``; ``guided+refine`` when the
    two run as one pass, :func:`guided_crf_refine`)."""
    from .aggregate import aggregate_log_probs

    t0 = time.perf_counter()
    D = log_probs.shape[0]
    if fused_applies(log_probs, image, options):
        res = guided_crf_refine(
            log_probs,
            image,
            max_disparity,
            options.use_crf,
            options.subplane,
            options.crf,
            crf_stride=options.crf_stride,
        )
        return _discount_overrides(res, max_disparity, D), {"guided+refine": time.perf_counter() - t0}
    lp = aggregate_log_probs(log_probs, image, options.aggregate)
    t1 = time.perf_counter()
    res = refine(
        lp, image, max_disparity, options.use_crf, options.subplane, options.crf, stride=options.crf_stride
    )
    return _discount_overrides(res, max_disparity, D), {
        "aggregate": t1 - t0,
        "refine": time.perf_counter() - t1,
    }


OVERRIDE_PLANES = 4.0  # planes between the CRF's answer and the evidence's at which confidence falls to 1/e


def _discount_overrides(res: Refined, max_disparity: float, num_planes: int) -> Refined:
    """Confidence x exp(-|refined - unrefined| / 4 planes): where the CRF moved the answer away from
    what the evidence alone picks (a fill-in), its posterior overstates the evidence. Chosen on the
    training pairs only (``benchmarks/confidence.py --train``: the most confident half's abs_rel over
    all pixels 0.542 -> 0.523; 1 / 2 / 8 planes: 0.525 / 0.522 / 0.526)."""
    if res.unrefined is None:
        return res
    step = max_disparity / max(1, num_planes - 1)
    moved = np.abs(res.disparity - res.unrefined) / np.float32(max(step, 1e-12))
    res.confidence = (res.confidence * np.exp(-moved / np.float32(OVERRIDE_PLANES))).astype(np.float32)
    return res
