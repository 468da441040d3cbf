"""Training data, the training loop, checkpoints and the train CLI (small, fast, generated data only)."""

from __future__ import annotations

import csv
import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from torch import nn

from deepmvs_cli.core.camera import Camera, K_to_colmap
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.learning.checkpoints import init_from, list_checkpoints
from deepmvs_cli.learning.network import build_model
from deepmvs_cli.learning.sampling import (
    Frame,
    FrameSequence,
    SampleOptions,
    depth_to_disparity,
    draw_sample,
    visible_neighbors,
)
from deepmvs_cli.learning.sources import ColmapGTSource, DemonSource, MVSSynthSource
from deepmvs_cli.learning.streams import TrainStream, validation_batches
from deepmvs_cli.learning.synth_source import SynthOptions, SynthSource, synth_sequence
from deepmvs_cli.learning.train import lr_at, train
from deepmvs_cli.learning.train_config import TRAIN_PRESETS, TrainConfig
from deepmvs_cli.learning.validation import forward, label_loss, unseen_labels
from deepmvs_cli.mvs.sweep import disparity_to_label, warp_planes
from helpers import pinhole, render_plane, rot_y, texture

pytestmark = pytest.mark.train  # `make test-fast` skips the training tests

D = 16
TINY_SYNTH = SynthOptions(
    size=(64, 80),
    views=(3, 3),
    extra_views=(1, 1),
    supersample=1,
    room_prob=0.0,
    reuse=2,
    spread_deg=(10, 20),
)
OPT = SampleOptions(patch=(32, 48), num_planes=D, max_neighbors=2)


class TinyNet(nn.Module):
    """A stand-in with DeepMVSNet's forward signature: per-plane |feature difference| cost, max over
    neighbours, a 3x3 head."""

    def __init__(self, num_planes: int = D) -> None:
        super().__init__()
        self.feat = nn.Conv2d(3, 4, 3, padding=1)
        self.head = nn.Conv2d(num_planes, num_planes, 3, padding=1)
        self.scale = nn.Parameter(torch.tensor(4.0))

    def forward(self, ref, nbrs, homographies, ref_full=None, crop_offset=None):  # noqa: ANN001, ANN201
        B, N = nbrs.shape[:2]
        h, w = ref.shape[-2:]
        fr = self.feat(ref)
        costs = []
        for b in range(B):
            per_n = []
            for n in range(N):
                warped, valid = warp_planes(nbrs[b, n], homographies[b, n], (h, w))  # (D, 3, h, w)
                fw = self.feat(warped)
                c = -(fw - fr[b : b + 1]).abs().mean(1) * valid[:, 0]
                per_n.append(c)
            costs.append(torch.stack(per_n).amax(0))
        return self.head(self.scale * torch.stack(costs))


@pytest.fixture(scope="module")
def seq():
    return synth_sequence(11, TINY_SYNTH)


def _plane_sequence(invalid_box=None, sky_rows: int = 0) -> FrameSequence:
    """Three cameras looking at a textured plane at z = 4; optional invalid GT box and 'sky' rows
    (valid disparity 0) in frame 0."""
    rng = np.random.default_rng(0)
    tex = texture(rng)
    K = pinhole(80, 64, 70.0)
    cams = []
    for i, x in enumerate((0.0, 0.3, -0.3)):
        R = rot_y(np.deg2rad(4.0 * i))
        C = np.array([x, 0.0, 0.0])
        cams.append(Camera(K, np.concatenate([R, (-R @ C)[:, None]], 1), 80, 64))
    frames = []
    for k, c in enumerate(cams):
        img = render_plane(c, 4.0, tex)
        v, u = np.mgrid[0:64, 0:80].astype(np.float64)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(c.K).T @ c.R  # world directions
        s = (4.0 - c.center[2]) / rays[..., 2]
        z = (s[..., None] * rays @ c.R.T)[..., 2]
        disp, valid = depth_to_disparity(z.astype(np.float32))
        if k == 0 and invalid_box is not None:
            y0, y1, x0, x1 = invalid_box
            valid[y0:y1, x0:x1] = False
            disp[y0:y1, x0:x1] = 0
        if k == 0 and sky_rows:
            disp[:sky_rows] = 0.0
        frames.append(Frame(img, c, disp, valid))
    return FrameSequence("plane", cams, frames.__getitem__)


# --- samples --------------------------------------------------------------------------------------
def test_sample_shapes_and_label_rule(seq):
    s = draw_sample(seq, 2, np.random.default_rng(1), OPT)
    assert s is not None
    h, w = OPT.patch
    H, W = TINY_SYNTH.size
    assert s["ref"].shape == (3, h, w) and s["ref"].dtype == torch.float32
    assert s["ref_full"].shape == (3, H, W)
    assert s["nbrs"].shape == (2, 3, H, W)
    assert s["homographies"].shape == (2, D, 3, 3)
    assert s["label"].shape == (h, w) and s["label"].dtype == torch.int64
    assert float(s["ref"].min()) >= -0.5 and float(s["ref"].max()) <= 0.5
    top, left = (int(x) for x in s["crop_offset"])
    assert torch.equal(s["ref"], s["ref_full"][:, top : top + h, left : left + w])
    m = float(s["max_disparity"])
    v = s["valid"].numpy()
    expect = disparity_to_label(s["disparity"].numpy(), m, D)
    assert np.array_equal(s["label"].numpy()[v], expect[v])
    assert s["label"].min() >= -1 and s["label"].max() <= D - 1
    # max disparity = image max GT disparity x a factor within the clip range
    top_disp = float(seq.frame(0).disparity.max())
    assert m > 0 and m <= max(float(seq.frame(i).disparity.max()) for i in range(len(seq))) * 2.0 + 1e-6
    assert top_disp > 0


def test_wide_max_disparity_puts_the_scene_in_the_low_planes(seq):
    """max_disp_wide_prob = 1: max disparity = frame max GT disparity x a factor drawn log-uniformly
    in max_disp_wide, so the labels only reach about (D - 1) / factor."""
    opt = dataclasses.replace(OPT, max_disp_wide_prob=1.0, max_disp_wide=(5.0, 8.0))
    factors, tops = [], []
    for k in range(6):
        s = draw_sample(seq, 1, np.random.default_rng(k), opt)
        assert s is not None
        r = int(s["ref_index"])
        top = float(seq.frame(r).disparity[seq.frame(r).valid].max())
        factors.append(float(s["max_disparity"]) / top)
        tops.append(int(s["label"].max()))
    assert all(5.0 - 1e-6 <= f <= 8.0 + 1e-6 for f in factors)
    assert len({round(f, 6) for f in factors}) > 1  # drawn, not fixed
    assert max(tops) <= round((D - 1) / 5.0) + 1
    # the paper rule (default) keeps the factor within max_disp_clip
    s = draw_sample(seq, 1, np.random.default_rng(0), OPT)
    r = int(s["ref_index"])
    f = float(s["max_disparity"]) / float(seq.frame(r).disparity[seq.frame(r).valid].max())
    assert OPT.max_disp_clip[0] - 1e-6 <= f <= OPT.max_disp_clip[1] + 1e-6


def test_plain_surfaces_remove_texture_but_not_geometry():
    textured = synth_sequence(5, TINY_SYNTH).frame(0)
    plain = synth_sequence(5, dataclasses.replace(TINY_SYNTH, plain_prob=1.0)).frame(0)
    assert np.array_equal(textured.disparity, plain.disparity)
    hit = textured.disparity > 0

    def detail(img):  # mean |Laplacian| on surfaces, away from depth edges
        lap = np.abs(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_32F))
        edge = cv2.dilate(cv2.Canny((textured.disparity * 50).astype(np.uint8), 1, 2), np.ones((5, 5)))
        keep = hit & (edge == 0)
        return float(lap[keep].mean())

    assert detail(plain.image) < 0.3 * detail(textured.image)


def test_invalid_gt_is_minus_one_and_sky_is_label_zero():
    seq = _plane_sequence(invalid_box=(0, 64, 0, 8), sky_rows=10)
    opt = SampleOptions(patch=(64, 80), num_planes=D, max_neighbors=2, min_valid=0.5)
    s = None
    for k in range(50):
        s = draw_sample(seq, 2, np.random.default_rng(k), opt)
        if s is not None and int(s["ref_index"]) == 0:
            break
    assert s is not None
    lab = s["label"].numpy()
    assert (lab[:, :8] == -1).all()  # invalid GT is ignored
    assert (lab[:10, 8:] == 0).all()  # disparity 0 (sky) is plane 0
    assert (lab[10:, 8:] > 0).all()


def test_rejects_patches_with_too_little_gt():
    seq = _plane_sequence()
    for i in range(len(seq)):
        seq.frame(i).valid[:, :60] = False  # 75 % of the only 64 x 80 crop of every frame
    opt = SampleOptions(patch=(64, 80), num_planes=D, max_neighbors=1, max_tries=5)
    assert draw_sample(seq, 1, np.random.default_rng(0), opt) is None


def test_homography_of_gt_plane_lands_on_the_same_point(seq):
    """H[label] maps a crop pixel exactly to the neighbour projection of its point on the label's plane,
    within half a plane step of parallax of its GT point, and the neighbour colour there matches."""
    opt = SampleOptions(patch=(32, 48), num_planes=64, max_neighbors=2, photometric=False)
    errs_px, errs_col = [], []
    for k in range(6):
        rng = np.random.default_rng(100 + k)
        s = draw_sample(seq, 2, rng, opt)
        top, left = (int(x) for x in s["crop_offset"])
        step = float(s["max_disparity"]) / (opt.num_planes - 1)
        disp, lab = s["disparity"].numpy(), s["label"].numpy()
        ref_cam = seq.cameras[int(s["ref_index"])]
        ys, xs = np.nonzero(disp > 0.05)
        pick = rng.choice(len(ys), size=min(30, len(ys)), replace=False)
        for n in range(2):
            Hn = s["homographies"][n].double().numpy()
            nbr = seq.frame(int(s["nbr_index"][n]))
            for j in pick:
                y, x = int(ys[j]), int(xs[j])
                d = float(disp[y, x])
                assert abs(lab[y, x] * step - d) <= step / 2 + 1e-6  # the label rule
                q = Hn[lab[y, x]] @ np.array([x, y, 1.0])
                q = q[:2] / q[2]
                ray = np.linalg.inv(ref_cam.K) @ np.array([x + left, y + top, 1.0])
                to_world = ref_cam.world_from_cam()
                uv, z = nbr.camera.project((to_world @ np.append(ray / d, 1.0))[None])
                uvk, _ = nbr.camera.project((to_world @ np.append(ray / (lab[y, x] * step), 1.0))[None])
                assert z[0] > 0
                assert np.allclose(uvk[0], q, atol=1e-2)  # exact for the plane's disparity
                errs_px.append(float(np.linalg.norm(uv[0] - q)))
                if 1 <= q[0] < nbr.camera.width - 2 and 1 <= q[1] < nbr.camera.height - 2:
                    col = cv2.getRectSubPix(nbr.image.astype(np.float32), (1, 1), (float(q[0]), float(q[1])))
                    ref_col = (s["ref"][:, y, x].numpy() + 0.5) * 255
                    errs_col.append(float(np.abs(col[0, 0] - ref_col).mean()))
    assert np.median(errs_px) < 1.0
    assert np.median(errs_col) < 40  # the same surface point (occlusions and texture edges allowed)


def test_visible_neighbors_excludes_cameras_that_do_not_see_the_point():
    K = pinhole(80, 64, 70.0)
    eye = np.eye(3)
    ref = Camera(K, np.concatenate([eye, np.zeros((3, 1))], 1), 80, 64)
    side = Camera(K, np.concatenate([eye, np.array([[-0.2], [0], [0]])], 1), 80, 64)
    behind = Camera(K, np.concatenate([-eye * [1, 1, 1], np.zeros((3, 1))], 1), 80, 64)
    far_right = Camera(K, np.concatenate([eye, np.array([[-50.0], [0], [0]])], 1), 80, 64)
    cams = [ref, side, behind, far_right]
    assert visible_neighbors(cams, 0, 40, 32, 0.25) == [1]
    assert visible_neighbors(cams, 0, 40, 32, 0.0) == [1, 3]  # a point at infinity: translation irrelevant


# --- the stream -----------------------------------------------------------------------------------
def test_stream_is_seeded_and_restartable():
    src = SynthSource(TINY_SYNTH, seed=5)
    a = TrainStream([src], OPT, batch_size=2, seed=5, reuse=2)
    b = TrainStream([SynthSource(TINY_SYNTH, seed=5)], OPT, batch_size=2, seed=5, reuse=2)
    for p in (0, 3):
        x, y = a.batch(p), b.batch(p)
        assert x.keys() == y.keys()
        assert all(torch.equal(x[k], y[k]) for k in x)
    assert x["nbrs"].shape[0] == 2 and x["label"].shape == (2, *OPT.patch)
    other = TrainStream([SynthSource(TINY_SYNTH, seed=6)], OPT, batch_size=2, seed=6, reuse=2).batch(0)
    assert not torch.equal(other["ref"], a.batch(0)["ref"])
    first = next(iter(TrainStream([SynthSource(TINY_SYNTH, seed=5)], OPT, 2, seed=5, start=3, reuse=2)))
    assert torch.equal(first["ref"], a.batch(3)["ref"])


def test_validation_batches_are_fixed():
    v1 = validation_batches(OPT, TINY_SYNTH, 2, patch=(32, 32))
    v2 = validation_batches(OPT, TINY_SYNTH, 2, patch=(32, 32))
    assert len(v1) == 2 and v1[0]["ref"].shape == (1, 3, 32, 32)
    assert all(torch.equal(a["label"], b["label"]) for a, b in zip(v1, v2, strict=True))


# --- loaders --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene():
    from deepmvs_cli.evaluation.synthetic import make_scene

    return make_scene(seed=4, num_views=3, width=80, height=64, supersample=1)


def _check_sample(src, n=1):
    stream = TrainStream(
        [src], SampleOptions(patch=(32, 32), num_planes=D, max_neighbors=n, min_neighbors=n), 1
    )
    b = stream.batch(0)
    assert b["nbrs"].shape[1] == n and b["label"].shape == (1, 32, 32)
    return b


def test_mvs_synth_loader(tmp_path, scene):
    OpenEXR = pytest.importorskip("OpenEXR", reason="writing the test's EXR depth maps needs `openexr`")
    seqdir = tmp_path / "0000"
    for sub in ("images", "depths", "poses"):
        (seqdir / sub).mkdir(parents=True)
    for i, v in enumerate(scene.views):
        cv2.imwrite(str(seqdir / "images" / f"{i:04d}.png"), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
        depth = np.where(v.depth > 0, v.depth, np.inf).astype(np.float32)  # MVS-Synth sky: +inf
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"Y": depth}) as f:
            f.write(str(seqdir / "depths" / f"{i:04d}.exr"))
        Kc = K_to_colmap(v.camera.K)
        ext = np.eye(4)
        ext[:3] = v.camera.cam_from_world
        js = {"extrinsic": ext.tolist(), "f_x": Kc[0, 0], "f_y": Kc[1, 1], "c_x": Kc[0, 2], "c_y": Kc[1, 2]}
        (seqdir / "poses" / f"{i:04d}.json").write_text(json.dumps(js))
    src = MVSSynthSource(tmp_path)
    seq = src.sequence(0)
    assert len(seq) == 3
    f = seq.frame(1)
    assert np.allclose(f.camera.K, scene.views[1].camera.K) and np.allclose(
        f.camera.cam_from_world, scene.views[1].camera.cam_from_world
    )
    sky = scene.views[1].depth == 0
    assert f.valid.all() and (f.disparity[sky] == 0).all()
    assert np.allclose(f.disparity[~sky], 1.0 / scene.views[1].depth[~sky], rtol=1e-5)
    _check_sample(src, 2)
    resized = MVSSynthSource(tmp_path, size=(32, 40)).sequence(0)
    assert resized.frame(0).image.shape == (32, 40, 3) and resized.cameras[0].width == 40


def test_demon_loader(tmp_path, scene):
    d = tmp_path / "mvs_00001"
    d.mkdir()
    Kc = K_to_colmap(scene.views[0].camera.K)
    np.savetxt(d / "cam.txt", Kc)
    np.savetxt(d / "poses.txt", np.stack([v.camera.cam_from_world.ravel() for v in scene.views]))
    for i, v in enumerate(scene.views):
        cv2.imwrite(str(d / f"{i:04d}.jpg"), cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
        np.save(d / f"{i:04d}.npy", v.depth)  # here 0 (sky) means "no GT"
    src = DemonSource(tmp_path)
    f = src.sequence(0).frame(0)
    assert np.array_equal(f.valid, scene.views[0].depth > 0)
    assert np.allclose(f.camera.K, scene.views[0].camera.K)
    b = _check_sample(src, 1)
    assert (b["label"][~b["valid"]] == -1).all()


def test_colmap_gt_loader(tmp_path, scene):
    from deepmvs_cli.evaluation.synthetic import write_scene

    write_scene(scene, tmp_path / "scene")
    src = ColmapGTSource(tmp_path / "scene", tmp_path / "scene" / "depth")
    seq = src.sequence(0)
    assert len(seq) == 3
    f = seq.frame(2)
    assert np.array_equal(f.valid, scene.views[2].depth > 0)
    _check_sample(src, 2)


# --- training -------------------------------------------------------------------------------------
def test_a_few_steps_reduce_the_loss_on_a_fixed_batch(seq):
    torch.manual_seed(0)
    stream = TrainStream([SynthSource(TINY_SYNTH, 3)], OPT, batch_size=2, seed=3)
    batch = stream.batch(0)
    model = TinyNet()
    opt = torch.optim.Adam(model.parameters(), lr=3e-2)
    losses = []
    for _ in range(25):
        loss = label_loss(forward(model, batch), batch["label"])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0], losses


def test_loss_ignores_invalid_pixels():
    logits = torch.randn(1, D, 4, 4)
    lab = torch.full((1, 4, 4), -1, dtype=torch.int64)
    lab[0, 0, 0] = 3
    assert torch.isclose(label_loss(logits, lab), F.cross_entropy(logits[:, :, 0, 0], lab[:, 0, 0]))


def test_weighted_loss_is_the_weighted_mean_over_labelled_pixels():
    logits = torch.randn(2, D, 3, 5)
    lab = torch.randint(0, D, (2, 3, 5))
    lab[0, 0, 0] = -1
    w = torch.rand(2, 3, 5) + 0.1
    per = F.cross_entropy(logits, lab.clamp_min(0), reduction="none")
    ok = (lab >= 0).float()
    want = (per * w * ok).sum() / (w * ok).sum()
    assert torch.isclose(label_loss(logits, lab, w), want)
    assert torch.isclose(label_loss(logits, lab, torch.ones_like(w)), label_loss(logits, lab))


def test_unseen_labels_follow_the_label_plane_homography():
    # neighbour 0: identity at every plane (sees everything); neighbour 1: shifts by 10 x plane pixels
    B, H, W, Dp = 1, 4, 8, 3
    hom = torch.eye(3).repeat(B, 2, Dp, 1, 1)
    for d in range(Dp):
        hom[0, 1, d, 0, 2] = 10.0 * d
    lab = torch.tensor([[[0, 1, 2, -1, 0, 1, 2, 0]] * H])
    assert not unseen_labels(lab, hom, (H, W)).any()  # neighbour 0 sees every label
    only_shift = hom[:, 1:]
    got = unseen_labels(lab, only_shift, (H, W))
    # x + 10 d inside [-0.5, W - 0.5] only at plane 0; unlabelled pixels are never "unseen"
    assert got.tolist() == [[[False, True, True, False, False, True, True, False]] * H]
    behind = only_shift.clone()
    behind[0, 0, :, 2, 2] = -1.0  # the point lands behind the neighbour: not seen
    assert unseen_labels(lab, behind, (H, W))[0, :, [0, 4, 7]].all()


def test_unseen_weight_must_be_positive():
    with pytest.raises(InputError, match="unseen_weight"):
        TrainConfig(unseen_weight=0.0).validate()


def _cfg(**kw):
    base = TrainConfig(
        name="test",
        steps=4,
        batch_size=1,
        lr=1e-2,
        patch=(32, 48),
        num_planes=D,
        max_neighbors=2,
        synth_size=TINY_SYNTH.size,
        synth_views=TINY_SYNTH.views,
        synth_extra_views=TINY_SYNTH.extra_views,
        synth_supersample=1,
        synth_room_prob=0.0,
        synth_reuse=2,
        num_workers=0,
        device="cpu",
        log_every=1,
        val_every=0,
        val_scenes=0,
        checkpoint_every=2,
        seed=7,
    )
    return base.replace(**kw)


def _tiny(seed=0):
    torch.manual_seed(seed)
    return TinyNet()


def test_unseen_weight_changes_the_update_and_logs_the_unseen_share(tmp_path):
    plain = train(_cfg(steps=2), tmp_path / "plain", model=_tiny())
    weighted = train(_cfg(steps=2, unseen_weight=5.0), tmp_path / "weighted", model=_tiny())
    rows = [json.loads(line) for line in (tmp_path / "weighted" / "log.jsonl").read_text().splitlines()]
    shares = [r["unseen"] for r in rows if "unseen" in r]
    assert shares and all(0.0 <= v <= 1.0 for v in shares)
    plain_rows = (tmp_path / "plain" / "log.jsonl").read_text().splitlines()
    assert not any("unseen" in json.loads(line) for line in plain_rows)
    assert max(shares) > 0  # the tiny synthetic samples have border pixels no neighbour sees
    assert weighted.final_loss != pytest.approx(plain.final_loss, rel=1e-9)  # the same samples


def test_correction_l2_must_not_be_negative():
    with pytest.raises(InputError, match="correction_l2"):
        TrainConfig(correction_l2=-1.0).validate()


def test_correction_l2_penalises_the_residual_correction_and_logs_its_mean_square(tmp_path):
    def residual():
        torch.manual_seed(0)
        return build_model("residual")

    plain = train(_cfg(steps=3), tmp_path / "plain", model=residual())
    penalised = train(_cfg(steps=3, correction_l2=10.0), tmp_path / "l2", model=residual())
    rows = [json.loads(line) for line in (tmp_path / "l2" / "log.jsonl").read_text().splitlines()]
    ms = [r["corr_ms"] for r in rows if "corr_ms" in r]
    assert len(ms) == 3 and ms[0] == 0.0 and ms[-1] > 0.0  # the correction starts at exactly zero
    # from step 2 on the penalty's gradient is not zero: the same samples, another update
    assert penalised.final_loss != pytest.approx(plain.final_loss, rel=1e-9)
    plain_rows = [json.loads(line) for line in (tmp_path / "plain" / "log.jsonl").read_text().splitlines()]
    assert all("corr_ms" in r for r in plain_rows if "loss" in r)  # logged with the penalty off too


def test_checkpoint_resume_reproduces_the_uninterrupted_run(tmp_path):
    full = tmp_path / "full"
    r1 = train(_cfg(steps=4), full, model=_tiny())
    part = tmp_path / "part"
    train(_cfg(steps=2), part, model=_tiny())
    assert [int(p.stem[5:]) for p in list_checkpoints(part)] == [2]
    r2 = train(_cfg(steps=4), part, model=_tiny(1), resume=True)  # different init: the checkpoint wins
    assert r2.resumed_from == 2 and r2.steps == 4
    a = torch.load(list_checkpoints(full)[-1], weights_only=True)
    b = torch.load(list_checkpoints(part)[-1], weights_only=True)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    assert a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()
    assert r1.final_loss == pytest.approx(r2.final_loss, rel=1e-6)
    steps = [int(line.split(",")[0]) for line in (part / "log.csv").read_text().splitlines()[1:]]
    assert steps == [1, 2, 3, 4]
    assert (part / "final.pt").exists() and (part / "config.json").exists()
    assert json.loads((part / "log.jsonl").read_text().splitlines()[-1])["step"] == 4


def test_seeded_runs_are_identical_and_validation_is_logged(tmp_path):
    val = validation_batches(_cfg().sample_options(), _cfg().synth_options(), 1, patch=(32, 32))
    ra = train(_cfg(steps=2, val_every=2), tmp_path / "a", model=_tiny(), validation=val)
    rb = train(_cfg(steps=2, val_every=2), tmp_path / "b", model=_tiny(), validation=val)
    assert ra.final_loss == rb.final_loss
    assert set(ra.validation) >= {"val_loss", "val_acc", "val_geo", "val_abs_rel"}
    assert ra.validation == rb.validation
    with open(tmp_path / "a" / "log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert any(r["val_abs_rel"] for r in rows)  # a validation row
    assert (tmp_path / "a" / "best.pt").exists()


def test_init_copies_matching_names(tmp_path):
    a, b = _tiny(0), _tiny(1)
    b.head = nn.Conv2d(D, D, 5, padding=2)  # a different shape: left alone
    torch.save(a.state_dict(), tmp_path / "a.pt")
    before = b.head.weight.clone()
    loaded, left = init_from(b, tmp_path / "a.pt")
    assert "feat.weight" in loaded and torch.equal(b.feat.weight, a.feat.weight)
    assert "head.weight" in left and torch.equal(b.head.weight, before)


def test_config_presets_overrides_and_schedule():
    lite = TRAIN_PRESETS["lite"]
    assert TRAIN_PRESETS["paper-stage1"].lr == 1e-5 and TRAIN_PRESETS["paper-stage1"].grad_clip == 1.0
    assert TRAIN_PRESETS["paper-stage2"].lr == 1e-6 and TRAIN_PRESETS["paper-stage2"].grad_clip == 0.1
    assert TRAIN_PRESETS["paper-stage1"].patch == (64, 64) and TRAIN_PRESETS["paper-stage1"].batch_size == 1
    c = lite.replace(patch="96x160", lr="1e-3", data="synth,demon:/x", image_size="none", photometric="false")
    assert c.patch == (96, 160) and c.lr == 1e-3 and c.data == ("synth", "demon:/x")
    assert c.image_size is None and c.photometric is False
    assert TrainConfig.from_dict(c.to_dict()) == c
    assert c.sample_options().patch == (96, 160) and c.synth_options().size == lite.synth_size
    with pytest.raises(Exception, match="unknown"):
        lite.replace(no_such_field=1)
    assert lr_at(lite, 0) < lr_at(lite, lite.warmup_steps) == pytest.approx(lite.lr)
    assert lr_at(lite, lite.steps) == pytest.approx(lite.lr * lite.min_lr_ratio)


def test_train_cli_with_the_lite_network(tmp_path):
    pytest.importorskip("deepmvs_cli.learning.network")
    from deepmvs_cli.cli.main import cli

    args = ["train", "-o", str(tmp_path / "run"), "--preset", "lite", "--steps", "2", "--workers", "0"]
    args += ["--device", "cpu", "--val-every", "2", "--json"]
    for kv in (
        "num_planes=8",
        "batch_size=1",
        "patch=32x32",
        "val_patch=32x32",
        "val_scenes=1",
        "synth_size=48x64",
        "synth_views=3,3",
        "synth_extra_views=1,1",
        "synth_supersample=1",
        "checkpoint_every=1",
        "max_neighbors=2",
    ):
        args += ["--set", kv]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["steps"] == 2 and out["weights"].endswith("final.pt")
    res2 = CliRunner().invoke(
        cli, ["train", "-o", str(tmp_path / "run"), "--resume", "--steps", "3", "--json"]
    )
    assert res2.exit_code == 0, res2.output
    assert json.loads(res2.stdout)["resumed_from"] == 2
    bad = CliRunner().invoke(cli, ["train", "-o", str(tmp_path / "x"), "--set", "nope=1"])
    assert bad.exit_code == 2 and "unknown" in bad.output


def test_ema_follows_the_recurrence_resumes_and_is_what_is_exported(tmp_path):
    cfg = _cfg(steps=4, ema_decay=0.9, checkpoint_every=1, keep_checkpoints=10)
    out = tmp_path / "run"
    res = train(cfg, out, model=_tiny())
    cks = [torch.load(p, weights_only=True) for p in list_checkpoints(out)]
    assert [c["step"] for c in cks] == [1, 2, 3, 4]
    ema = {k: v.clone() for k, v in _tiny().state_dict().items()}  # starts at the initial weights
    for k, c in enumerate(cks, start=1):
        d = min(0.9, k / (9 + k))
        ema = {n: d * v + (1 - d) * c["model"][n] for n, v in ema.items()}
        for n, v in ema.items():
            assert torch.allclose(c["ema"][n], v, atol=1e-6), (k, n)
    last = cks[-1]
    assert any(not torch.equal(last["ema"][n], last["model"][n]) for n in last["model"])
    exported = torch.load(res.weights, weights_only=True)["state_dict"]
    for n, v in last["ema"].items():
        assert torch.equal(exported[n], v), n  # the final weights are the average
    # a resumed run continues the average exactly
    part = tmp_path / "part"
    train(cfg.replace(steps=2), part, model=_tiny())
    train(cfg, part, model=_tiny(1), resume=True)
    resumed = torch.load(list_checkpoints(part)[-1], weights_only=True)
    for n, v in last["ema"].items():
        assert torch.allclose(resumed["ema"][n], v, atol=1e-6), n
    with pytest.raises(InputError, match="ema_decay"):
        train(cfg.replace(ema_decay=1.0), tmp_path / "bad", model=_tiny())


def test_a_checkpoint_loads_its_averaged_weights(tmp_path):
    from deepmvs_cli.learning.checkpoints import save_checkpoint
    from deepmvs_cli.learning.network import build_model
    from deepmvs_cli.learning.weights import read_weights

    torch.manual_seed(0)
    net, avg = build_model("residual"), build_model("residual")
    torch.nn.init.normal_(avg.out.weight, std=0.1)
    opt = torch.optim.Adam(net.parameters())
    plain = save_checkpoint(tmp_path / "a", net, opt, 3, _cfg(), {})
    with_ema = save_checkpoint(tmp_path / "b", net, opt, 3, _cfg(), {}, ema=avg)
    _, sd, meta = read_weights(plain)
    assert meta["weights"] == "live" and torch.equal(sd["out.weight"], net.state_dict()["out.weight"])
    _, sd, meta = read_weights(with_ema)
    assert meta["weights"] == "ema" and torch.equal(sd["out.weight"], avg.state_dict()["out.weight"])
    assert not torch.equal(sd["out.weight"], net.state_dict()["out.weight"])


def test_resuming_with_other_network_settings_warns(tmp_path, capsys):
    from deepmvs_cli.learning.network import build_model

    torch.manual_seed(0)
    out = tmp_path / "run"
    cfg = _cfg(model="residual", steps=0, checkpoint_every=1)
    net = build_model("residual", res_pool=4)
    from deepmvs_cli.learning.checkpoints import save_checkpoint

    save_checkpoint(out, net, torch.optim.Adam(net.parameters()), 0, cfg, {})
    res = train(cfg, out, model=build_model("residual", res_pool=6), resume=True)
    assert res.resumed_from == 0
    assert "other network settings: res_pool 4 -> 6" in capsys.readouterr().err


def test_far_share_counts_finite_pixels_answered_at_infinity():
    from deepmvs_cli.learning.validation import far_share

    gt = np.array([[0.5, 0.5], [0.5, 0.0]])  # one GT pixel at infinity: not scored
    valid = np.ones((2, 2), bool)
    disp = np.array([[0.004, 0.5], [0.3, 0.0]])  # plane step 0.01: 0.004 rounds to plane 0
    assert far_share(disp, gt, valid, 0.01) == pytest.approx(1 / 3)
    assert far_share(disp, gt, valid & False, 0.01) is None


def test_resuming_a_checkpoint_without_the_visible_share_widens_it(tmp_path, capsys):
    from deepmvs_cli.learning.checkpoints import load_checkpoint, save_checkpoint
    from deepmvs_cli.learning.network import build_model

    torch.manual_seed(0)
    out = tmp_path / "run"
    cfg = _cfg(model="residual", steps=3, checkpoint_every=1, ema_decay=0.9)
    old = build_model("residual", res_visibility=False, res_mean=False, res_seen_mass=False)
    opt = torch.optim.Adam([p for p in old.parameters() if p.requires_grad])
    x = sum((p**2).sum() for p in old.parameters() if p.requires_grad)
    x.backward()
    opt.step()  # Adam moments of the old shapes in the checkpoint
    save_checkpoint(out, old, opt, 2, cfg, {}, ema=old)
    res = train(cfg, out, model=build_model("residual"), resume=True)
    err = capsys.readouterr().err
    assert res.resumed_from == 2
    assert "res_visibility False -> True" in err and "res_mean False -> True" in err
    assert "res_seen_mass False -> True" in err and "inp.weight, seen_gate.raw widened" in err
    ck = load_checkpoint(out / "checkpoints" / "step_00000003.pt")
    assert ck["model"]["inp.weight"].shape[1] == 6 and ck["ema"]["inp.weight"].shape[1] == 6
    assert "seen_gate.raw" in ck["model"] and "seen_gate.raw" in ck["ema"]
    groups = ck["optimizer"]["param_groups"]
    assert len(groups[0]["params"]) == len([p for p in old.parameters() if p.requires_grad]) + 1


def test_gross_share_counts_pixels_off_by_more_than_half_their_depth():
    from deepmvs_cli.learning.validation import gross_share

    gt = np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.0]])  # disparities; the last pixel is at infinity
    valid = np.ones((2, 3), bool)
    # depths 2 m; predicted 2 m, 2.5 m (25 % off), 5 m (150 % off), 1.25 m (37.5 % off), infinity
    disp = np.array([[0.5, 0.4, 0.2], [0.8, 0.0, 0.3]])
    assert gross_share(disp, gt, valid) == pytest.approx(2 / 5)
    assert gross_share(disp, gt, valid, limit=0.2) == pytest.approx(4 / 5)
    assert gross_share(disp, gt, valid & False) is None


def test_unseen_mask_reads_the_visible_share_at_each_pixels_label_plane():
    from deepmvs_cli.learning.validation import unseen_mask

    # 3 planes on a 2 x 2 grid; the reference is 4 x 4 (each grid cell covers 2 x 2 pixels)
    vis = torch.ones(3, 2, 2)
    vis[2] = 0.0  # plane 2 is seen by no neighbour anywhere
    vis[1, 0, 1] = 0.0  # plane 1 is unseen in the top-right cell only
    label = np.array([[0, 1, 1, 2], [1, 1, 1, 1], [2, 2, -1, 0], [1, 0, 0, 1]])
    m = unseen_mask(vis, label)
    want = np.zeros((4, 4), bool)
    want[0, 2] = want[0, 3] = want[1, 2] = want[1, 3] = True  # plane 1 in the top-right cell, plane 2 there
    want[2, 0] = want[2, 1] = True  # plane 2 in the bottom-left cell
    assert (m == want).all()
    assert not m[2, 2]  # unlabelled pixels are never counted
