import numpy as np
import torch

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.settings import DepthOptions
from deepmvs_cli.mvs.matchers.classical import ClassicalMatcher
from deepmvs_cli.mvs.stages import map_pixels
from deepmvs_cli.mvs.sweep import (
    build_sweep,
    capped_size,
    decode_volume,
    disparity_to_label,
    encode_volume,
    map_size,
    plane_disparities,
    sweep_homographies,
    warp_planes,
)
from helpers import pinhole, render_plane, rot_y, texture


def _pair():
    K = pinhole()
    ref = Camera(K, np.c_[np.eye(3), np.zeros(3)], 160, 120)
    R = rot_y(0.05)
    nbr = Camera(K, np.c_[R, [-0.3, 0.05, 0.02]], 160, 120)
    return ref, nbr


def test_plane_disparities_use_d_minus_one_step():
    d = plane_disparities(2.0, 100)
    assert d[0] == 0 and np.isclose(d[-1], 2.0) and np.isclose(d[1], 2.0 / 99)
    assert disparity_to_label(np.array([0.0, 2.0, 1.0, 5.0]), 2.0, 100).tolist() == [0, 99, 50, 99]


def test_homography_matches_direct_projection():
    ref, nbr = _pair()
    rng = np.random.default_rng(0)
    uv = rng.uniform([0, 0], [159, 119], size=(50, 2))
    disps = np.array([0.0, 0.1, 0.5, 1.3])
    Hs = sweep_homographies(ref, nbr, disps)
    for d, H in zip(disps, Hs, strict=True):
        q = np.c_[uv, np.ones(len(uv))] @ H.T
        q = q[:, :2] / q[:, 2:]
        if d == 0:  # a point at infinity: direction only
            dirs = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(ref.K).T
            p = (dirs @ nbr.relative_to(ref)[0].T) @ nbr.K.T
            direct = p[:, :2] / p[:, 2:]
        else:
            X = (np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(ref.K).T) / d  # ref camera = world here
            direct, _ = nbr.project(X)
        np.testing.assert_allclose(q, direct, atol=1e-8)


def test_warp_outside_is_zero_and_masked():
    ref, nbr = _pair()
    img = torch.full((3, 120, 160), 0.25)
    H = torch.from_numpy(sweep_homographies(ref, nbr, np.array([0.0, 1.0])))
    H[1, :2, 2] += 1000.0  # shift everything outside the neighbour
    out, valid = warp_planes(img, H, (120, 160))
    assert valid[0].float().mean() > 0.8
    assert not valid[1].any() and torch.all(out[1] == 0)
    assert torch.allclose(out[0][valid[0].expand(3, -1, -1)], torch.tensor(0.25))


def test_behind_camera_is_invalid():
    ref, _ = _pair()
    behind = Camera(ref.K, np.c_[rot_y(np.pi), np.zeros(3)], 160, 120)  # looks backwards
    H = torch.from_numpy(sweep_homographies(ref, behind, np.array([0.5])))
    _, valid = warp_planes(torch.ones(3, 120, 160) * 0.1, H, (120, 160))
    assert not valid.any()


def test_uint8_storage_roundtrip_keeps_outside_exact():
    vol = torch.rand(4, 3, 8, 8) - 0.5
    valid = torch.rand(4, 1, 8, 8) > 0.3
    vol = vol * valid
    v2, m2 = decode_volume(encode_volume(vol, valid))
    assert torch.equal(m2, valid)
    assert torch.all(v2[~valid.expand_as(v2)] == 0)
    assert (v2 - vol).abs().max() <= 0.5 / 254 + 1e-6


def test_sweep_of_textured_plane_picks_its_plane():
    rng = np.random.default_rng(1)
    tex = texture(rng)
    ref, nbr = _pair()
    nbr2 = Camera(ref.K, np.c_[rot_y(-0.04), [0.25, -0.1, 0.0]], 160, 120)
    depth = 2.5
    imgs = [render_plane(c, depth, tex) for c in (ref, nbr, nbr2)]
    D, max_disp = 64, 1.0
    sweep = build_sweep(imgs[0], ref, imgs[1:], [nbr, nbr2], max_disp, D, image_height=None)
    lp = ClassicalMatcher()(sweep)
    assert lp.shape == (D, 120, 160)
    np.testing.assert_allclose(lp.exp().sum(0).numpy(), 1.0, atol=1e-4)
    label = lp.argmax(0)
    true = round(1 / depth / max_disp * (D - 1))
    inner = label[10:-10, 10:-10]
    assert (inner - true).abs().le(1).float().mean() > 0.95


def test_classical_is_order_invariant():
    rng = np.random.default_rng(2)
    tex = texture(rng)
    ref, nbr = _pair()
    nbr2 = Camera(ref.K, np.c_[rot_y(-0.04), [0.25, -0.1, 0.0]], 160, 120)
    nbr3 = Camera(ref.K, np.c_[rot_y(0.02), [0.0, 0.3, 0.0]], 160, 120)
    cams = [nbr, nbr2, nbr3]
    imgs = [render_plane(c, 3.0, tex) for c in [ref, *cams]]
    a = ClassicalMatcher()(build_sweep(imgs[0], ref, imgs[1:], cams, 1.0, 32, None))
    order = [2, 0, 1]
    b = ClassicalMatcher()(
        build_sweep(imgs[0], ref, [imgs[1 + i] for i in order], [cams[i] for i in order], 1.0, 32, None)
    )
    assert torch.allclose(a, b, atol=1e-5)


def test_image_height_shrinks_but_never_enlarges():
    rng = np.random.default_rng(4)
    ref, nbr = _pair()  # 160 x 120
    imgs = [render_plane(c, 2.0, texture(rng)) for c in (ref, nbr)]
    big = build_sweep(imgs[0], ref, imgs[1:], [nbr], 1.0, 8, image_height=540)
    assert big.hw == (120, 160) and big.ref_camera.height == 120  # not enlarged to 720 x 540
    small = build_sweep(imgs[0], ref, imgs[1:], [nbr], 1.0, 8, image_height=60)
    assert small.hw == (60, 80) and small.nbr_cameras[0].height == 60
    K = small.ref_camera.K  # array-index pixel centres: c' + 0.5 = (c + 0.5) / 2
    np.testing.assert_allclose([K[0, 0], K[1, 1]], [ref.K[0, 0] / 2, ref.K[1, 1] / 2], rtol=1e-6)
    np.testing.assert_allclose(K[:2, 2] + 0.5, (ref.K[:2, 2] + 0.5) / 2, rtol=1e-6)


def _phone_sweep(width: int, height: int, options: DepthOptions):
    """A sweep of a (width x height) phone photo and its neighbour, sized as `depth` sizes it."""
    K = np.array(
        [[0.8 * max(width, height), 0, width / 2], [0, 0.8 * max(width, height), height / 2], [0, 0, 1]]
    )
    ref = Camera(K, np.c_[np.eye(3), np.zeros(3)], width, height)
    nbr = Camera(K, np.c_[rot_y(0.05), [-0.3, 0.05, 0.02]], width, height)
    img = np.zeros((height, width, 3), np.uint8)
    return build_sweep(
        img, ref, [img], [nbr], 1.0, 4, options.image_height or None, "cpu", map_pixels(options)
    )


def test_portrait_and_landscape_photos_give_maps_of_the_same_size():
    """The default caps the pixel count: a 1080 x 1920 portrait photo gets the landscape one's map,
    transposed (the height cap of old gave it 304 x 540, 0.16 MP), with at least 0.4 MP."""
    opts = DepthOptions()
    portrait, landscape = _phone_sweep(1080, 1920, opts), _phone_sweep(1920, 1080, opts)
    assert portrait.hw == landscape.hw[::-1]
    h, w = portrait.hw
    assert 0.4e6 <= h * w <= opts.max_megapixels * 1e6 and h > w
    assert portrait.ref_camera.height == h and portrait.nbr_cameras[0].width == w
    assert abs(w / h - 1080 / 1920) < 2 / h  # aspect kept
    # 4:3 too (a phone's main camera), either way round
    assert _phone_sweep(3024, 4032, opts).hw == _phone_sweep(4032, 3024, opts).hw[::-1]
    # an explicit --image-height wins: the height cap (a portrait map is then narrower)
    assert _phone_sweep(1080, 1920, DepthOptions(image_height=540)).hw == (540, 304)
    assert _phone_sweep(1920, 1080, DepthOptions(image_height=540)).hw == (540, 960)
    # 0 keeps the size, whichever option says it
    assert _phone_sweep(1080, 1920, DepthOptions(image_height=0)).hw == (1920, 1080)
    assert _phone_sweep(1080, 1920, DepthOptions(max_megapixels=None)).hw == (1920, 1080)


def test_map_size_is_the_size_build_sweep_gives():
    """One rule: the sizes ``depth`` estimates its memory from are the sweep's (views_at_once)."""
    for w, h in [(1080, 1920), (1920, 1080), (640, 480), (2832, 2128), (300, 200)]:
        for opts in (DepthOptions(), DepthOptions(image_height=540), DepthOptions(image_height=0)):
            want = map_size(h, w, opts.image_height or None, map_pixels(opts))
            assert _phone_sweep(w, h, opts).hw == want
            assert want[0] <= h and want[1] <= w  # never enlarged
    assert map_size(400, 600, image_height=540) == (400, 600)
    assert map_size(1080, 1920, image_height=540) == (540, 960)
    assert map_size(1920, 1080, max_pixels=0.52e6) == capped_size(1920, 1080, 0.52e6)
    assert map_size(1920, 1080) == (1920, 1080)


def test_capped_size_never_enlarges_and_stays_under_the_cap():
    assert capped_size(480, 640, 0.52e6) == (480, 640)
    for h, w in [(1080, 1920), (2128, 2832), (1063, 780), (100, 10000)]:
        for cap in (0.3e6, 0.52e6, 0.8e6):
            ch, cw = capped_size(h, w, cap)
            assert ch * cw <= cap and (ch, cw) != (h, w)
            assert (ch + 1) * (cw + 1) > cap  # the largest such size, up to the rounding
            assert capped_size(w, h, cap) == (cw, ch)


def test_normalize_image_takes_a_read_only_image_without_warning_or_writing_to_it():
    import warnings

    from deepmvs_cli.mvs.sweep import normalize_image

    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    img.flags.writeable = False  # as the depth stage's image cache hands them out
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = normalize_image(img)
    assert t.shape == (3, 2, 3) and t.dtype == torch.float32
    assert torch.allclose(t, torch.from_numpy(img.copy()).permute(2, 0, 1).float() / 255.0 - 0.5)
    assert np.array_equal(img, np.arange(18, dtype=np.uint8).reshape(2, 3, 3))
