"""The residual preset: classical evidence + a zero-initialised, plane-shared learned correction."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from deepmvs_cli.core.errors import InputError
from deepmvs_cli.core.settings import DepthOptions, SelectOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.learning.network import build_model
from deepmvs_cli.learning.residual import ResidualNet, sweep_from_batch
from deepmvs_cli.learning.weights import save_weights
from deepmvs_cli.mvs.matchers import get_matcher
from deepmvs_cli.mvs.matchers.classical import ClassicalMatcher
from deepmvs_cli.mvs.stages import run_depth
from deepmvs_cli.sfm.select import run_select


def _batch(B: int = 1, N: int = 2, D: int = 12, h: int = 48, w: int = 64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand(B, 3, h, w, generator=g) - 0.5
    nbrs = torch.rand(B, N, 3, h + 16, w + 16, generator=g) - 0.5
    hom = torch.eye(3).repeat(B, N, D, 1, 1)
    hom[..., 0, 2] = torch.linspace(2.0, 10.0, D).view(1, 1, D) + torch.arange(N).view(1, N, 1)
    hom[..., 1, 2] = 6.0
    return ref, nbrs, hom


def test_untrained_correction_is_exactly_zero_and_logits_are_classical():
    torch.manual_seed(0)
    net = build_model("residual").eval()
    assert isinstance(net, ResidualNet)
    ref, nbrs, hom = _batch()
    with torch.no_grad():
        scores, visible = net.evidence(ref, nbrs, hom)
        corr = net.correction(ref, scores, visible)
    assert corr.shape == scores.shape and bool((corr == 0).all())
    classical = get_matcher("classical")
    want = classical.grid_scores(sweep_from_batch(ref[0], nbrs[0], hom[0])) / classical.temperature
    assert torch.equal(net.grid_logits(ref, scores, visible)[0], want)


def test_the_correction_shares_weights_along_planes_and_ignores_neighbour_order():
    torch.manual_seed(0)
    net = build_model("residual").eval()
    for p in net.out.parameters():  # a trained-like, non-zero last layer
        torch.nn.init.normal_(p, std=0.1)
    ref, nbrs, hom = _batch(N=3)
    with torch.no_grad():
        a = net(ref, nbrs, hom)
        b = net(ref, nbrs[:, [2, 0, 1]], hom[:, [2, 0, 1]])  # the same set in another order
        assert torch.allclose(a, b, atol=1e-5)
        # any D: the same network answers 12 or 40 planes (no per-plane-index weights anywhere)
        _, _, hom40 = _batch(N=3, D=40)
        assert net(ref, nbrs, hom40).shape[1] == 40
        # the same evidence shifted by k (even: one stride-2 level) planes gives the correction shifted by
        # k planes, away from the borders, the plane-0 infinity indicator and the rolled-in planes (the
        # receptive field is +-11 planes): every plane is treated alike
        scores, vis = net.evidence(ref, nbrs, hom40)
        k = 4
        c0 = net.correction(ref, scores, vis)
        assert vis.shape == (1, 2, *scores.shape[1:])  # (B, E, D, h, w): visible share, mean score
        c1 = net.correction(ref, torch.roll(scores, k, dims=1), torch.roll(vis, k, dims=2))
    inner = slice(16, 28)
    assert torch.allclose(c1[:, inner], torch.roll(c0, k, dims=1)[:, inner], atol=1e-4)
    assert not torch.allclose(c0[:, inner], torch.roll(c0, k, dims=1)[:, inner], atol=1e-2)  # not flat
    for name, p in net.named_parameters():
        assert 40 not in p.shape and 12 not in p.shape, name  # no weight is sized by the plane count


@pytest.mark.parametrize("pad", ["zeros", "replicate"])
def test_replicate_plane_padding_hides_the_far_end_of_the_range(pad):
    from deepmvs_cli.learning.model_config import get_config

    torch.manual_seed(0)
    net = ResidualNet(get_config("residual", res_plane_pad=pad)).eval()
    for p in net.out.parameters():  # a trained-like, non-zero last layer
        torch.nn.init.normal_(p, std=0.1)
    ref = torch.rand(1, 3, 48, 64) - 0.5
    D = 64
    scores = torch.full((1, D, 24, 32), 0.3)  # flat evidence: no plane is told apart by its inputs ...
    vis = torch.ones(1, 2, D, 24, 32)  # ... except plane 0 (the infinity indicator); seen, mean 1
    with torch.no_grad():
        corr = net.correction(ref, scores, vis)[0]  # (D, h, w)
    far = corr[32:]  # beyond the receptive field (+-11 planes) of plane 0's indicator
    spread = float((far - far.mean(0, keepdim=True)).abs().max())
    if pad == "replicate":
        assert spread < 1e-4  # the last planes look like the interior: no prior at the range's end
    else:
        assert spread > 1e-3  # zero padding tells the last planes apart (what the network learned from)
    with pytest.raises(ValueError, match="res_plane_pad"):
        ResidualNet(get_config("residual", res_plane_pad="reflect"))


def test_residual_trains_and_only_the_correction_moves():
    torch.manual_seed(0)
    net = build_model("residual").train()
    ref, nbrs, hom = _batch(B=2, D=8)
    label = torch.full((2, 48, 64), 3)  # a learnable answer: plane 3 everywhere
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], 3e-3)  # 1e-2 oscillates
    losses = []
    for _ in range(6):
        loss = torch.nn.functional.cross_entropy(net(ref, nbrs, hom), label)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0]
    assert float(net.out.weight.detach().abs().sum()) > 0  # the zero layer learned something


def _depth_maps(ws: Workspace, opts: DepthOptions) -> dict[str, np.ndarray]:
    run_depth(ws, ["a.png"], False, opts)
    with np.load(ws.depth_path("a.png")) as z:
        return {k: z[k] for k in z.files if k != "meta"} | {"meta": json.loads(str(z["meta"]))}


def test_an_untrained_residual_model_gives_the_classical_maps_bit_for_bit(posed_ws, tmp_path):
    torch.manual_seed(0)
    weights = save_weights(build_model("residual"), tmp_path / "residual.pt", {"data": "untrained"})
    run_select(posed_ws, SelectOptions())
    other = Workspace(tmp_path / "ws2")
    shutil.copytree(posed_ws.root, other.root)
    base = dict(num_disparities=24, image_height=0, num_neighbors=2)
    cls = _depth_maps(posed_ws, DepthOptions(method="classical", **base))
    res = _depth_maps(other, DepthOptions(method="deepmvs", model=str(weights), **base))
    arrays = [k for k in cls if k != "meta"]
    assert "disparity" in arrays and "confidence" in arrays
    for k in arrays:
        nan = cls[k].dtype.kind == "f"
        assert np.array_equal(cls[k], res[k], equal_nan=nan), k
    assert res["meta"]["method"] == "deepmvs"


def test_the_correction_scale_applies_at_inference_only_and_travels_with_the_weights(tmp_path):
    import dataclasses

    from deepmvs_cli.learning.weights import load_weights

    torch.manual_seed(0)
    net = build_model("residual")
    torch.nn.init.normal_(net.out.weight, std=0.1)
    ref, nbrs, hom = _batch()
    with torch.no_grad():
        scores, visible = net.evidence(ref, nbrs, hom)
        net.eval()
        full = net.grid_logits(ref, scores, visible)
        corr = net.correction(ref, scores, visible)
        assert float(corr.abs().max()) > 0
        net.config = dataclasses.replace(net.config, res_correction_scale=0.25)
        scaled = net.grid_logits(ref, scores, visible)
        assert torch.allclose(scaled, scores / net.classical_temperature + 0.25 * corr, atol=1e-5)
        assert not torch.allclose(scaled, full)
        net.train()  # training always runs at 1: the loss sees the correction as it is
        assert torch.equal(net.grid_logits(ref, scores, visible), full)
    net.eval()
    save_weights(net, tmp_path / "w.pt", {})
    loaded, _ = load_weights(tmp_path / "w.pt")
    assert loaded.config.res_correction_scale == 0.25
    m = get_matcher("deepmvs", model=str(tmp_path / "w.pt"))
    sweep = sweep_from_batch(ref[0], nbrs[0], hom[0])
    assert torch.allclose(m.grid_logits(sweep), scaled[0], atol=1e-4)
    with pytest.raises(ValueError, match="res_correction_scale"):
        dataclasses.replace(net.config, res_correction_scale=1.5)


def test_the_dark_gate_fades_the_correction_in_dark_cells_at_inference_only(tmp_path):
    import dataclasses

    from deepmvs_cli.learning.residual import dark_gate
    from deepmvs_cli.learning.weights import load_weights

    # the gate itself: the mean grey of each cell, ramped between lo and hi
    ref = torch.full((1, 3, 8, 8), -0.5)  # black
    ref[..., 4:] = 0.5  # the right half white
    ref[..., :4, :4] = 0.15 - 0.5  # the top-left quarter at grey 0.15
    g = dark_gate(ref, (2, 2), 0.1, 0.2)
    assert g.shape == (1, 1, 2, 2)
    assert torch.allclose(g[0, 0], torch.tensor([[0.5, 1.0], [0.0, 1.0]]), atol=1e-5)

    torch.manual_seed(0)
    net = build_model("residual")
    torch.nn.init.normal_(net.out.weight, std=0.1)
    ref, nbrs, hom = _batch()
    ref = ref.clone()
    ref[..., :, : ref.shape[-1] // 2] = ref[..., :, : ref.shape[-1] // 2] * 0.05 - 0.47  # a dark left half
    with torch.no_grad():
        scores, visible = net.evidence(ref, nbrs, hom)
        net.eval()
        full = net.grid_logits(ref, scores, visible)
        net.config = dataclasses.replace(net.config, res_dark_lo=0.1, res_dark_hi=0.2)
        gated = net.grid_logits(ref, scores, visible)
        classical = scores / net.classical_temperature
        w = classical.shape[-1]  # the matching grid's width
        # the dark half gets the classical logits, the bright half the corrected ones
        assert torch.allclose(gated[..., : w // 4], classical[..., : w // 4], atol=1e-5)
        assert not torch.allclose(full[..., : w // 4], classical[..., : w // 4], atol=1e-3)
        assert torch.allclose(gated[..., -w // 4 :], full[..., -w // 4 :], atol=1e-5)
        net.train()  # training runs without the calibrations
        assert torch.equal(net.grid_logits(ref, scores, visible), full)
    net.eval()
    save_weights(net, tmp_path / "w.pt", {})
    loaded, _ = load_weights(tmp_path / "w.pt")
    assert (loaded.config.res_dark_lo, loaded.config.res_dark_hi) == (0.1, 0.2)
    m = get_matcher("deepmvs", model=str(tmp_path / "w.pt"))
    sweep = sweep_from_batch(ref[0], nbrs[0], hom[0])
    assert torch.allclose(m.grid_logits(sweep), gated[0], atol=1e-4)
    with pytest.raises(ValueError, match="dark gate"):
        dataclasses.replace(net.config, res_dark_lo=0.3, res_dark_hi=0.2)


def test_a_train_checkpoint_loads_as_weights(tmp_path):
    from deepmvs_cli.learning.checkpoints import save_checkpoint
    from deepmvs_cli.learning.train_config import TRAIN_PRESETS
    from deepmvs_cli.learning.weights import load_weights

    torch.manual_seed(0)
    net = build_model("residual")
    torch.nn.init.normal_(net.out.weight, std=0.1)
    opt = torch.optim.Adam(net.parameters())
    ck = save_checkpoint(tmp_path / "run", net, opt, 7, TRAIN_PRESETS["residual"], {})
    loaded, meta = load_weights(ck)
    assert meta["step"] == 7 and meta["source"] == "train checkpoint"
    for k, v in net.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    m = get_matcher("deepmvs", model=str(ck))
    assert m.config.arch == "residual" and hasattr(m, "grid_log_probs")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(InputError):
        load_weights(tmp_path / "junk.pt")


def _scored_batch(seed: int = 0):
    ref, nbrs, hom = _batch(B=2, N=2, D=12, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    disparity = 0.2 + 0.6 * torch.rand(2, ref.shape[-2], ref.shape[-1], generator=g)
    return {
        "ref": ref,
        "nbrs": nbrs,
        "homographies": hom,
        "disparity": disparity,
        "valid": torch.ones_like(disparity, dtype=torch.bool),
        "max_disparity": torch.ones(2),
    }


def test_validation_scores_after_the_crf_and_probes_logit_scales():
    from deepmvs_cli.learning.validation import validate_refined

    torch.manual_seed(0)
    net = build_model("residual")
    torch.nn.init.normal_(net.out.weight, std=0.2)
    batches = [_scored_batch(0), _scored_batch(3)]
    dev = torch.device("cpu")
    plain = validate_refined(net, batches, dev)
    keys = {"abs_rel", "a1", "far", "gross", "unseen", "gross_unseen"}  # the preset takes the visible share
    assert set(plain) == keys and np.isfinite(plain["abs_rel"])
    assert 0.0 <= plain["far"] <= 1.0 and 0.0 <= plain["gross"] <= 1.0 and 0.0 <= plain["unseen"] <= 1.0
    probed = validate_refined(net, batches, dev, scales=(0.2, 3.0))
    assert probed["abs_rel"] == plain["abs_rel"] and probed["a1"] == plain["a1"]  # scale 1 as used
    singles = {}
    for s in (0.2, 3.0):
        singles[s] = validate_refined(net, batches, dev, scale=s)["abs_rel"]
    singles[1.0] = plain["abs_rel"]
    assert len({round(v, 6) for v in singles.values()}) > 1  # the scale matters on these samples
    want = min(singles, key=singles.get)
    assert probed["best_scale"] == want and probed["best_abs_rel"] == pytest.approx(singles[want])
    cls = validate_refined(net, batches, dev, classical=True)
    assert set(cls) == keys and cls["unseen"] == plain["unseen"]  # the same pixels, whatever the model
    assert cls["abs_rel"] == validate_refined(build_model("residual"), batches, dev)["abs_rel"]


def test_validation_scores_the_dark_pixels_apart():
    """``dark_abs_rel`` / ``dark_gross``: the pooled errors of the pixels whose 7 x 7 mean grey is below
    0.1 (``dark_mask``), reported only where a sample has such pixels."""
    from deepmvs_cli.learning.validation import dark_mask, depth_errors, validate_refined

    rgb = np.full((20, 30, 3), 200, np.uint8)
    rgb[:, :12] = 10  # a dark left part: its 7 x 7 mean stays dark until the window meets bright pixels
    m = dark_mask(rgb)
    assert m[:, :9].all() and not m[:, 9:].any()
    e = depth_errors(np.array([0.5, 0.0, 0.25]), np.array([0.5, 0.5, 0.5]))
    assert e[0] == 0.0 and np.isinf(e[1]) and e[2] == pytest.approx(1.0)  # z 4 against 2: 100 % off

    torch.manual_seed(0)
    net = build_model("residual")
    batches = [_scored_batch(0)]
    assert "dark_abs_rel" not in validate_refined(net, batches, torch.device("cpu"), classical=True)
    batches[0]["ref"][:, :, :, :20] = -0.47  # (grey 8 of 255) the left 20 columns of both samples dark
    out = validate_refined(net, batches, torch.device("cpu"), classical=True)
    assert 14 / 64 <= out["dark"] <= 20 / 64  # about 17 of the 64 columns after the 7 x 7 mean
    assert 0.0 <= out["dark_gross"] <= 1.0 and 0.0 < out["dark_abs_rel"] <= 10.0


def _two_neighbours_one_leaving():
    """Two neighbours: 0 sees every plane, 1 is shifted so far at the last planes that the window falls
    outside it. (ref, nbrs, hom, the sweep of batch item 0)."""
    ref, nbrs, hom = _batch(N=2, D=6)
    hom[0, 1, :, 0, 2] = torch.tensor([4.0, 8.0, 20.0, 60.0, 200.0, 400.0])
    return ref, nbrs, hom, sweep_from_batch(ref[0], nbrs[0], hom[0])


def test_the_visible_share_marks_planes_no_neighbour_sees():
    # neighbour 0 sees every plane; neighbour 1 is shifted so far at the last planes that the window
    # falls outside it: there the share is 1/2, and the score is the visible neighbour's alone
    ref, nbrs, hom, sweep = _two_neighbours_one_leaving()
    for backend in ("opencv", "torch"):
        m = ClassicalMatcher(backend=backend)
        scores, visible = m.grid_evidence(sweep)
        assert torch.equal(scores, m.grid_scores(sweep))  # the same scores as ever
        assert visible.shape == scores.shape and float(visible.min()) >= 0 and float(visible.max()) <= 1
        inner = visible[:, 4:-4, 4:-4]  # (windows at the reference's own corners are never scored)
        assert float(inner[0].min()) == 1.0  # both neighbours cover plane 0
        assert float(visible[5].max()) == 0.5  # neighbour 1 (400 px away) sees nothing there
        assert 0.5 < float(inner[3].mean()) < 1.0  # a partial overlap at 60 px
    # a network without the input refuses nothing; one with it needs it
    net = build_model("residual").eval()
    with pytest.raises(ValueError, match="visible share"):
        net.correction(ref, scores[None])


def _widened(old_settings: dict, new_settings: dict) -> tuple[ResidualNet, ResidualNet]:
    """A trained-like residual network and one with an input more, loaded from its widened state dict
    (the new input's weights zero)."""
    from deepmvs_cli.learning.checkpoints import widen_state

    torch.manual_seed(0)
    old = build_model("residual", **old_settings).eval()
    for p in old.out.parameters():
        torch.nn.init.normal_(p, std=0.1)
    new = build_model("residual", **new_settings).eval()
    assert new.inp.weight.shape[1] == old.inp.weight.shape[1] + 1
    state = dict(old.state_dict())
    added = ["seen_gate.raw"] if new.uses_seen_mass and not old.uses_seen_mass else []
    assert widen_state(new.state_dict(), state) == ["inp.weight", *added]
    new.load_state_dict(state)
    return old, new


def test_a_three_input_checkpoint_resumes_widened_and_unchanged(tmp_path):
    """The visible share was added to a trained network: its checkpoint resumes with the new input's
    weights at zero, so the resumed network answers exactly as the checkpoint did."""
    old, new = _widened(
        dict(res_visibility=False, res_mean=False, res_seen_mass=False),
        dict(res_mean=False, res_seen_mass=False),
    )
    ref, nbrs, hom = _batch(N=2, D=10)
    with torch.no_grad():
        assert torch.equal(new(ref, nbrs, hom), old(ref, nbrs, hom))


def test_the_mean_score_averages_every_neighbour_that_sees_the_voxel():
    # the same two neighbours as above, one at a time: the mean over the seeing neighbours is the sum of
    # each one's score where it sees, over the count of those that see (0 where none does)
    ref, nbrs, hom, sweep = _two_neighbours_one_leaving()
    for backend in ("opencv", "torch"):
        m = ClassicalMatcher(backend=backend)
        scores, visible, mean = m.grid_stats(sweep)
        assert torch.equal(scores, m.grid_scores(sweep)) and torch.equal(visible, m.grid_evidence(sweep)[1])
        one = [m.grid_evidence(sweep_from_batch(ref[0], nbrs[0, [n]], hom[0, [n]])) for n in range(2)]
        total = sum(s * v for s, v in one)  # a single neighbour: score 0 and share 0 where unseen
        count = sum(v for _, v in one)
        assert torch.allclose(mean, total / count.clamp_min(1.0), atol=1e-6)
        assert torch.equal(visible, count / 2)
        seen_once = (count == 1) & (visible > 0)
        assert bool(seen_once.any()) and torch.equal(mean[seen_once], scores[seen_once])  # k = 1: the max
        both = count == 2
        assert bool((mean[both] <= scores[both] + 1e-6).all())  # the mean of two is at most their max
        assert bool((mean[both] < scores[both] - 1e-3).any())


def test_the_mean_input_widens_a_visibility_checkpoint_unchanged():
    """res_mean adds a fifth input to a trained four-input network: zeros at first, the same answers."""
    old, new = _widened(dict(res_mean=False, res_seen_mass=False), dict(res_seen_mass=False))
    assert new.num_extra == 2
    ref, nbrs, hom = _batch(N=3, D=10)
    with torch.no_grad():
        assert torch.equal(new(ref, nbrs, hom), old(ref, nbrs, hom))
        scores, extra = new.evidence(ref, nbrs, hom)
        assert extra.shape == (1, 2, *scores.shape[1:])
        with pytest.raises(ValueError, match="2 evidence channel"):
            new.correction(ref, scores, extra[:, :1])
    with pytest.raises(ValueError, match="res_mean needs res_visibility"):
        build_model("residual", res_visibility=False, res_mean=True)


def test_the_seen_mass_input_and_gate_widen_a_five_input_checkpoint_unchanged():
    """res_seen_mass adds a sixth input (zeros at first) and a gate that starts open: the same answers;
    a closed gate (slope 1) scales the correction by the classical mass on seen planes."""
    from deepmvs_cli.learning.residual import seen_mass

    old, new = _widened(dict(res_seen_mass=False, res_pool=1), dict(res_pool=1))  # the preset takes the mass
    assert new.num_inputs == 6 and old.num_inputs == 5
    ref, nbrs, hom = _batch(N=2, D=10)
    with torch.no_grad():
        assert torch.equal(new(ref, nbrs, hom), old(ref, nbrs, hom))
        scores, extra = new.evidence(ref, nbrs, hom)  # res_pool 1: the mass's grid is the scores' grid
        lp = torch.log_softmax(scores / new.classical_temperature, dim=1)
        mass = seen_mass(lp, extra[:, 0])
        assert mass.shape == (1, *scores.shape[2:]) and bool(((mass >= 0) & (mass <= 1)).all())
        open_corr = new.correction(ref, scores, extra)
        new.seen_gate.raw.fill_(1.0 / new.seen_gate.GAIN)
        closed = new.correction(ref, scores, extra)
        assert torch.allclose(closed, open_corr * mass[:, None], atol=1e-6)
    lp = torch.log_softmax(torch.randn(1, 4, 2, 3), dim=1)
    seen = torch.zeros(1, 4, 2, 3)
    assert torch.equal(seen_mass(lp, seen), torch.zeros(1, 2, 3))  # nothing seen: no mass
    assert torch.allclose(seen_mass(lp, seen + 0.5), torch.ones(1, 2, 3))  # all seen: all of it
    seen[:, :2] = 1.0
    assert torch.allclose(seen_mass(lp, seen), lp.exp()[:, :2].sum(1))
    with pytest.raises(ValueError, match="res_seen_mass needs res_visibility"):
        build_model("residual", res_visibility=False, res_mean=False, res_seen_mass=True)


def test_the_mobilenet_stem_runs_channels_last_and_returns_the_plain_layout_and_values():
    from deepmvs_cli.learning.backbones import MobileNetV2Stem

    torch.manual_seed(0)
    stem = MobileNetV2Stem().eval()
    x = torch.rand(1, 3, 64, 96) - 0.5
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            y = (x + 0.5 - stem.mean) / stem.std
            want4 = stem.features[:4](y)
            want8 = stem.features[4:](want4)
            got4, got8 = stem(x)
    finally:
        torch.set_num_threads(threads)
    assert got4.is_contiguous() and got8.is_contiguous()
    assert torch.allclose(got4, want4, atol=1e-5) and torch.allclose(got8, want8, atol=1e-5)
