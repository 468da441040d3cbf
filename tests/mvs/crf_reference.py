"""pydensecrf's own D-label inference: the definition that ``crf.dense_crf`` reproduces (test-only)."""

import numpy as np
import torch

from deepmvs_cli.core.settings import CRFOptions
from deepmvs_cli.mvs.refine.crf import label_compatibility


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
