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


def test_the_shading_darkens_the_same_surfaces_in_every_view():
    """``aug_shade_prob``: one smooth field on the reference, in [m, 1] with m from ``aug_shade_min``,
    carried into each neighbour so that a reference pixel on the median label plane and its image in
    the neighbour are shaded alike."""
    from deepmvs_cli.learning.sampling import _shades, crop_homographies, disparity_to_label, shade_field

    opt = SampleOptions(num_planes=32, aug_shade_min=(0.2, 0.2))
    rng = np.random.default_rng(5)
    f = shade_field((60, 80), rng, opt)
    assert f.shape == (60, 80) and f.dtype == np.float32
    assert abs(float(f.min()) - 0.2) < 1e-5 and abs(float(f.max()) - 1.0) < 1e-5
    assert float(np.abs(np.diff(f, axis=1)).max()) < 0.1  # smooth: no step between pixels

    seq = synth_sequence(11, SynthOptions(size=(72, 96)))
    ref, nbr = seq.frame(0), seq.frame(1)
    max_disp = float(ref.disparity[ref.valid].max()) * 1.2
    label = np.where(ref.valid, disparity_to_label(ref.disparity, max_disp, 32), -1)
    hom = crop_homographies(ref.camera, nbr.camera, max_disp, 32, 0, 0)[None]
    shades = _shades(ref, [nbr], hom, label, 0, 0, np.random.default_rng(1), opt)
    assert len(shades) == 2 and shades[1].shape == nbr.valid.shape
    k = int(np.median(label[label >= 0]))
    ys, xs = np.nonzero(label == k)
    p = hom[0, k] @ np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64)
    u, v = p[0] / p[2], p[1] / p[2]
    inside = (u >= 0) & (u <= 95) & (v >= 0) & (v <= 71)
    assert inside.sum() > 20
    got = shades[1][np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)]
    want = shades[0][ys[inside], xs[inside]]
    assert float(np.median(np.abs(got - want))) < 0.03
    # an unrelated field would not agree so well
    other = shade_field((72, 96), np.random.default_rng(9), opt)[
        np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)
    ]
    assert float(np.median(np.abs(other - want))) > 0.05


def test_a_shaded_sample_is_darker_and_draws_the_same_crop():
    plain_opt = dict(patch=(48, 64), num_planes=16, min_neighbors=2, max_neighbors=2)
    seq = synth_sequence(11, SynthOptions(size=(72, 96)))
    a = draw_sample(seq, 2, np.random.default_rng(3), SampleOptions(**plain_opt))
    b = draw_sample(seq, 2, np.random.default_rng(3), SampleOptions(**plain_opt, aug_shade_prob=1.0))
    assert torch.equal(a["label"], b["label"]) and torch.equal(a["crop_offset"], b["crop_offset"])
    assert float(b["ref_full"].mean()) < float(a["ref_full"].mean()) - 0.05
