"""The DeepMVS network, its weight files and the matcher (small random models; no trained weights needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.learning import weights as W
from deepmvs_cli.learning.grids import crop_neighbors, stride_matrix, translation_matrix, upsample_to
from deepmvs_cli.learning.model_config import MODEL_PRESETS, ModelConfig, get_config
from deepmvs_cli.learning.network import build_model
from deepmvs_cli.mvs.matchers import get_matcher
from deepmvs_cli.mvs.matchers.learned import DeepMVSMatcher, axis_tiles
from deepmvs_cli.mvs.sweep import build_sweep, warp_planes, warp_stack
from helpers import pinhole, render_plane, rot_y, texture

# a paper-architecture network with tiny widths (same code paths, VGG included) for fast tests
SMALL_PAPER = dict(
    num_planes=4,
    pair_channels=6,
    match_channels=(6, 6),
    enc_channels=(8, 6),
    unet_channels=6,
    vgg_buffer=(3, 3, 3, 3, 3),
    dec_channels=(8, 8),
    head_channels=8,
)


def _small_paper(**over) -> torch.nn.Module:
    net = build_model("paper", **{**SMALL_PAPER, **over})
    net.vgg.loaded = True  # random VGG weights are fine here
    return net


def _sweep(w: int = 96, h: int = 64, planes: int = 4, n: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    K = pinhole(w, h, 150.0 * w / 160)
    ref = Camera(K, np.c_[np.eye(3), np.zeros(3)], w, h)
    tex = texture(rng)
    cams = [Camera(K, np.c_[rot_y(0.03 * (i + 1)), [-0.15 * (i + 1), 0.04, 0.0]], w, h) for i in range(n)]
    imgs = [render_plane(c, 3.0, tex) for c in cams]
    return build_sweep(render_plane(ref, 3.0, tex), ref, imgs, cams, 0.6, planes, None)


def _batch(sweep, n: int | None = None):
    """(ref (1,3,H,W), nbrs (1,N,3,H,W), homographies (1,N,D,3,3) float32) from a sweep."""
    n = sweep.num_neighbors if n is None else n
    nb = torch.stack(sweep.nbr_images[:n])[None]
    hs = torch.stack(sweep.homographies[:n])[None].float()
    return sweep.ref_image[None], nb, hs


def _fake_vgg(path: Path, seed: int = 0) -> Path:
    """A torchvision-shaped VGG-19 state_dict (the whole net, classifier included), small random weights."""
    g = torch.Generator().manual_seed(seed)
    shapes = build_model("paper").vgg.conv_shapes()
    sd = {
        k: torch.randn(s, generator=g) * (0.05 if k.endswith("weight") else 0.01) for k, s in shapes.items()
    }
    sd.update({"features.32.weight": torch.zeros(512, 512, 3, 3), "classifier.0.bias": torch.zeros(4096)})
    torch.save(sd, path)
    return path


# --- architecture -----------------------------------------------------------------------------------
def test_parameter_counts_match_the_paper():
    paper, stage1, lite = build_model("paper"), build_model("paper-stage1"), build_model("lite")
    n2, n1, nl = paper.num_trainable(), stage1.num_trainable(), lite.num_trainable()
    print(f"trainable parameters: paper {n2:,}  paper-stage1 {n1:,}  lite {nl:,}")
    assert abs(n2 - 10.38e6) / 10.38e6 < 0.01
    assert abs(n1 - 7.95e6) / 7.95e6 < 0.01
    assert nl < 1.5e6
    # VGG-19 is frozen: not a parameter, not saved, but moves with the model
    assert sum(p.numel() for p in paper.parameters()) == n2
    assert not any(k.startswith("vgg") for k in paper.state_dict())
    assert sum(b.numel() for b in paper.vgg.buffers()) > 15e6
    assert stage1.vgg is None and lite.vgg is None


def test_model_config_round_trip_and_unknown_keys():
    cfg = get_config("lite", num_planes=16)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown ModelConfig keys: bogus"):
        ModelConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ValueError):
        ModelConfig(name="x", arch="nope")
    assert set(MODEL_PRESETS) >= {"paper", "paper-stage1", "lite"}
    assert MODEL_PRESETS["paper"].size_multiple == 16 and MODEL_PRESETS["lite"].size_multiple == 1


def test_warp_stack_equals_sweep_warp():
    sw = _sweep()
    a, va = warp_planes(sw.nbr_images[1], sw.homographies[1], sw.hw)
    b, vb = warp_stack(sw.nbr_images[1][None], sw.homographies[1][None], sw.hw)
    assert torch.allclose(a, b[0].transpose(0, 1), atol=1e-5)
    assert torch.equal(va, vb[0].transpose(0, 1) > 0)


def test_stride_matrix_and_upsampling_follow_the_pixel_convention():
    S = stride_matrix(4)
    u = torch.tensor([[-0.5, 1.5, 5.5], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    assert torch.allclose((S @ u)[0], torch.tensor([-0.5, 0.0, 1.0], dtype=torch.float64))
    ramp = torch.arange(10.0).view(1, 1, 1, 10).expand(1, 1, 3, 10)  # value = feature column u'
    up = upsample_to(ramp, 4, (12, 40))[0, 0, 1]
    cols = torch.arange(40.0)
    inner = (cols > 2) & (cols < 37)
    assert torch.allclose(up[inner], ((cols + 0.5) / 4 - 0.5)[inner], atol=1e-5)


def test_lite_feature_warp_is_pixel_exact():
    # a neighbour that is the reference shifted by 8 pixels: ref pixel u = neighbour pixel u + 8. Warping the
    # neighbour's 1/4-resolution features with S H S^-1 must give the reference's features (the CNN is
    # shift-equivariant for multiples of 4, so any half-pixel convention error would show).
    torch.manual_seed(0)
    net = build_model("lite", num_planes=2).eval()
    img = torch.rand(1, 3, 64, 96) - 0.5
    nbr = torch.zeros_like(img)
    nbr[..., 8:] = img[..., :-8]
    H = translation_matrix(8, 0)
    S = stride_matrix(4)
    with torch.no_grad():
        fr = net.match_proj(net.features(img))
        fn = net.match_proj(net.features(nbr))
        warped, valid = warp_stack(fn, (S @ H @ torch.linalg.inv(S))[None, None], fr.shape[-2:])
    inner = (slice(None), slice(None), 0, slice(4, -4), slice(4, -6))
    assert valid[inner].all()
    assert torch.allclose(warped[inner], fr[:, :, slice(4, -4), slice(4, -6)], atol=1e-4)
    # the 1/4 grid is centred (pixel j at 4 j + 1.5): with mirror-symmetric kernels, mirroring the image
    # mirrors the features exactly -- which fails for an off-centre grid (e.g. 3x3 stride-2 convs)
    with torch.no_grad():
        for m in [*net.features, net.match_proj]:
            if isinstance(m, torch.nn.Conv2d):
                m.weight.copy_((m.weight + m.weight.flip(-1)) / 2)
        a = net.match_proj(net.features(img.flip(-1)))
        b = net.match_proj(net.features(img)).flip(-1)
    assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("preset", ["lite", "paper", "paper-stage1"])
def test_forward_backward_and_order_invariance(preset):
    torch.manual_seed(0)
    over = SMALL_PAPER if preset == "paper" else ({"num_planes": 4} if preset == "lite" else {})
    if preset == "paper-stage1":
        over = {k: v for k, v in SMALL_PAPER.items() if k not in ("vgg_buffer", "enc_channels")}
    net = build_model(preset, **over)
    if net.vgg is not None:
        net.vgg.loaded = True
    D = net.config.num_planes
    sw = _sweep(64, 48 if preset == "lite" else 32, D, n=3)
    ref, nb, hs = _batch(sw)
    ref2 = torch.cat([ref, ref.flip(-1)])  # B = 2
    nb2, hs2 = torch.cat([nb, nb.flip(1)]), torch.cat([hs, hs.flip(1)])
    logits = net(ref2, nb2, hs2)
    assert logits.shape == (2, D, *ref.shape[-2:])
    label = torch.randint(-1, D, (2, *ref.shape[-2:]))
    F.cross_entropy(logits, label, ignore_index=-1).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    with torch.no_grad():
        perm = net(ref, nb[:, [2, 0, 1]], hs[:, [2, 0, 1]])
        assert torch.allclose(logits[:1], perm, atol=1e-4)


def test_any_number_of_neighbours():
    torch.manual_seed(0)
    for net in (build_model("lite", num_planes=4).eval(), _small_paper().eval()):
        sw = _sweep(32, 32, 4, n=2)
        ref, nb, hs = _batch(sw)
        with torch.no_grad():
            one = net(ref, nb[:, :1], hs[:, :1])
            many = net(ref, nb[:, [0, 1] * 8], hs[:, [0, 1] * 8])  # N = 16 (duplicates: max unchanged)
            two = net(ref, nb, hs)
        assert one.shape == many.shape == (1, 4, 32, 32)
        assert torch.allclose(many, two, atol=1e-5)


def test_paper_needs_sides_divisible_by_16():
    net = build_model("paper", **SMALL_PAPER)
    ref, nb, hs = torch.zeros(1, 3, 40, 32), torch.zeros(1, 1, 3, 40, 32), torch.eye(3).repeat(1, 1, 4, 1, 1)
    with pytest.raises(ValueError, match="divisible by 16"):
        net(ref, nb, hs)


def test_lite_ignores_a_neighbour_that_sees_nothing():
    torch.manual_seed(0)
    net = build_model("lite", num_planes=4).eval()
    ref, nb, hs = _batch(_sweep(64, 48, 4, n=2))
    away = hs[:, :1].clone()
    away[..., 0, 2] += 1e4  # everything maps outside this neighbour
    with torch.no_grad():
        base = net(ref, nb, hs)
        more = net(ref, torch.cat([nb, nb[:, :1]], 1), torch.cat([hs, away], 1))
    assert torch.allclose(base, more, atol=1e-5)


def test_crop_neighbors_keeps_the_result():
    torch.manual_seed(0)
    net = build_model("lite", num_planes=8).eval()
    sw = _sweep(160, 128, 8, n=2)
    y0, x0, s = 32, 48, 48
    hs = torch.stack([h @ translation_matrix(x0, y0) for h in sw.homographies])[None]
    nb = torch.stack(sw.nbr_images)[None]
    crop = sw.ref_image[None, :, y0 : y0 + s, x0 : x0 + s]
    c, hc, off = crop_neighbors(nb, hs, (s, s), margin=24)
    assert c.shape[-1] < 160 and (off % 4 == 0).all()
    with torch.no_grad():
        assert torch.allclose(net(crop, nb, hs), net(crop, c, hc), atol=1e-4)


# --- weights ------------------------------------------------------------------------------------------
def test_save_and_load_weights_round_trip(tmp_path):
    torch.manual_seed(0)
    net = build_model("lite", num_planes=4)
    p = W.save_weights(net, tmp_path / "m.pt", {"iterations": 3, "data": "synthetic"})
    raw = torch.load(p, weights_only=True)
    assert raw["config"]["name"] == "lite" and raw["meta"]["iterations"] == 3
    net2, meta = W.load_weights(p)
    assert net2.config == net.config and meta == {"iterations": 3, "data": "synthetic"}
    ref, nb, hs = _batch(_sweep(32, 32, 4, n=1))
    with torch.no_grad():
        assert torch.equal(net.eval()(ref, nb, hs), net2(ref, nb, hs))
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(InputError):
        W.load_weights(tmp_path / "junk.pt")
    with pytest.raises(InputError, match="not found"):
        W.load_weights(tmp_path / "missing.pt")


def test_vgg_weights_load_locally_and_never_download(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "th"))
    net = build_model("paper", **SMALL_PAPER)
    with pytest.raises(InputError) as e:
        W.load_vgg19(net)
    msg = str(e.value)
    assert (
        "--vgg-weights" in msg and str(tmp_path / "th" / "hub" / "checkpoints" / "vgg19-dcbb9e9d.pth") in msg
    )
    with pytest.raises(InputError, match="--vgg-weights"):
        W.load_vgg19(net, tmp_path / "nope.pth")
    # the torch hub cache location is found by default
    default = W.default_vgg_path()
    default.parent.mkdir(parents=True)
    _fake_vgg(default)
    assert W.load_vgg19(net) == default and net.vgg.loaded
    sd = torch.load(default, weights_only=True)
    assert torch.equal(net.vgg.features[28].weight, sd["features.28.weight"])
    # wrong shapes are refused
    sd["features.0.weight"] = torch.zeros(64, 3, 5, 5)
    torch.save(sd, tmp_path / "bad.pth")
    with pytest.raises(InputError, match="wrong shape"):
        W.load_vgg19(net, tmp_path / "bad.pth")


def test_vgg_input_modes_differ():
    net = build_model("paper", **SMALL_PAPER)
    ref = torch.rand(1, 3, 32, 32) - 0.5
    with pytest.warns(RuntimeWarning, match="load_vgg19"):
        net.vgg_features(ref, (32, 32), None)
    net.vgg.loaded = True
    a = net.vgg_features(ref, (32, 32), None)
    net.config = get_config(net.config, vgg_input="raw")
    b = net.vgg_features(ref, (32, 32), None)
    assert [t.shape[1:] for t in a] == [(64, 32, 32), (128, 16, 16), (256, 8, 8), (512, 4, 4), (512, 2, 2)]
    assert not torch.allclose(a[0], b[0])


def _authors_shapes(stage: int, D: int = 100) -> dict[str, tuple[int, ...]]:
    """The authors' state_dict names and shapes, written out from phuang17/DeepMVS python/model.py."""
    convs = {"layer_0.0": (64, 3, 5, 5), "layer_1.0": (96, 128, 5, 5), "layer_1.2": (32, 96, 5, 5)}
    convs["layer_1.4"] = (4, 32, 5, 5)
    if stage == 1:
        convs.update({"layer_PT.0": (400, 4 * D, 3, 3), "layer_PT.2": (800, 400, 3, 3)})
    else:
        convs.update({"layer_2_e1x.0": (200, 4 * D, 3, 3), "layer_2_e1x.2": (100, 200, 3, 3)})
        for s in (2, 4, 8, 16):
            convs.update({f"layer_2_e{s}x.0": (100, 100, 2, 2), f"layer_2_e{s}x.2": (100, 100, 3, 3)})
        for s, c in ((1, 64), (2, 128), (4, 256), (8, 512), (16, 512)):
            convs[f"layer_b{s}x.0"] = (64 if s == 1 else 100, c, 1, 1)
        convs.update({"layer_2_d16x.0": (100, 200, 3, 3), "layer_2_d16x.2": (100, 100, 3, 3)})
        for s in (8, 4, 2):
            convs.update({f"layer_2_d{s}x.0": (100, 300, 3, 3), f"layer_2_d{s}x.2": (100, 100, 3, 3)})
        convs.update({"layer_2_d1x.0": (400, 264, 3, 3), "layer_2_d1x.2": (800, 400, 3, 3)})
    convs.update({"layer_3.0": (400, 800, 3, 3), "layer_3.2": (D, 400, 3, 3)})
    out = {}
    for k, s in convs.items():
        out[f"{k}.weight"] = s
        out[f"{k}.bias"] = (s[0],)
    return out


@pytest.mark.parametrize("stage", [1, 2])
def test_authors_checkpoint_naming_loads(tmp_path, stage):
    shapes = _authors_shapes(stage)
    assert W.authors_state_dict_shapes("paper" if stage == 2 else "paper-stage1") == shapes
    g = torch.Generator().manual_seed(stage)
    sd = {f"module.{k}": torch.randn(s, generator=g) * 0.01 for k, s in shapes.items()}  # DataParallel prefix
    path = tmp_path / "DeepMVS_final.model"
    torch.save(sd, path)
    net = W.load_authors_checkpoint(path)
    assert net.config.vgg_input == "raw" and net.config.num_planes == 100
    assert net.config.aggregation == ("plain" if stage == 1 else "unet")
    assert torch.equal(net.state_dict()["layer_3.2.weight"], sd["module.layer_3.2.weight"])
    net2, meta = W.load_weights(path)  # the generic loader recognises the naming too
    assert meta["source"] == "authors" and net2.config == net.config
    del sd["module.layer_3.0.bias"]
    torch.save(sd, path)
    with pytest.raises(InputError, match="missing layer_3.0.bias"):
        W.load_authors_checkpoint(path)


def test_stage2_initialises_from_stage1():
    s1, s2 = build_model("paper-stage1"), build_model("paper")
    names = W.init_from(s2, s1.state_dict())
    assert {n.split(".")[0] for n in names} == {"layer_0", "layer_1", "layer_3"}
    assert torch.equal(s2.layer_1[0].weight, s1.layer_1[0].weight)


# --- the matcher ------------------------------------------------------------------------------------
def test_lite_matcher_without_weights_says_how_to_pass_them(monkeypatch):
    import deepmvs_cli.mvs.matchers.learned as dm

    monkeypatch.setattr(dm, "shipped_weights", lambda preset="lite": None)  # as on a checkout without them
    with pytest.raises(InputError, match="--model PATH"):
        DeepMVSMatcher("lite")
    with pytest.raises(InputError, match="--model PATH"):
        get_matcher("deepmvs", model="paper")
    with pytest.raises(InputError, match="neither a preset"):
        DeepMVSMatcher("no/such/file.pt")


def test_the_python_default_matcher_is_the_command_lines():
    """``get_matcher("deepmvs")`` without a model is the shipped residual network, as ``deepmvs depth``
    (it was the old ``lite`` for Python callers)."""
    from deepmvs_cli.core.settings import DEFAULT_MODEL
    from deepmvs_cli.mvs.matchers.learned import ResidualMatcher, shipped_weights

    assert DEFAULT_MODEL == "residual"
    m = get_matcher("deepmvs")
    assert isinstance(m, ResidualMatcher) and m.config.arch == "residual"
    assert shipped_weights() is not None and shipped_weights().stem == "residual"


def test_lite_matcher_log_probs_and_stored_sweep(tmp_path):
    torch.manual_seed(0)
    path = W.save_weights(build_model("lite", num_planes=4), tmp_path / "lite.pt", {})
    m = get_matcher("deepmvs", model=str(path), device="cpu")
    assert m.name == "deepmvs"
    sw = _sweep(64, 48, 4, n=3)
    lp = m(sw)
    assert lp.shape == (4, 48, 64) and lp.dtype == torch.float32
    assert torch.allclose(lp.exp().sum(0), torch.ones(48, 64), atol=1e-5)
    # the matcher's running max equals the batched forward
    ref, nb, hs = _batch(sw)
    with torch.no_grad():
        full = m.net(ref, nb, torch.stack(sw.homographies)[None])
    assert torch.allclose(lp, torch.log_softmax(full[0], 0), atol=1e-4)
    with pytest.raises(InputError, match="planes"):
        m(_sweep(64, 48, 6, n=1))
    sw.stored = [sw.warp(n) for n in range(3)]
    with pytest.raises(InputError, match="deepmvs depth"):
        m(sw)


def test_paper_tiled_and_full_inference_agree(tmp_path):
    torch.manual_seed(0)
    net = build_model("paper", **SMALL_PAPER)
    path = W.save_weights(net, tmp_path / "small.pt", {})
    vgg = _fake_vgg(tmp_path / "vgg.pth")
    sw = _sweep(144, 96, 4, n=3)
    far = sw.homographies[0].clone()
    far[:, 0, 2] += 1e5  # a fourth neighbour that sees nothing: skipped
    sw.nbr_images.append(sw.nbr_images[0])
    sw.homographies.append(far)
    kw = dict(vgg_weights=vgg, tile=64, stride=32)
    tiled = DeepMVSMatcher(str(path), mode="tiled", **kw)
    full = DeepMVSMatcher(str(path), mode="full", **kw)
    assert tiled.net.vgg.loaded
    a, b = tiled.logits(sw), full.logits(sw)
    diff = (a - b).abs()
    print(f"tiled vs full: max {diff.max():.4f} mean {diff.mean():.5f} logit std {a.std():.3f}")
    # the U-Net sees the whole tile, so the 8-pixel zero-padding band of tiled patch matching leaks in a bit
    assert diff.mean() < 0.05 * a.std() and diff.max() < a.std()
    assert (a.argmax(0) == b.argmax(0)).float().mean() > 0.95
    # a tile's kept centre equals the network run on that tile (margin logic, VGG crop, skipping)
    y0, x0, s = 32, 64, 64
    ref = sw.ref_image[None]
    nb = torch.stack(sw.nbr_images)[None]
    hs = torch.stack([h @ translation_matrix(x0, y0) for h in sw.homographies])[None]
    with torch.no_grad():
        direct = tiled.net(ref[..., y0 : y0 + s, x0 : x0 + s], nb[:, :3], hs[:, :3].float(), ref, (y0, x0))
    assert torch.allclose(a[:, y0 + 16 : y0 + 48, x0 + 16 : x0 + 48], direct[0, :, 16:48, 16:48], atol=1e-4)
    # a stored sweep (warped RGB) gives the same as warping on the fly
    sw.stored = [tuple(t for t in sw.warp(n)) for n in range(4)]
    assert torch.allclose(tiled.logits(sw), a, atol=1e-4)


def test_stage1_tiled_and_full_inference_are_identical(tmp_path):
    # stage 1 has a 12-pixel receptive radius (< the 16-pixel tile border): both modes must agree exactly
    torch.manual_seed(0)
    over = {k: v for k, v in SMALL_PAPER.items() if k not in ("vgg_buffer", "enc_channels")}
    path = W.save_weights(build_model("paper-stage1", **over), tmp_path / "s1.pt", {})
    sw = _sweep(112, 80, 4, n=2)
    a = DeepMVSMatcher(str(path), mode="tiled", tile=64, stride=32).logits(sw)
    b = DeepMVSMatcher(str(path), mode="full", tile=64, stride=32).logits(sw)
    assert torch.allclose(a, b, atol=1e-4)


def test_axis_tiles_cover_the_image_once():
    assert axis_tiles(540, 128, 64)[-1] == (412, 128, 480, 540)
    for length in (540, 810, 128, 130, 100, 200, 48):
        cover = []
        for start, size, lo, hi in axis_tiles(length, 128, 64):
            assert start <= lo < hi <= start + size <= length and size % 16 == 0
            cover += range(lo, hi)
        assert cover == list(range(length))
