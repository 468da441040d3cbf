"""DenseCRF refinement (REFERENCE section 4) through pydensecrf2, plus a sub-plane estimate.

unary = -log_softmax(logits); one bilateral term, sxy = 80, srgb = 15, label compatibility
(i - j)^2 / (2 * 10^2), full kernel, symmetric normalisation, 5 iterations; label = argmax Q.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .settings import CRFOptions  # re-exported: the CRF constants live with the other options


def label_compatibility(num_labels: int, sigma: float) -> np.ndarray:
    """(D, D) float32 penalty (i - j)^2 / (2 sigma^2)."""
    i = np.arange(num_labels, dtype=np.float32)
    return ((i[:, None] - i[None, :]) ** 2 / (2.0 * sigma**2)).astype(np.float32)


def dense_crf(
    log_probs: torch.Tensor | np.ndarray, image: np.ndarray, options: CRFOptions = CRFOptions()
) -> np.ndarray:
    """Run DenseCRF and return the (D, H, W) float32 marginals Q.

    Args:
        log_probs: (D, H, W) log-probabilities (the matcher's output; log_softmax of logits).
        image: (H, W, 3) uint8 RGB guide image.
    """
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
    q = np.array(crf.inference(options.iterations), dtype=np.float32).reshape(D, H, W)
    return q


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


def refine(
    log_probs: torch.Tensor,
    image: np.ndarray,
    max_disparity: float,
    use_crf: bool = True,
    subplane: bool = True,
    options: CRFOptions = CRFOptions(),
) -> Refined:
    """Refine (D, H, W) log-probabilities into a disparity map (DenseCRF; argmax if not ``use_crf``)."""
    lp = log_probs.detach().float().cpu().numpy()
    D = lp.shape[0]
    post = dense_crf(lp, image, options) if use_crf else np.exp(lp)
    labels = post.argmax(0)
    conf = np.take_along_axis(post, labels[None], 0)[0].astype(np.float32)
    step = max_disparity / (D - 1)
    disp_label = (labels * step).astype(np.float32)
    off = subplane_offset(lp, labels) if subplane else np.zeros_like(disp_label)
    disp = np.clip((labels + off) * step, 0.0, max_disparity).astype(np.float32)
    return Refined(labels, disp, disp_label, np.clip(conf, 0.0, 1.0))
