"""The CPU fast paths of the classical pipeline against their reference definitions (the torch path
that also runs on CUDA, pydensecrf's own inference, the exact guided filter)."""

import dataclasses

import numpy as np
import pytest
import torch
from crf_reference import dense_crf_reference

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.settings import CRFOptions
from deepmvs_cli.mvs.matchers.classical import (
    ClassicalMatcher,
    _grey_fixed,
    _luma_scale,
    _PairKernel,
    luma,
    masked_zncc,
    valid_mask,
)
from deepmvs_cli.mvs.refine.aggregate import GuidedOptions, _grey, guided_filter_cost, guided_filter_torch
from deepmvs_cli.mvs.refine.crf import dense_crf
from deepmvs_cli.mvs.sweep import build_sweep, sweep_homographies, warp_planes
from helpers import pinhole, render_plane, rot_y, texture


def _scene(planes: int = 24):
    tex = texture(np.random.default_rng(7))
    ref = Camera(pinhole(), np.c_[np.eye(3), np.zeros(3)], 160, 120)
    nbrs = [
        Camera(pinhole(), np.c_[rot_y(a), [tx, ty, 0.0]], 160, 120)
        for a, tx, ty in [(0.04, -0.3, 0.05), (-0.03, 0.25, -0.1), (0.02, 0.0, 0.3)]
    ]
    imgs = [render_plane(c, 2.5, tex) for c in [ref, *nbrs]]
    return build_sweep(imgs[0], ref, imgs[1:], nbrs, 1.0, planes, None)


def test_opencv_zncc_kernel_matches_masked_zncc():
    sw = _scene()
    H, W = sw.hw
    q = _luma_scale(15)
    kern = _PairKernel(_grey_fixed(sw.ref_image, (H, W), q), 15, 0.5, 1e-4)
    nbr = _grey_fixed(sw.nbr_images[0], (H, W), q)
    ref = luma(sw.ref_image[None])
    for d in (0, 9, 23):
        got = kern.score(nbr, sw.homographies[0][d].numpy(), np.empty((H, W), np.float32))
        warped, valid = sw.warp(0, slice(d, d + 1))
        assert np.array_equal(kern.valid(), valid[0, 0].numpy())  # the same validity, exactly
        want = torch.nan_to_num(masked_zncc(ref, luma(warped), valid, 15)[0], nan=-np.inf).numpy()
        assert np.array_equal(np.isfinite(got), np.isfinite(want))
        ok = np.isfinite(want)
        assert ok.mean() > 0.3
        np.testing.assert_allclose(got[ok], want[ok], atol=0.02)  # fixed-point luma, 1/32 px weights
        assert np.abs(got[ok] - want[ok]).mean() < 2e-3


def test_valid_mask_matches_the_torch_warp_including_behind_the_camera():
    ref = Camera(pinhole(), np.c_[np.eye(3), np.zeros(3)], 160, 120)
    side = Camera(pinhole(), np.c_[rot_y(1.2), [0.5, 0.0, 0.0]], 160, 120)  # sees part of it from behind
    for cam in (ref, side):
        Hs = sweep_homographies(ref, cam, np.array([0.0, 0.3, 2.0]))
        _, valid = warp_planes(torch.zeros(1, 120, 160), torch.from_numpy(Hs), (120, 160))
        for d in range(3):
            got = valid_mask(Hs[d], (120, 160), (120, 160)) > 0
            assert (got != valid[d, 0].numpy()).sum() <= 2  # float32 torch vs float64 bounds


@pytest.mark.parametrize("stride", [1, 2])
def test_opencv_and_torch_matchers_agree(stride):
    sw = _scene()
    a = ClassicalMatcher(stride=stride).grid_scores(sw)
    b = ClassicalMatcher(stride=stride, backend="torch").grid_scores(sw)
    assert a.shape == b.shape == (24, *(np.array(sw.hw) // stride))
    assert (a - b).abs().max() < 0.03 and (a - b).abs().mean() < 2e-3
    assert (a.argmax(0) == b.argmax(0)).float().mean() > 0.97


def test_a_coarse_grid_still_finds_the_plane():
    sw = _scene(64)
    lp = ClassicalMatcher()(sw)  # stride 2 grid, upsampled to the sweep
    assert lp.shape == (64, 120, 160)
    true = round(1 / 2.5 / 1.0 * 63)
    assert (lp.argmax(0)[10:-10, 10:-10] - true).abs().le(1).float().mean() > 0.95


def test_moment_mean_field_is_pydensecrf_inference():
    rng = np.random.default_rng(0)
    H, W, D = 40, 56, 16
    img = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    img[:, 28:] //= 3
    lp = torch.log_softmax(torch.from_numpy(rng.standard_normal((D, H, W)).astype(np.float32) * 2), 0)
    for opts in (CRFOptions(), CRFOptions(iterations=2, compat_sigma=3.0)):
        want = dense_crf_reference(lp, img, opts)
        got = dense_crf(lp, img, opts)
        np.testing.assert_allclose(got, want, atol=1e-5)
    coarse = dense_crf(lp, img, CRFOptions(), stride=2)
    assert (coarse.argmax(0) == dense_crf_reference(lp, img).argmax(0)).mean() > 0.95


def test_fast_guided_filter_cpu_matches_torch_and_keeps_constants():
    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, size=(40, 60, 3), dtype=np.uint8)
    coarse = torch.from_numpy(rng.standard_normal((3, 20, 30)).astype(np.float32))
    o = GuidedOptions(radius=4, eps=1e-3)
    cpu = guided_filter_cost(coarse, image, o)
    assert cpu.shape == (3, 40, 60)
    dev = guided_filter_torch(coarse, _grey(image), o, (20, 30))
    np.testing.assert_allclose(dev.numpy(), cpu.numpy(), atol=5e-4)
    const = guided_filter_cost(torch.full((2, 20, 30), 0.7), image, o)
    np.testing.assert_allclose(const.numpy(), 0.7, atol=1e-5)
    full = torch.from_numpy(rng.standard_normal((2, 40, 60)).astype(np.float32))
    sub = guided_filter_cost(full, image, GuidedOptions(radius=4, subsample=2))
    assert sub.shape == (2, 40, 60) and torch.isfinite(sub).all()


def test_warp_rows_are_the_rows_of_the_full_warp():
    sw = _scene(4)
    full, vf = warp_planes(sw.nbr_images[0], sw.homographies[0], sw.hw)
    part, vp = warp_planes(sw.nbr_images[0], sw.homographies[0], sw.hw, slice(30, 70))
    assert torch.allclose(part, full[:, :, 30:70], atol=1e-6) and torch.equal(vp, vf[:, :, 30:70])


def _grid_problem(planes: int = 32):
    """A (planes, 30, 40) grid cost of a 80 x 60 image: two regions (split at an image edge) that
    prefer different planes, a flat (textureless) band, noise."""
    rng = np.random.default_rng(3)
    image = np.full((60, 80, 3), 60, np.uint8)
    image[:, 40:] = 190
    image = np.clip(image + rng.normal(0, 4, image.shape), 0, 255).astype(np.uint8)
    d = np.arange(planes, dtype=np.float32)[:, None, None]
    target = np.where(np.arange(40)[None, :] < 20, 8.0, 22.0) * np.ones((30, 1))
    score = -((d - target[None]) ** 2) / 20.0 + rng.normal(0, 0.3, (planes, 30, 40))
    score[:, 10:14] = rng.normal(0, 0.05, (planes, 4, 40))  # flat evidence
    return torch.log_softmax(torch.from_numpy(score.astype(np.float32)), 0), image


@pytest.mark.parametrize("use_crf", [False, True])
def test_the_fused_guided_crf_pass_equals_aggregation_then_refine(use_crf):
    from dataclasses import replace

    import deepmvs_cli.mvs.refine.crf as crf
    from deepmvs_cli.core.settings import DepthOptions
    from deepmvs_cli.mvs.refine.aggregate import aggregate_log_probs

    lp, image = _grid_problem()
    opts = DepthOptions(use_crf=use_crf, crf_stride=2)
    assert crf.fused_applies(lp, image, opts)
    fused, steps = crf.aggregate_and_refine(lp, image, 2.0, opts)
    assert list(steps) == ["guided+refine"]
    generic = crf.refine(
        aggregate_log_probs(lp, image, "guided"), image, 2.0, use_crf, True, opts.crf, stride=2
    )
    # the step's confidence is the pass's, discounted where the CRF moved the answer (none without one)
    fused_pass = crf.guided_crf_refine(lp, image, 2.0, use_crf, True, opts.crf, crf_stride=2)
    assert np.array_equal(fused.disparity, fused_pass.disparity)
    discounted = crf._discount_overrides(dataclasses.replace(fused_pass), 2.0, lp.shape[0]).confidence
    assert np.array_equal(fused.confidence, discounted)
    assert use_crf or np.array_equal(fused.confidence, fused_pass.confidence)
    fused = fused_pass
    if not use_crf:  # the same volume up to the normaliser: the same answer to float rounding
        assert np.array_equal(fused.labels, generic.labels)
        np.testing.assert_allclose(fused.disparity, generic.disparity, atol=1e-4)
        np.testing.assert_allclose(fused.confidence, generic.confidence, atol=1e-5)
    else:  # the CRF's unary is fitted on the grid instead of area-resized from full resolution
        assert (fused.labels == generic.labels).mean() > 0.98
        assert np.abs(fused.disparity - generic.disparity).mean() < 2e-3
        assert np.abs(fused.confidence - generic.confidence).mean() < 2e-3
    assert (fused.labels[:, :35] == 8).mean() > 0.9 and (fused.labels[:, 45:] == 22).mean() > 0.9
    # the CRF on a coarser grid than the matcher's: close to the stride-2 answer
    coarse, _ = crf.aggregate_and_refine(lp, image, 2.0, replace(opts, crf_stride=4))
    assert (coarse.labels == fused.labels).mean() > 0.95


def test_the_fused_pass_does_not_depend_on_the_thread_count():
    """A Ray task (one thread) must write the serial run's map bit for bit."""
    from deepmvs_cli.mvs.refine.crf import guided_crf_refine

    lp, image = _grid_problem()
    old = torch.get_num_threads()
    try:
        out = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            out.append(guided_crf_refine(lp, image, 2.0))
    finally:
        torch.set_num_threads(old)
    for r in out[1:]:
        assert np.array_equal(r.disparity, out[0].disparity)
        assert np.array_equal(r.confidence, out[0].confidence)


def test_the_unrefined_map_is_the_evidences_own_answer():
    """With a CRF, both paths also give the map before it (what fusion gets): the fused pass the
    guided evidence's answer on the matching grid, nearest-upsampled; the generic path the argmax of
    the aggregated volume with its parabola, i.e. the --no-crf map."""
    import deepmvs_cli.mvs.refine.crf as crf
    from deepmvs_cli.core.settings import DepthOptions
    from deepmvs_cli.mvs.refine.aggregate import aggregate_log_probs

    lp, image = _grid_problem()
    with_crf, _ = crf.aggregate_and_refine(lp, image, 2.0, DepthOptions(crf_stride=2))
    without, _ = crf.aggregate_and_refine(lp, image, 2.0, DepthOptions(use_crf=False, crf_stride=2))
    assert without.unrefined is None and with_crf.unrefined.shape == with_crf.disparity.shape
    # the grid answer nearest-upsampled: each 2 x 2 block is one value, and it matches the --no-crf
    # map (the full-resolution guided answer) nearly everywhere off the flat band (grid rows 10-13)
    u = with_crf.unrefined
    assert np.array_equal(u[::2, ::2], u[1::2, 1::2])
    rows = np.r_[0:18, 30:60]
    assert np.mean(np.abs(u[rows] - without.disparity[rows]) < 2.0 / 31) > 0.95

    agg = aggregate_log_probs(lp, image, "guided")
    generic = crf.refine(agg, image, 2.0, True, True, stride=2)
    plain = crf.refine(agg, image, 2.0, False, True)
    np.testing.assert_array_equal(generic.unrefined, plain.disparity)


def test_large_blocks_are_reused_from_the_heap():
    """Inside ``reused_large_allocations`` a freed 64 MB block's pages are reused by the next one
    (glibc): allocating and touching it again costs no fresh page faults, where glibc's default maps
    it afresh (16,384 faults of 4 KB pages, or about 550 where numpy asks for transparent huge
    pages). In a fresh process: the thresholds persist."""
    import subprocess
    import sys

    from deepmvs_cli.core.devices import _glibc

    if _glibc() is None:
        pytest.skip("not glibc: the allocator's thresholds are left alone")
    code = """
import resource
import numpy as np
from deepmvs_cli.core.devices import reused_large_allocations
def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = np.ones(16 << 20, np.float32)  # 64 MB, above glibc's largest default mmap threshold (32 MB)
    del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
faults()
without = faults()
with reused_large_allocations():
    faults(), faults()  # the first two grow the heap
    inside = faults()
print(without, inside)
"""
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    without, inside = map(int, out.split())
    assert without > 200 and inside < 50
