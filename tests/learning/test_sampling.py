"""Training samples: the left-right mirror augmentation."""

from __future__ import annotations

import numpy as np
import torch

from deepmvs_cli.learning.network import build_model
from deepmvs_cli.learning.sampling import SampleOptions, draw_sample, mirror_sample
from deepmvs_cli.learning.synth_source import SynthOptions, synth_sequence


def _sample(mirror_prob: float, seed: int = 3):
    opt = SampleOptions(
        patch=(48, 64), num_planes=16, min_neighbors=2, max_neighbors=2, mirror_prob=mirror_prob
    )
    seq = synth_sequence(11, SynthOptions(size=(72, 96)))
    return draw_sample(seq, 2, np.random.default_rng(seed), opt)


def test_a_mirrored_sample_is_exactly_the_flip_of_the_plain_one():
    plain, mirrored = _sample(0.0), _sample(1.0)
    assert plain is not None and mirrored is not None
    want = mirror_sample(plain)
    assert want.keys() == mirrored.keys()
    for k in want:
        assert torch.equal(want[k], mirrored[k]), k
    assert torch.equal(mirrored["ref"], plain["ref"].flip(-1))
    y0, x0 = (int(v) for v in mirrored["crop_offset"])
    assert torch.equal(mirrored["ref_full"][:, y0 : y0 + 48, x0 : x0 + 64], mirrored["ref"])
    assert not torch.equal(mirrored["ref"], plain["ref"])  # (a synthetic scene is not symmetric)


def test_the_mirrored_homographies_give_the_mirrored_plane_sweep_evidence():
    """The classical evidence (what the residual network corrects) of the mirrored sample is the
    plain sample's evidence flipped: the homographies describe the mirrored world's geometry."""
    torch.manual_seed(0)
    net = build_model("residual").eval()
    plain = _sample(0.0)
    mirrored = mirror_sample(plain)
    with torch.no_grad():
        a = net(plain["ref"][None], plain["nbrs"][None], plain["homographies"][None])
        b = net(mirrored["ref"][None], mirrored["nbrs"][None], mirrored["homographies"][None])
    assert a.shape == b.shape and a.shape[1] == 16
    assert float((b - a.flip(-1)).abs().max()) < 1e-2  # float rounding of the warps (logits span ~10)
    # and a wrong geometry does not pass: the flipped images with the plain homographies
    with torch.no_grad():
        c = net(mirrored["ref"][None], mirrored["nbrs"][None], plain["homographies"][None])
    assert float((c - a.flip(-1)).abs().mean()) > 0.1
