"""Evaluation metrics and ``deepmvs eval`` on small generated data (known answers)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.camera import Camera, K_to_colmap
from deepmvs_cli.evaluation.metrics import disparity_completeness, geometric_error, photometric_error
from deepmvs_cli.evaluation.runs import group_of, image_metrics, plot_completeness, summarise
from helpers import pinhole, render_plane, rot_y, texture

W, H = 128, 96


def _plane_depth(cam: Camera, z_world: float) -> np.ndarray:
    v, u = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T @ cam.R
    s = (z_world - cam.center[2]) / rays[..., 2]
    return (s[..., None] * rays @ cam.R.T)[..., 2].astype(np.float32)


def _pair(seed: int = 0, z: float = 3.0, baseline: float = 0.3):
    tex = texture(np.random.default_rng(seed))
    K = pinhole(W, H, 100.0)
    cams = []
    for i in range(2):
        R = rot_y(np.deg2rad(-3.0 * i))
        C = np.array([baseline * i, 0.05 * i, 0.0])
        cams.append(Camera(K, np.concatenate([R, (-R @ C)[:, None]], 1), W, H))
    imgs = [render_plane(c, z, tex) for c in cams]
    depths = [_plane_depth(c, z) for c in cams]
    return imgs, cams, depths


def _write_demon(folder, seed: int, z: float):
    imgs, cams, depths = _pair(seed, z)
    folder.mkdir(parents=True)
    np.savetxt(folder / "cam.txt", K_to_colmap(cams[0].K))  # DeMoN's K: pixel-edge convention
    np.savetxt(folder / "poses.txt", np.stack([c.cam_from_world.ravel() for c in cams]))
    for i, (im, d) in enumerate(zip(imgs, depths, strict=True)):
        cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        np.save(folder / f"{i:04d}.npy", d)


# --- metrics --------------------------------------------------------------------------------------
def test_perfect_prediction_has_zero_error():
    imgs, cams, depths = _pair()
    gt = depths[0]
    m = image_metrics(
        1.0 / gt,
        gt,
        min_depth=0.5,
        max_depth=10.0,
        ref_image=imgs[0],
        ref_camera=cams[0],
        nbr_images=imgs[1:],
        nbr_cameras=cams[1:],
    )
    assert m["geo"] == pytest.approx(0.0, abs=1e-6)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-6) and m["rmse"] == pytest.approx(0.0, abs=1e-5)
    assert m["a1"] == 1.0 and m["a3"] == 1.0
    assert np.allclose(m["completeness"], 1.0)
    assert m["photo_n"] > 0.6 * W * H
    assert m["photo"] < 0.15  # the test texture aliases a little: not exactly 0
    off, _ = photometric_error(imgs[0], cams[0], 0.9 / gt, imgs[1:], cams[1:])
    assert m["photo"] < 0.7 * off
    # a wrong prediction is worse everywhere
    bad = image_metrics(
        np.full_like(gt, 1.0),
        gt,
        min_depth=0.5,
        max_depth=10.0,
        ref_image=imgs[0],
        ref_camera=cams[0],
        nbr_images=imgs[1:],
        nbr_cameras=cams[1:],
    )
    assert bad["geo"] > 0.5 and bad["abs_rel"] > 0.5 and bad["photo"] > 3 * m["photo"]


def test_gt_mask_and_resizing():
    gt = np.full((8, 10), 2.0, np.float32)
    gt[0] = 0.0  # no GT
    gt[1] = 20.0  # beyond max_depth
    pred = np.full((4, 5), 0.5, np.float32)  # half resolution, resized by nearest
    m = image_metrics(pred, gt, min_depth=0.5, max_depth=10.0)
    assert m["n"] == 60 and m["geo"] == pytest.approx(0.0, abs=1e-7)
    assert geometric_error(np.zeros(3), np.ones(3), np.zeros(3, bool)) != geometric_error(
        np.zeros(3), np.ones(3), np.ones(3, bool)
    )


def test_disparity_completeness_is_monotone_and_exact():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.1, 2.0, (40, 50))
    pred = gt + rng.normal(0, 0.05, gt.shape)
    pred[:5] = np.nan  # no prediction: never complete
    mask = np.ones_like(gt, bool)
    mask[:, :3] = False
    t = np.linspace(0.0, 0.3, 31)
    c = disparity_completeness(pred, gt, mask, t)
    assert np.all(np.diff(c) >= 0) and c[0] == 0.0 and 0 < c[-1] <= 1
    err = np.abs(pred - gt)[mask]
    assert c[10] == pytest.approx(np.mean(np.nan_to_num(err, nan=np.inf) < t[10]))
    assert c[-1] == pytest.approx(np.mean(np.isfinite(err)), abs=0.01)


def test_rephotography_needs_the_right_disparity():
    imgs, cams, depths = _pair(seed=1)
    good, n = photometric_error(imgs[0], cams[0], 1.0 / depths[0], imgs[1:], cams[1:])
    far, _ = photometric_error(imgs[0], cams[0], np.zeros_like(depths[0]), imgs[1:], cams[1:])
    assert n > 0 and good < 0.5 * far
    none, n0 = photometric_error(imgs[0], cams[0], np.full_like(depths[0], np.nan), imgs[1:], cams[1:])
    assert n0 == 0 and np.isnan(none)


def test_sparsification_ranks_pixels_by_confidence():
    from deepmvs_cli.evaluation.metrics import sparsification

    rng = np.random.default_rng(0)
    gt = rng.uniform(1.0, 5.0, (40, 50))
    err = rng.uniform(0.0, 0.4, gt.shape)
    pred = gt * (1 + err)  # abs_rel per pixel = err
    honest = sparsification(pred, gt, -err, max_depth=10.0)  # confidence falls as the error grows
    assert honest[-1] == pytest.approx(err.mean())
    assert all(b >= a for a, b in zip(honest, honest[1:], strict=False))
    assert honest[0] < 0.25 * honest[-1]  # the most confident 10 % carry the smallest errors
    liar = sparsification(pred, gt, err, max_depth=10.0)
    assert liar[0] > 1.5 * liar[-1]
    unmasked = sparsification(
        pred, np.where(gt > 4.5, 0.0, gt), -err, max_depth=10.0
    )  # GT-less pixels are not scored
    assert unmasked[-1] == pytest.approx(err[gt <= 4.5].mean())


def test_groups_summary_and_plot(tmp_path):
    assert [group_of(n) for n in ("mvs_test_00043", "sun3d_00004", "rgbd_1", "scenes11_x", "view_0")] == [
        "mvs",
        "sun3d",
        "rgbd",
        "scenes11",
        "other",
    ]
    t = (0.01, 0.05)
    rows = [
        {"name": "mvs_1", "group": "mvs", "method": "a", "metrics": {"geo": 1.0, "completeness": [0.2, 0.4]}},
        {"name": "mvs_2", "group": "mvs", "method": "a", "metrics": {"geo": 3.0, "completeness": [0.4, 0.6]}},
        {
            "name": "rgbd_1",
            "group": "rgbd",
            "method": "a",
            "metrics": {"geo": 5.0, "completeness": [0.0, 1.0]},
        },
        {"name": "mvs_1", "group": "mvs", "method": "b", "metrics": {"geo": 0.5, "completeness": [0.5, 0.5]}},
    ]
    s = summarise(rows, t)
    assert s["methods"] == ["a", "b"]
    assert s["mean"]["a"]["geo"] == pytest.approx(3.0) and s["mean"]["a"]["images"] == 3
    assert s["groups"]["mvs"]["a"]["geo"] == pytest.approx(2.0) and "b" not in s["groups"]["rgbd"]
    assert s["completeness"]["a"] == pytest.approx([0.2, 2.0 / 3.0])
    p = plot_completeness(s["completeness"], t, tmp_path / "c.png", "test")
    img = cv2.imread(str(p))
    assert img is not None and img.shape == (480, 720, 3) and (img < 250).any()


# --- the CLI --------------------------------------------------------------------------------------
def test_eval_cli_on_demon_format_samples(tmp_path):
    data = tmp_path / "data"
    _write_demon(data / "mvs_00001", seed=2, z=3.0)
    _write_demon(data / "sun3d_00002", seed=3, z=2.0)
    args = ["eval", "--demon", str(data), "--method", "classical", "--image-height", str(H)]
    args += ["--num-disparities", "64", "-o", str(tmp_path / "out")]
    res = CliRunner().invoke(cli, [*args, "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    s = out["summary"]
    assert s["methods"] == ["classical"] and set(s["groups"]) == {"mvs", "sun3d"}
    mean = s["mean"]["classical"]
    assert mean["images"] == 2 and mean["abs_rel"] < 0.25 and mean["a1"] > 0.85, mean
    assert mean["geo"] < 0.1 and mean["photo"] < 0.5
    curve = s["completeness"]["classical"]
    assert len(curve) == len(s["thresholds"]) and all(b >= a for a, b in zip(curve, curve[1:], strict=False))
    assert (tmp_path / "out" / "completeness.png").exists() and (tmp_path / "out" / "results.json").exists()
    sp = s["sparsification"]["classical"]  # the maps carry a confidence: a curve, its plot, the 50 % point
    assert len(sp) == len(s["sparsification_fractions"]) == 10 and sp[-1] == pytest.approx(mean["abs_rel"])
    assert mean["abs_rel@conf50"] == pytest.approx(sp[4])
    assert (tmp_path / "out" / "sparsification.png").exists()
    table = CliRunner().invoke(cli, [*args, "--limit", "1", "--no-rephoto"])
    assert table.exit_code == 0, table.output
    assert "classical" in table.stdout and "abs_rel" in table.stdout and "sparsification" in table.stdout


def test_eval_cli_on_a_workspace_with_gt(tmp_path):
    from deepmvs_cli.core.workspace import Workspace, write_npz
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from deepmvs_cli.sfm.select import run_select

    imgs, cams, depths = _pair(seed=4)
    ws = Workspace(tmp_path / "ws")
    names = ["a.png", "b.png"]
    write_posed_workspace(ws, PosedSample(names, imgs, cams, list(depths)))
    run_select(ws)
    gt = tmp_path / "gt"
    gt.mkdir()
    for n, c, d in zip(names, cams, depths, strict=True):
        np.save(gt / f"{n}.npy", d)
        small = c.resized(W // 2, H // 2)  # a depth map at half the resolution, with its own K
        disp = cv2.resize(1.0 / d, (W // 2, H // 2), interpolation=cv2.INTER_NEAREST)
        write_npz(
            ws.depth_path(n), disparity=disp.astype(np.float32), K=small.K, cam_from_world=c.cam_from_world
        )
    res = CliRunner().invoke(
        cli, ["eval", "-w", str(ws.root), "--gt", str(gt), "-o", str(tmp_path / "o"), "--json"]
    )
    assert res.exit_code == 0, res.output
    mean = json.loads(res.stdout)["summary"]["mean"]["workspace"]
    assert mean["images"] == 2 and mean["geo"] < 0.01 and mean["abs_rel"] < 0.02 and mean["photo"] < 0.15
    bad = CliRunner().invoke(cli, ["eval", "-w", str(ws.root)])
    assert bad.exit_code == 2 and "--gt" in bad.output


def test_eval_cli_puts_methods_and_models_side_by_side(tmp_path):
    pytest.importorskip("deepmvs_cli.mvs.matchers.learned")
    from deepmvs_cli.learning.network import build_model
    from deepmvs_cli.learning.weights import save_weights

    _write_demon(tmp_path / "data" / "rgbd_00001", seed=5, z=2.5)
    for i in range(2):
        save_weights(build_model("lite", num_planes=16), tmp_path / f"m{i}.pt", {"test": i})
    args = ["eval", "--demon", str(tmp_path / "data"), "--method", "classical", "--method", "deepmvs"]
    args += ["--model", str(tmp_path / "m0.pt"), "--model", str(tmp_path / "m1.pt"), "--device", "cpu"]
    args += [
        "--image-height",
        str(H),
        "--num-disparities",
        "16",
        "--no-crf",
        "-o",
        str(tmp_path / "o"),
        "--json",
    ]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)["summary"]
    assert s["methods"] == ["classical", "deepmvs:m0", "deepmvs:m1"]
    assert all(s["mean"][m]["images"] == 1 for m in s["methods"])


def test_models_with_the_same_file_name_get_distinct_columns():
    from deepmvs_cli.evaluation.runs import method_runs

    runs = method_runs(("classical", "deepmvs"), ("runs/a/best.pt", "runs/b/best.pt", "runs/a/final.pt"))
    labels = [r[0] for r in runs]
    assert labels == ["classical", "deepmvs:a/best", "deepmvs:b/best", "deepmvs:final"]
    assert len({r[0] for r in runs}) == len(runs)


def test_a_posed_workspace_gets_the_sample_files_bytes(tmp_path):
    """A DeMoN sample written as a workspace keeps its JPEG files as they are (re-encoding them
    would change the pixels every method is scored on)."""
    from deepmvs_cli.core.workspace import Workspace
    from deepmvs_cli.evaluation.samples import load_demon_sample, write_posed_workspace

    folder = tmp_path / "mvs_00001"
    _write_demon(folder, seed=2, z=3.0)
    for png in sorted(folder.glob("*.png")):  # as the DeMoN files are: JPEG
        cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 80])
        png.unlink()
    sample = load_demon_sample(folder)
    assert [p.suffix for p in sample.sources] == [".jpg", ".jpg"]
    ws = Workspace(tmp_path / "ws")
    write_posed_workspace(ws, sample)
    for name, src in zip(sample.names, sample.sources, strict=True):
        assert ws.image_path(name).read_bytes() == src.read_bytes()
