"""Cost aggregation: SGM against a per-pixel reference implementation, guided filtering, and the
fill-from-borders behaviour on a textureless region."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepmvs_cli.mvs.refine.aggregate import GuidedOptions, SGMOptions, guided_filter_cost, semi_global

DIRS_8 = [(0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)]
DIRS_16 = DIRS_8 + [(2, 1), (2, -1), (-2, 1), (-2, -1), (1, 2), (1, -2), (-1, 2), (-1, -2)]


def naive_sgm(cost: np.ndarray, guide: np.ndarray, o: SGMOptions, dirs) -> np.ndarray:
    """Textbook SGM, one pixel at a time, in the order each path needs."""
    D, H, W = cost.shape
    total = np.zeros_like(cost, dtype=np.float64)
    for dy, dx in dirs:
        L = np.full((D, H, W), np.nan)
        ys = range(H) if dy > 0 or (dy == 0) else range(H - 1, -1, -1)
        xs = range(W) if dx > 0 or (dx == 0) else range(W - 1, -1, -1)
        # horizontal paths: columns in scan order; the others: rows in scan order
        order = [(y, x) for x in xs for y in range(H)] if dy == 0 else [(y, x) for y in ys for x in range(W)]
        for y, x in order:
            py, px = y - dy, x - dx
            c = cost[:, y, x].astype(np.float64)
            if not (0 <= py < H and 0 <= px < W):
                L[:, y, x] = c
                continue
            prev = L[:, py, px]
            assert not np.isnan(prev).any()
            mn = prev.min()
            p2 = o.p2_min + (o.p2 - o.p2_min) * np.exp(-abs(guide[y, x] - guide[py, px]) / o.edge_sigma)
            best = np.empty(D)
            for d in range(D):
                cands = [prev[d], mn + p2]
                if d > 0:
                    cands.append(prev[d - 1] + o.p1)
                if d < D - 1:
                    cands.append(prev[d + 1] + o.p1)
                best[d] = min(cands)
            L[:, y, x] = c + best - mn
        total += L
    return total


@pytest.mark.parametrize("paths", [8, 16])
def test_sgm_matches_reference(paths: int) -> None:
    rng = np.random.default_rng(0)
    cost = rng.uniform(0, 2, size=(5, 6, 7)).astype(np.float32)
    guide = rng.uniform(0, 255, size=(6, 7)).astype(np.float32)
    o = SGMOptions(p1=0.1, p2=0.7, p2_min=0.2, edge_sigma=30.0, paths=paths)
    got = semi_global(torch.from_numpy(cost), guide, o).numpy()
    want = naive_sgm(cost, guide, o, DIRS_8 if paths == 8 else DIRS_16)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_sgm_fills_a_textureless_region_from_its_borders() -> None:
    # the true label is 3 everywhere; the centre 12 x 12 has no evidence (flat cost, weak noise)
    D, H, W = 8, 24, 24
    rng = np.random.default_rng(1)
    cost = np.ones((D, H, W), np.float32)
    cost[3] = 0.2
    cost[:, 6:18, 6:18] = 1.0 + 0.01 * rng.standard_normal((D, 12, 12)).astype(np.float32)
    guide = np.full((H, W), 128.0, np.float32)
    wta = cost.argmin(0)
    agg = semi_global(torch.from_numpy(cost), guide, SGMOptions()).argmin(0).numpy()
    assert (np.abs(wta[6:18, 6:18] - 3) <= 1).mean() < 0.6
    # the border's answer carries in (within the one-plane step that P1 allows), the rest is exact
    assert (np.abs(agg - 3) <= 1).all()
    assert (agg == 3).mean() > 0.9


def test_guided_filter_of_a_constant_plane_is_that_constant() -> None:
    rng = np.random.default_rng(2)
    image = rng.integers(0, 256, size=(20, 30, 3), dtype=np.uint8)
    cost = torch.full((3, 20, 30), 0.7)
    out = guided_filter_cost(cost, image, GuidedOptions(radius=3))
    # away from the zero-padded border the filter reproduces a constant exactly
    np.testing.assert_allclose(out[:, 4:-4, 4:-4].numpy(), 0.7, atol=1e-4)


def test_guided_filter_keeps_an_edge_that_a_box_filter_blurs() -> None:
    image = np.zeros((20, 40, 3), np.uint8)
    image[:, 20:] = 255
    cost = torch.zeros((2, 20, 40))
    cost[0, :, :20] = 1.0  # plane 0 bad on the left half, plane 1 bad on the right half
    cost[1, :, 20:] = 1.0
    out = guided_filter_cost(cost, image, GuidedOptions(radius=4, eps=1e-4))
    labels = out.argmin(0).numpy()
    assert (labels[4:-4, 5:19] == 1).all() and (labels[4:-4, 21:35] == 0).all()


def test_sgm_rejects_other_path_counts() -> None:
    with pytest.raises(ValueError):
        semi_global(torch.zeros(2, 3, 3), np.zeros((3, 3), np.float32), SGMOptions(paths=4))


def test_sgm_is_independent_of_a_per_pixel_constant() -> None:
    rng = np.random.default_rng(3)
    cost = torch.from_numpy(rng.uniform(0, 2, size=(6, 9, 11)).astype(np.float32))
    offset = torch.from_numpy(rng.uniform(-3, 3, size=(1, 9, 11)).astype(np.float32))
    guide = np.zeros((9, 11), np.float32)
    a = semi_global(cost, guide).argmin(0)
    b = semi_global(cost + offset, guide).argmin(0)
    assert torch.equal(a, b)


def test_guided_filter_device_path_matches_the_opencv_path() -> None:
    from deepmvs_cli.mvs.refine.aggregate import guided_filter_torch

    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, size=(30, 40, 3), dtype=np.uint8)
    cost = torch.from_numpy(rng.standard_normal((4, 30, 40)).astype(np.float32))
    o = GuidedOptions(radius=3, eps=1e-3)
    grey = image.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32) / 255.0
    np.testing.assert_allclose(
        guided_filter_torch(cost, grey, o).numpy(), guided_filter_cost(cost, image, o).numpy(), atol=2e-4
    )
