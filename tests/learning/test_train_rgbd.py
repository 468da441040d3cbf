"""The posed-rgbd training source (train/ format), inference-like neighbour / range rules, held-out
validation and the lite2 training settings (generated data only)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.core.settings import SelectOptions
from deepmvs_cli.learning.sampling import Frame, SampleOptions, fit_camera, fit_frame
from deepmvs_cli.learning.sources import PosedRGBDSource, make_source
from deepmvs_cli.learning.streams import TrainStream, holdout_batches
from deepmvs_cli.learning.train import train
from deepmvs_cli.learning.train_config import TRAIN_PRESETS, TrainConfig

pytestmark = pytest.mark.train  # `make test-fast` skips the training tests

D = 16
OPT = SampleOptions(patch=(32, 48), num_planes=D, max_neighbors=2, min_valid=0.5, image_size=(64, 80))


@pytest.fixture(scope="module")
def scene():
    from deepmvs_cli.evaluation.synthetic import make_scene

    return make_scene(seed=4, num_views=5, width=96, height=72, supersample=1)


def write_sequence(folder, views, duplicate_first: bool = False) -> None:
    """Views in the train/ format: rgb/*.jpg, depth/*.png (uint16 mm, 0 = invalid), K.txt, poses."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    views = list(views) + ([views[0]] if duplicate_first else [])
    for i, v in enumerate(views):
        cv2.imwrite(str(folder / "rgb" / f"{i:06d}.jpg"), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
        mm = np.where(v.depth > 0, np.round(v.depth * 1000), 0).astype(np.uint16)
        cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), mm)
    np.savetxt(folder / "K.txt", views[0].camera.K)
    np.savetxt(folder / "cam_from_world.txt", np.stack([v.camera.cam_from_world.ravel() for v in views]))


@pytest.fixture(scope="module")
def root(tmp_path_factory, scene):
    r = tmp_path_factory.mktemp("rgbd")
    write_sequence(r / "seq_a", scene.views)
    write_sequence(r / "seq_b", scene.views[::-1], duplicate_first=True)
    return r


def test_fit_camera_keeps_pixels_on_their_rays():
    K = np.array([[100.0, 0, 59.5], [0, 100.0, 19.5], [0, 0, 1]])
    cam = Camera(K, np.c_[np.eye(3), [0.1, 0.0, 0.0]], 120, 40)  # wide: scaled to cover, sides cut
    fit, scaled, (x0, y0) = fit_camera(cam, (32, 40))
    assert scaled == (32, 96) and (x0, y0) == (28, 0) and (fit.width, fit.height) == (40, 32)
    pts = np.array([[0.3, -0.1, 2.0], [-0.05, 0.08, 3.0]])
    uv_fit, _ = fit.project(pts)
    uv, _ = cam.project(pts)
    # array-index convention: u_scaled + 0.5 = (u + 0.5) * s, then the crop shifts by x0
    s = 32 / 40
    assert np.allclose(uv_fit, (uv + 0.5) * s - 0.5 - [x0, y0], atol=1e-9)
    img = np.zeros((40, 120, 3), np.uint8)
    f = fit_frame(Frame(img, cam, np.ones((40, 120), np.float32), np.ones((40, 120), bool)), (32, 40))
    assert f.image.shape == (32, 40, 3) and f.valid.shape == (32, 40) and np.array_equal(f.camera.K, fit.K)


def test_reads_the_train_format(root, scene):
    src = PosedRGBDSource(root / "seq_a", size=(72, 96), options=OPT)
    seq = src.sequence(0)
    assert len(seq) == 5
    f = seq.frame(2)
    v = scene.views[2]
    assert np.allclose(f.camera.K, v.camera.K) and np.allclose(
        f.camera.cam_from_world, v.camera.cam_from_world
    )
    ok = v.depth > 0
    assert np.array_equal(f.valid, ok)
    assert np.allclose(1.0 / f.disparity[ok], v.depth[ok], atol=6e-4)  # millimetre PNG
    both = PosedRGBDSource(root, size=(64, 80), options=OPT, exclude=("seq_b",))
    assert [e[0].split("/")[-1] for e in both.entries] == ["seq_a"]
    with pytest.raises(InputError, match="does not exist"):
        PosedRGBDSource(root / "nope")


def test_bad_pose_file_is_one_clear_error(tmp_path, scene):
    write_sequence(tmp_path / "s", scene.views)
    (tmp_path / "s" / "cam_from_world.txt").write_text("1 0 0 0\n")
    with pytest.raises(InputError, match="cam_from_world.txt"):
        PosedRGBDSource(tmp_path / "s", options=OPT).sequence(0)


def test_neighbours_follow_the_select_rules(root):
    src = PosedRGBDSource(root / "seq_b", size=(64, 80), options=OPT)
    seq = src.sequence(0)
    sel = seq.selector
    last = len(seq) - 1  # a copy of frame 0 (same pose): no baseline, never a neighbour of it
    ranked = sel.neighbors(0, seq.frame(0))
    assert last not in ranked and ranked
    pts = sel.points(0, seq.frame(0))
    shares = [seq.cameras[i].sees(pts).mean() for i in ranked]
    assert shares == sorted(shares, reverse=True) and min(shares) >= OPT.select_min_overlap


def test_range_rules_sparse_points_and_fixed(root):
    src = PosedRGBDSource(
        root / "seq_a", size=(64, 80), options=dataclasses.replace(OPT, fixed_range_prob=0.0)
    )
    seq = src.sequence(0)
    f = seq.frame(0)
    nb = seq.selector.neighbors(0, f)[:2]
    got = seq.selector.max_disparity(0, f, nb, np.random.default_rng(0))
    pts = seq.selector.points(0, f)
    z = f.camera.to_cam(pts)[:, 2]
    sel = SelectOptions()
    assert got == pytest.approx(np.quantile(1.0 / z, sel.quantile) * sel.stretch, rel=0.05)
    fixed = PosedRGBDSource(
        root / "seq_a", size=(64, 80), options=dataclasses.replace(OPT, fixed_range_prob=1.0)
    )
    s2 = fixed.sequence(0)
    vals = [s2.selector.max_disparity(0, s2.frame(0), nb, np.random.default_rng(i)) for i in range(20)]
    lo, hi = OPT.fixed_range
    assert all(lo <= v <= hi for v in vals) and len(set(vals)) > 1


def test_stream_batches_mix_sequences_of_one_size(root):
    src = make_source(f"posed-rgbd:{root}", OPT, None, 0)  # type: ignore[arg-type]
    b = TrainStream([src], OPT, batch_size=3, seed=1).batch(0)
    assert b["ref"].shape == (3, 3, 32, 48) and b["nbrs"].shape[-2:] == (64, 80)
    assert (b["label"] < D).all() and (b["label"] >= -1).all() and b["valid"].float().mean() >= 0.5


def test_holdout_batches_are_fixed_and_use_the_sparse_rule(root):
    a = holdout_batches(root, "seq_a", OPT, 3, patch=(32, 32))
    b = holdout_batches(root, "seq_a", OPT, 3, patch=(32, 32))
    assert len(a) == 3 and all(np.array_equal(x["label"], y["label"]) for x, y in zip(a, b, strict=True))


def _holdout_cfg(root, **kw):
    """A 2-step run on the posed-rgbd ``root`` validating on its sequence ``seq_b`` every 2 steps."""
    from test_train import _cfg

    base = dict(
        steps=2,
        data=(f"posed-rgbd:{root}",),
        holdout="seq_b",
        holdout_samples=2,
        val_every=2,
        image_size=(64, 80),
        min_valid=0.5,
        val_patch=(32, 32),
    )
    return _cfg(**{**base, **kw})


def test_training_validates_on_the_held_out_sequence(tmp_path, root):
    from test_train import _tiny

    cfg = _holdout_cfg(root, crop_neighbors=True)
    res = train(cfg, tmp_path / "run", model=_tiny(), validation=[])
    assert np.isfinite(res.validation["hold_abs_rel"])
    log = (tmp_path / "run" / "log.csv").read_text()
    assert "hold_abs_rel" in log.splitlines()[0]
    with pytest.raises(InputError, match="no posed-rgbd data source"):
        train(cfg.replace(holdout="nope"), tmp_path / "run2", model=_tiny(), validation=[])


def test_a_residual_run_scores_the_held_out_sequence_after_the_crf(tmp_path, root):
    from deepmvs_cli.learning.network import build_model
    from deepmvs_cli.learning.validation import SCALE_PROBES

    torch.manual_seed(0)
    net = build_model("residual")
    torch.nn.init.normal_(net.out.weight, std=0.2)
    cfg = _holdout_cfg(root, model="residual", lr=1e-6, holdout_wide=True)
    v = train(cfg, tmp_path / "run", model=net, validation=[]).validation
    for k in ("hold_crf_abs_rel", "hold_classical_abs_rel", "hold_crf_best_abs_rel"):
        assert np.isfinite(v[k]), k
    # the same frames with wide neighbours: other samples, so other scores (classical too)
    for k in ("hold_wide_crf_abs_rel", "hold_wide_classical_abs_rel"):
        assert np.isfinite(v[k]), k
    assert v["hold_wide_classical_abs_rel"] != v["hold_classical_abs_rel"]
    assert 0.0 <= v["hold_wide_crf_unseen"] <= 1.0
    for k in (
        "hold_crf_far",
        "hold_classical_far",
        "hold_crf_gross",
        "hold_classical_gross",
        "hold_crf_unseen",
    ):
        assert 0.0 <= v[k] <= 1.0, k
    for k in ("hold_crf_gross_unseen", "hold_classical_gross_unseen"):  # nan when no pixel is unseen
        assert not v[k] < 0.0 and not v[k] > 1.0, k
    assert v["hold_crf_best_scale"] in SCALE_PROBES and v["hold_crf_best_abs_rel"] <= v["hold_crf_abs_rel"]
    header = (tmp_path / "run" / "log.csv").read_text().splitlines()[0].split(",")
    assert {
        "hold_crf_abs_rel",
        "hold_crf_best_scale",
        "hold_crf_best_abs_rel",
        "hold_crf_far",
        "hold_crf_gross",
        "hold_crf_unseen",
        "hold_crf_gross_unseen",
        "hold_wide_crf_abs_rel",
        "hold_wide_classical_abs_rel",
    } <= set(header)


def test_resuming_with_other_validation_samples_chooses_best_afresh(tmp_path, root, capsys):
    from test_train import _tiny

    cfg = _holdout_cfg(root, checkpoint_every=2)
    out = tmp_path / "run"
    first = train(cfg, out, model=_tiny(), validation=[])
    assert first.best_validation["step"] == 2
    again = train(cfg.replace(steps=4), out, model=_tiny(), validation=[], resume=True)
    assert "chosen afresh" not in capsys.readouterr().err
    assert again.best_validation["step"] in (2, 4)  # compared with the step-2 score
    other = train(
        cfg.replace(steps=6, holdout_patch=(48, 64)), out, model=_tiny(), validation=[], resume=True
    )
    assert "validation samples changed" in capsys.readouterr().err
    assert other.best_validation["step"] == 6  # the first score on the new samples is the best so far


def test_lite2_presets_and_their_checks(tmp_path):
    cfg = TRAIN_PRESETS["lite2"]
    assert cfg.model == "lite2" and cfg.backbone_init == "imagenet" and cfg.holdout
    with pytest.raises(InputError, match="one weight per data source"):
        cfg.validate()  # two weights, one default source: the user must name the data
    cfg.replace(data=("posed-rgbd:x", "synth")).validate()
    with pytest.raises(InputError, match="freeze"):
        train(
            TrainConfig(name="t", steps=1, freeze=("nothing.",), val_every=0, val_scenes=0, num_workers=0),
            tmp_path / "run",
        )


def test_wide_neighbour_draws_reach_beyond_the_best_ranked(root):
    from deepmvs_cli.learning.sampling import draw_sample

    def drawn(prob: float) -> set[tuple[int, int]]:
        opt = dataclasses.replace(OPT, select_pool=0, select_wide_prob=prob, fixed_range_prob=0.0)
        seq = PosedRGBDSource(root / "seq_b", size=(64, 80), options=opt).sequence(0)
        out = set()
        for i in range(40):
            s = draw_sample(seq, 1, np.random.default_rng(i), opt)
            if s is not None:
                r = int(s["ref_index"])
                n = int(s["nbr_index"][0])
                out.add((r, n))
                assert n in seq.selector.neighbors(r, seq.frame(r))  # always within select's rules
        return out

    best = drawn(0.0)
    seq = PosedRGBDSource(root / "seq_b", size=(64, 80), options=OPT).sequence(0)
    assert all(n == seq.selector.neighbors(r, seq.frame(r))[0] for r, n in best)  # the best one only
    wide = drawn(1.0)
    assert any(n != seq.selector.neighbors(r, seq.frame(r))[0] for r, n in wide)


def test_cover_crops_reach_the_frame_border_as_often_as_its_interior():
    from deepmvs_cli.learning.sampling import crop_origin

    rng = np.random.default_rng(0)
    H, h, n = 60, 16, 40_000
    cover = np.zeros(H)
    uniform = np.zeros(H)
    for _ in range(n):
        y = crop_origin(rng, H, h, "cover")
        assert 0 <= y <= H - h
        cover[y : y + h] += 1
        y = crop_origin(rng, H, h, "uniform")
        uniform[y : y + h] += 1
    interior = cover[h:-h].mean()
    # the border rows: as often as the interior with "cover"; h times less with "uniform"
    assert cover[0] == pytest.approx(interior, rel=0.05) and cover[-1] == pytest.approx(interior, rel=0.05)
    assert uniform[0] == pytest.approx(uniform[h:-h].mean() / h, rel=0.15)
    assert cover.max() <= 2.05 * interior  # rows near the border at most twice
    with pytest.raises(InputError, match="crop_position"):
        crop_origin(rng, H, h, "edges")


def test_held_out_samples_do_not_depend_on_the_training_draw_rules(root):
    from deepmvs_cli.learning.streams import holdout_batches

    a = holdout_batches(root, "seq_b", OPT, 3, (64, 80))  # whole frames, as the residual preset scores
    b = holdout_batches(
        root, "seq_b", dataclasses.replace(OPT, crop_position="cover", select_wide_prob=1.0), 3, (64, 80)
    )
    assert len(a) == len(b) == 3
    for x, y in zip(a, b, strict=True):
        for k in ("ref", "nbrs", "homographies", "label", "nbr_index", "ref_index"):
            assert torch.equal(x[k], y[k]), k


def test_wide_held_out_samples_draw_beyond_the_best_neighbours(root):
    from deepmvs_cli.learning.streams import holdout_batches

    seq = PosedRGBDSource(root / "seq_b", size=(64, 80), options=OPT).sequence(0)
    opt = dataclasses.replace(OPT, min_neighbors=1, max_neighbors=1, select_pool=0)
    best = holdout_batches(root, "seq_b", opt, 8, (64, 80))
    wide = holdout_batches(root, "seq_b", opt, 8, (64, 80), wide=True)
    again = holdout_batches(root, "seq_b", opt, 8, (64, 80), wide=True)
    for x, y in zip(wide, again, strict=True):  # fixed samples in either mode
        assert torch.equal(x["nbr_index"], y["nbr_index"]) and torch.equal(x["ref"], y["ref"])

    def first(b):
        r = int(b["ref_index"][0])
        return r, int(b["nbr_index"][0, 0]), seq.selector.neighbors(r, seq.frame(r))

    assert all(n == ranked[0] for _, n, ranked in map(first, best))
    assert all(n in ranked for _, n, ranked in map(first, wide))
    assert any(n != ranked[0] for _, n, ranked in map(first, wide))
