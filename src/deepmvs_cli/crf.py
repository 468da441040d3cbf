"""DenseCRF refinement (REFERENCE section 4) through pydensecrf2, plus a sub-plane estimate.

unary = -log_softmax(logits); one bilateral term, sxy = 80, srgb = 15, label compatibility
(i - j)^2 / (2 * 10^2), full kernel, symmetric normalisation, 5 iterations; label = argmax Q.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .settings import (  # re-exported: the CRF constants live with the other options
    CRF_STRIDE,
    CRFOptions,
    DepthOptions,
)


def label_compatibility(num_labels: int, sigma: float) -> np.ndarray:
    """(D, D) float32 penalty (i - j)^2 / (2 sigma^2)."""
    i = np.arange(num_labels, dtype=np.float32)
    return ((i[:, None] - i[None, :]) ** 2 / (2.0 * sigma**2)).astype(np.float32)


def dense_crf_reference(
    log_probs: torch.Tensor | np.ndarray, image: np.ndarray, options: CRFOptions = CRFOptions()
) -> np.ndarray:
    """pydensecrf's own D-label inference, the (D, H, W) float32 marginals Q (the definition that
    :func:`dense_crf` reproduces; D x D compatibility products per pixel, so much slower)."""
    import pydensecrf.densecrf as dcrf

    lp = log_probs.detach().cpu().numpy() if isinstance(log_probs, torch.Tensor) else np.asarray(log_probs)
    D, H, W = lp.shape
    if image.shape[:2] != (H, W):
        raise ValueError(f"guide image {image.shape[:2]} does not match the volume {(H, W)}")
    unary = np.ascontiguousarray(np.clip(-lp, 0.0, 1e4).reshape(D, -1), dtype=np.float32)
    crf = dcrf.DenseCRF2D(W, H, D)
    crf.setUnaryEnergy(unary)
    crf.addPairwiseBilateral(
        sxy=options.sxy,
        srgb=options.srgb,
        rgbim=np.ascontiguousarray(image, dtype=np.uint8),
        compat=label_compatibility(D, options.compat_sigma),
        kernel=dcrf.KernelType.FULL_KERNEL,
        normalization=dcrf.NormalizationType.NORMALIZE_SYMMETRIC,
    )
    return np.array(crf.inference(options.iterations), dtype=np.float32).reshape(D, H, W)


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


def dense_crf_logits(
    log_probs: torch.Tensor | np.ndarray,
    image: np.ndarray,
    options: CRFOptions = CRFOptions(),
    stride: int = 1,
) -> torch.Tensor:
    """DenseCRF mean field; returns the (D, H, W) float32 log-marginals up to a per-pixel constant.

    The model is pydensecrf's (:func:`dense_crf_reference`): unary -log p (clipped to [0, 1e4]), one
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
    filt = _BilateralFilter(guide, options.sxy * w / W, options.srgb)
    lab = torch.arange(D, dtype=torch.float32)
    coef = 1.0 / (2.0 * options.compat_sigma**2)
    alpha = (-coef * lab * lab)[:, None, None]  # the message is alpha_i F(1) + beta_i F(mean label)
    beta = (2.0 * coef * lab)[:, None, None]
    scale = max(D - 1, 1)
    ones = np.ones((h, w), np.float32)
    q = torch.softmax(low, dim=0)
    for it in range(options.iterations):
        mean_label = torch.mv(q.reshape(D, -1).t(), lab) / scale  # in [0, 1]
        a, b = filt(ones, mean_label.numpy())
        f0, f1 = torch.from_numpy(a).reshape(h, w), torch.from_numpy(b * scale).reshape(h, w)
        if it < options.iterations - 1:
            q = torch.softmax(torch.addcmul(low, alpha, f0).addcmul_(beta, f1), dim=0)
    if stride > 1:
        f0 = torch.from_numpy(cv2.resize(f0.numpy(), (W, H), interpolation=cv2.INTER_LINEAR))
        f1 = torch.from_numpy(cv2.resize(f1.numpy(), (W, H), interpolation=cv2.INTER_LINEAR))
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
    curv = lm - 2.0 * l0 + lp
    peak = (l0 >= lm) & (l0 >= lp) & (curv < -1e-6) & (labels == lab)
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
    conf = conf_t.numpy().astype(np.float32)
    step = max_disparity / (D - 1)
    disp_label = (labels * step).astype(np.float32)
    off = subplane_offset(lp_t.numpy(), labels) if subplane else np.zeros_like(disp_label)
    disp = np.clip((labels + off) * step, 0.0, max_disparity).astype(np.float32)
    return Refined(labels, disp, disp_label, np.clip(conf, 0.0, 1.0))


def aggregate_and_refine(
    log_probs: torch.Tensor, image: np.ndarray, max_disparity: float, options: DepthOptions
) -> tuple[Refined, dict[str, float]]:
    """A matcher's (D, h, w) log-probabilities -> the refined map at the (H, W) of ``image``: the
    aggregation ``options.aggregate``, then :func:`refine` (DenseCRF / argmax, sub-plane). Returns
    the result and the seconds of each step (``aggregate``, ``refine``)."""
    from .aggregate import aggregate_log_probs

    t0 = time.perf_counter()
    lp = aggregate_log_probs(log_probs, image, options.aggregate)
    t1 = time.perf_counter()
    res = refine(
        lp, image, max_disparity, options.use_crf, options.subplane, options.crf, stride=options.crf_stride
    )
    return res, {"aggregate": t1 - t0, "refine": time.perf_counter() - t1}
