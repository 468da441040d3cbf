import numpy as np
import torch

from deepmvs_cli.mvs.refine.crf import dense_crf, label_compatibility, refine, subplane_offset


def _noisy_step_scene(rng):
    """Two regions at labels 10 and 30 with distinct colours; ~25 % of pixels get a stronger wrong peak."""
    H, W, D = 48, 64, 40
    true = np.full((H, W), 10)
    true[:, W // 2 :] = 30
    img = np.zeros((H, W, 3), np.uint8)
    img[:, : W // 2] = (200, 60, 40)
    img[:, W // 2 :] = (40, 80, 220)
    logits = np.zeros((D, H, W), np.float32)
    np.put_along_axis(logits, true[None], 2.0, 0)  # evidence for the truth everywhere ...
    wrong = rng.integers(0, D, (H, W))
    noise = (rng.random((H, W)) < 0.25) & (np.abs(wrong - true) > 3)
    w = np.where(noise, wrong, 0)
    peak = np.take_along_axis(logits, w[None], 0)[0]
    np.put_along_axis(logits, w[None], np.where(noise, 2.8, peak)[None], 0)  # ... a stronger wrong peak
    logits += rng.normal(0, 0.2, logits.shape).astype(np.float32)
    lp = torch.log_softmax(torch.from_numpy(logits), 0)
    return lp, img, true


def test_crf_reduces_error_on_noisy_input():
    rng = np.random.default_rng(0)
    lp, img, true = _noisy_step_scene(rng)
    raw = lp.argmax(0).numpy()
    q = dense_crf(lp, img)
    assert q.shape == lp.shape
    np.testing.assert_allclose(q.sum(0), 1.0, atol=1e-3)
    crf = q.argmax(0)
    err_raw = np.abs(raw - true).mean()
    err_crf = np.abs(crf - true).mean()
    assert err_crf < 0.6 * err_raw, (err_raw, err_crf)  # measured: 3.17 -> 1.46


def test_compatibility_is_quadratic():
    c = label_compatibility(5, 10.0)
    assert c[0, 0] == 0 and np.isclose(c[0, 2], 4 / 200) and np.allclose(c, c.T)


def test_refine_no_crf_is_argmax_and_confidence_is_posterior():
    rng = np.random.default_rng(1)
    lp, img, _ = _noisy_step_scene(rng)
    res = refine(lp, img, max_disparity=2.0, use_crf=False, subplane=False)
    lab = lp.argmax(0).numpy()
    np.testing.assert_array_equal(res.labels, lab)
    np.testing.assert_allclose(res.disparity_label, lab * 2.0 / 39, rtol=1e-6)
    np.testing.assert_allclose(res.confidence, lp.exp().max(0).values.numpy(), rtol=1e-5)
    assert res.confidence.min() >= 0 and res.confidence.max() <= 1


def test_subplane_parabola_recovers_offset():
    D = 20
    x = np.arange(D, dtype=np.float64)
    for true in (7.0, 7.3, 6.8, 12.45):
        logp = -((x - true) ** 2)[:, None, None] * np.ones((1, 2, 2))  # an exact parabola
        lab = np.full((2, 2), int(round(true)))
        off = subplane_offset(logp, lab)
        np.testing.assert_allclose(lab + off, true, atol=1e-6)
    # at the ends, or where the label is not a peak, no offset
    logp = -((x - 0.2) ** 2)[:, None, None] * np.ones((1, 1, 1))
    assert subplane_offset(logp, np.zeros((1, 1), int))[0, 0] == 0
    assert subplane_offset(logp, np.full((1, 1), 5))[0, 0] == 0


def test_confidence_is_discounted_where_the_crf_moved_the_answer():
    from deepmvs_cli.mvs.refine.crf import Refined, _discount_overrides

    step = 2.0 / 99
    disp = np.full((2, 3), 50 * step, np.float32)
    raw = disp.copy()
    raw[0, 1] += 4 * step  # the evidence alone answered 4 planes away: a fill-in
    res = Refined(np.full((2, 3), 50), disp, disp, np.full((2, 3), 0.8, np.float32), raw)
    out = _discount_overrides(res, 2.0, 100).confidence
    expect = np.full((2, 3), 0.8, np.float32)
    expect[0, 1] = 0.8 * np.exp(-1.0)
    np.testing.assert_allclose(out, expect, rtol=1e-5)
    plain = Refined(np.full((2, 3), 50), disp, disp, np.full((2, 3), 0.8, np.float32))  # no CRF
    assert np.array_equal(_discount_overrides(plain, 2.0, 100).confidence, plain.confidence)
