"""SfM step: input validation, workspace transactions, real-data registration and known poses."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.errors import InputError, PipelineError
from deepmvs_cli.core.settings import SfmOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.io.colmap_model import read_model, write_model
from deepmvs_cli.sfm import pairing
from deepmvs_cli.sfm import reconstruction as sfm
from deepmvs_cli.sfm.reconstruction import run_sfm

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
ET = DATA / "bundler_examples" / "ET"
SACRE_COEUR = DATA / "hloc_sacre_coeur" / "mapping"
GLOG_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d", re.MULTILINE)


def _need(path: Path) -> Path:
    if not path.is_dir():
        pytest.skip("../shared/data not found")
    return path


def _noise_image(path: Path, size: int = 64, seed: int = 0) -> None:
    import cv2

    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), (rng.random((size, size, 3)) * 255).astype(np.uint8))


def _sentinel_workspace(root: Path) -> tuple[Workspace, dict[str, bytes]]:
    """A workspace holding a finished model; returns it and a snapshot of every file in it."""
    ws = Workspace(root)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    cams = [Camera(K, np.c_[np.eye(3), [i, 0.0, 0.0]], 64, 64) for i in range(2)]
    write_model(ws.sparse_dir, ["old0.png", "old1.png"], cams)
    (ws.root / "sentinel.txt").write_text("keep me")
    return ws, _snapshot(ws.root)


def _snapshot(root: Path) -> dict[str, bytes]:
    """Every file's bytes, except the writer lock (it holds the last holder's pid, not data)."""
    from deepmvs_cli.core.workspace import LOCK_NAME

    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != LOCK_NAME
    }


def _poses(model_dir: Path) -> dict[str, np.ndarray]:
    return {v.name: v.camera.cam_from_world for v in read_model(model_dir, require_pinhole=False).views}


# ------------------------------------------------------------------------------------------------
# options and input validation (no real data)
# ------------------------------------------------------------------------------------------------
def test_camera_model_validation():
    assert sfm.validate_options(SfmOptions(camera_model="pinhole")).camera_model == "PINHOLE"
    assert "OPENCV" in sfm.camera_model_names() and "INVALID" not in sfm.camera_model_names()
    with pytest.raises(InputError, match="unknown camera model 'FOO'.*SIMPLE_RADIAL"):
        sfm.validate_options(SfmOptions(camera_model="FOO"))
    with pytest.raises(InputError, match="unknown matcher"):
        sfm.validate_options(SfmOptions(matcher="vocab"))
    with pytest.raises(InputError, match="max image size"):
        sfm.validate_options(SfmOptions(max_image_size=0))
    with pytest.raises(InputError, match="--max-num-features must be a positive count"):
        sfm.validate_options(SfmOptions(max_num_features=0))
    with pytest.raises(InputError, match="--first-octave must be auto, -1, 0 or 1"):
        sfm.validate_options(SfmOptions(first_octave="-2"))


def test_first_octave_auto_follows_the_photos_size():
    """auto: 0 from 2 MP at extraction size (a 1920 x 1080 phone photo, either way round; a 12 MP
    photo scaled to 2000 px), -1 below (640 x 480, 1 MP Internet photos); the median decides."""
    from deepmvs_cli.sfm.reconstruction import resolve_first_octave

    assert resolve_first_octave("auto", [(1920, 1080)] * 3, 2000)[0] == 0
    assert resolve_first_octave("auto", [(1080, 1920)] * 3, 2000)[0] == 0
    assert resolve_first_octave("auto", [(4032, 3024)], 2000)[0] == 0
    assert resolve_first_octave("auto", [(4032, 3024)], 1600)[0] == -1  # 1600 x 1200: 1.9 MP
    assert resolve_first_octave("auto", [(640, 480)] * 9, 2000)[0] == -1
    assert resolve_first_octave("auto", [(1070, 700)] * 10, 2000)[0] == -1
    assert resolve_first_octave("auto", [(640, 480)] * 2 + [(1920, 1080)] * 3, 2000)[0] == 0
    assert resolve_first_octave("auto", [(640, 480)] * 3 + [(1920, 1080)] * 2, 2000)[0] == -1
    octave, why = resolve_first_octave("-1", [(1920, 1080)], 2000)
    assert (octave, why) == (-1, "--first-octave")


def test_sift_options_reach_colmap(tmp_path, monkeypatch):
    """--max-image-size, --max-num-features and --first-octave are what COLMAP's feature extraction
    is given."""
    import pycolmap

    seen = {}

    def spy(*args, extraction_options, **kw):
        seen["size"] = extraction_options.max_image_size
        seen["features"] = extraction_options.sift.max_num_features
        seen["octave"] = extraction_options.sift.first_octave
        raise RuntimeError("stop here")

    monkeypatch.setattr(pycolmap, "extract_features", spy)
    _noise_image(tmp_path / "img" / "a.png")
    _noise_image(tmp_path / "img" / "b.png", seed=1)
    with pytest.raises(PipelineError):
        run_sfm(
            tmp_path / "img",
            Workspace(tmp_path / "ws"),
            SfmOptions(max_image_size=1234, max_num_features=777, first_octave="0"),
        )
    assert seen == {"size": 1234, "features": 777, "octave": 0}
    with pytest.raises(PipelineError):
        run_sfm(tmp_path / "img", Workspace(tmp_path / "ws2"))
    assert seen["octave"] == -1  # auto: these photos are small, so COLMAP's default
    _noise_image(tmp_path / "big" / "a.png", size=1500)  # 2.25 MP each
    _noise_image(tmp_path / "big" / "b.png", size=1500, seed=1)
    with pytest.raises(PipelineError):
        run_sfm(tmp_path / "big", Workspace(tmp_path / "ws3"))
    assert seen["octave"] == 0  # auto: at least 2 MP at extraction size
    with pytest.raises(PipelineError):
        run_sfm(tmp_path / "big", Workspace(tmp_path / "ws4"), SfmOptions(max_image_size=1400))
    assert seen["octave"] == -1  # scaled to 1400 x 1400 for extraction: 1.96 MP


def test_bad_camera_model_leaves_workspace_untouched(tmp_path):
    _noise_image(tmp_path / "img" / "a.png")
    _noise_image(tmp_path / "img" / "b.png", seed=1)
    ws, before = _sentinel_workspace(tmp_path / "ws")
    with pytest.raises(InputError, match="camera model"):
        run_sfm(tmp_path / "img", ws, SfmOptions(camera_model="NOPE", overwrite=True))
    assert _snapshot(ws.root) == before


def test_missing_folder(tmp_path):
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(InputError, match="does not exist") as e:
        run_sfm(tmp_path / "nope", ws)
    assert str(tmp_path / "nope") in str(e.value) and "\n" not in str(e.value)
    assert not ws.root.exists()


def test_empty_folder_and_no_images(tmp_path):
    (tmp_path / "img").mkdir()
    ws, before = _sentinel_workspace(tmp_path / "ws")
    with pytest.raises(InputError, match="no images in"):
        run_sfm(tmp_path / "img", ws, SfmOptions(overwrite=True))
    (tmp_path / "img" / "notes.txt").write_text("not a photo")
    with pytest.raises(InputError, match="no images in"):
        run_sfm(tmp_path / "img", ws, SfmOptions(overwrite=True))
    assert _snapshot(ws.root) == before


def test_phone_formats_colmap_cannot_read_are_named_with_the_fix(tmp_path, capsys):
    """An iPhone's HEIC photos (or camera raw) are neither silently skipped nor a bare 'no images'."""
    from deepmvs_cli.sfm.reconstruction import list_images

    img = tmp_path / "img"
    img.mkdir()
    for i in range(3):
        (img / f"IMG_{i:04d}.HEIC").write_bytes(b"not decoded")
    ws, before = _sentinel_workspace(tmp_path / "ws")
    with pytest.raises(InputError, match=r"3 HEIC photos .*convert them to JPEG") as e:
        run_sfm(img, ws, SfmOptions(overwrite=True))
    assert "\n" not in str(e.value) and "IMG_0000.HEIC" in str(e.value)
    assert _snapshot(ws.root) == before
    cv2.imwrite(str(img / "a.jpg"), np.zeros((8, 8, 3), np.uint8))
    (img / "b.dng").write_bytes(b"raw")
    assert list_images(img) == ["a.jpg"]
    err = capsys.readouterr().err
    assert "skipping 4 DNG/HEIC photos" in err and "convert them to JPEG" in err


def test_listing_is_recursive_and_case_insensitive(tmp_path):
    for name in ("b.JPG", "sub/a.png", "c.TiFf", "d.bmp", "e.jpeg", "skip.gif", "notes.txt"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x")
    assert sfm.list_images(tmp_path) == ["b.JPG", "c.TiFf", "d.bmp", "e.jpeg", "sub/a.png"]


def test_only_corrupt_images(tmp_path):
    img = tmp_path / "img"
    img.mkdir()
    (img / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (img / "empty.png").write_bytes(b"")
    ws, before = _sentinel_workspace(tmp_path / "ws")
    with pytest.raises(InputError, match="none of the images") as e:
        run_sfm(img, ws, SfmOptions(overwrite=True))
    assert "broken.jpg" in str(e.value) and "empty.png" in str(e.value) and "\n" not in str(e.value)
    assert _snapshot(ws.root) == before
    assert not ws.scratch_dir.exists() and not ws.database_path.exists()


def test_one_good_plus_corrupt(tmp_path):
    img = tmp_path / "img"
    _noise_image(img / "good.png")
    (img / "bad.jpg").write_bytes(b"garbage")
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(InputError, match=r"only 1 of 2 images.*bad\.jpg"):
        run_sfm(img, ws)
    assert not ws.root.exists()


def _two_photos_and_cameras(tmp_path: Path, num_cameras: int):
    """img/a.png and img/b.png (64 x 64 noise) and ``num_cameras`` posed cameras 1 unit apart."""
    img = tmp_path / "img"
    _noise_image(img / "a.png")
    _noise_image(img / "b.png", seed=1)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    return img, K, [Camera(K, np.c_[np.eye(3), [i, 0.0, 0.0]], 64, 64) for i in range(num_cameras)]


def test_known_poses_with_a_zero_quaternion_are_refused(tmp_path):
    from deepmvs_cli.sfm.known_poses import raw_quaternions

    img, K, cams = _two_photos_and_cameras(tmp_path, 2)
    write_model(tmp_path / "bin", ["a.png", "b.png"], cams)
    write_model(tmp_path / "txt", ["a.png", "b.png"], cams, text=True)
    for d in ("bin", "txt"):  # both layouts parse to the stored quaternions
        q = raw_quaternions(tmp_path / d)
        assert sorted(q) == ["a.png", "b.png"] and np.allclose(q["b.png"], [1, 0, 0, 0])
    txt = tmp_path / "txt" / "images.txt"
    lines = txt.read_text().splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.endswith(" b.png"))
    f = lines[i].split()
    lines[i] = " ".join([f[0], "0", "0", "0", "0", *f[5:]])
    txt.write_text("\n".join(lines) + "\n")
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(InputError, match=r"zero or non-finite rotation quaternion \(b\.png\)"):
        run_sfm(img, ws, SfmOptions(known_poses=tmp_path / "txt"))
    assert not ws.root.exists()


def test_known_poses_naming_missing_image(tmp_path):
    img, K, cams = _two_photos_and_cameras(tmp_path, 3)
    write_model(tmp_path / "poses", ["a.png", "b.png", "gone/missing.png"], cams, text=True)
    ws, before = _sentinel_workspace(tmp_path / "ws")
    with pytest.raises(InputError, match=r"1 image of the known-poses model .* not found .*gone/missing"):
        run_sfm(img, ws, SfmOptions(known_poses=tmp_path / "poses", overwrite=True))
    assert _snapshot(ws.root) == before
    with pytest.raises(InputError, match="not a COLMAP model folder"):
        run_sfm(img, ws, SfmOptions(known_poses=tmp_path / "img", overwrite=True))
    big = [Camera(K, c.cam_from_world, 80, 80) for c in cams[:2]]
    write_model(tmp_path / "poses80", ["a.png", "b.png"], big)
    with pytest.raises(InputError, match=r"is 80x80 but a\.png is 64x64"):
        run_sfm(img, ws, SfmOptions(known_poses=tmp_path / "poses80", overwrite=True))
    assert _snapshot(ws.root) == before


def test_existing_model_is_skipped_without_overwrite(tmp_path):
    img = tmp_path / "img"
    _noise_image(img / "a.png")
    (img / "b.jpg").write_bytes(b"corrupt, but never decoded: the step is skipped")
    ws, before = _sentinel_workspace(tmp_path / "ws")
    res = run_sfm(img, ws)
    assert (res.num_input_images, res.num_registered, res.num_points3D) == (2, 2, 0)
    assert _snapshot(ws.root) == before


def test_failed_mapping_keeps_old_results(tmp_path):
    """Unrelated noise images cannot be registered: PipelineError, and the old model survives."""
    img = tmp_path / "img"
    _noise_image(img / "a.png", size=160, seed=1)
    _noise_image(img / "b.png", size=160, seed=2)
    ws, before = _sentinel_workspace(tmp_path / "ws")
    with pytest.raises(PipelineError, match="registered 0 of 2 images.*overlap.*sequential"):
        run_sfm(img, ws, SfmOptions(overwrite=True, max_image_size=160))
    after = _snapshot(ws.root)
    assert set(after) - set(before) == {"logs/sfm.colmap.log"}  # only the COLMAP log, for diagnosis
    assert all(after[k] == v for k, v in before.items())
    assert not ws.scratch_dir.exists() and not ws.database_path.exists() and not ws.images_dir.exists()


def test_install_rolls_back(tmp_path, monkeypatch):
    staged = [tmp_path / "new" / n for n in ("a", "b", "c")]
    targets = [tmp_path / "ws" / n for n in ("a", "b", "c")]
    for p in staged:
        p.parent.mkdir(exist_ok=True)
        p.write_text("new " + p.name)
    targets[0].parent.mkdir()
    targets[0].write_text("old a")
    targets[2].write_text("old c")
    (tmp_path / "bk").mkdir()
    real_replace = os.replace

    def flaky(src, dst):  # installing the third staged path fails
        if Path(src) == staged[2]:
            raise OSError("disk full")
        real_replace(src, dst)

    monkeypatch.setattr(sfm.os, "replace", flaky)
    with pytest.raises(OSError, match="disk full"):
        sfm._install(list(zip(staged, targets, strict=True)), tmp_path / "bk")
    monkeypatch.setattr(sfm.os, "replace", real_replace)
    assert targets[0].read_text() == "old a" and not targets[1].exists() and targets[2].read_text() == "old c"
    assert all(p.exists() for p in staged)


# ------------------------------------------------------------------------------------------------
# real data
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def et_ws(tmp_path_factory):
    _need(ET)
    ws = Workspace(tmp_path_factory.mktemp("et") / "ws")
    t = time.perf_counter()
    res = run_sfm(ET, ws, SfmOptions(max_image_size=640))
    return ws, res, time.perf_counter() - t


@pytest.mark.realdata
def test_sfm_et(et_ws):
    ws, res, seconds = et_ws
    print(f"ET: {res.num_registered}/9 registered, {res.num_points3D} points, {seconds:.1f} s")
    assert res.num_input_images == 9 and res.skipped_images == []
    assert res.num_registered >= 8 and res.num_points3D > 300  # measured 9/9 (several runs)
    assert res.mean_reproj_error < 1.5
    model = read_model(ws.sparse_dir)  # undistorted PINHOLE
    assert len(model.views) == res.num_registered
    for v in model.views:
        assert ws.image_path(v.name).is_file()
    import pycolmap

    colours = np.array([p.color for p in pycolmap.Reconstruction(str(ws.sparse_dir)).points3D.values()])
    assert (colours.max(1) > 0).mean() > 0.99 and colours.std() > 10  # coloured from the photos
    assert ws.database_path.is_file() and ws.log_path("sfm").is_file()
    assert GLOG_LINE.search(ws.colmap_log_path("sfm").read_text())
    assert not [p for p in ws.scratch_dir.iterdir() if p.name.startswith("sfm-")]  # work folder removed


@pytest.mark.realdata
def test_colmap_prints_nothing_and_corrupt_images_are_skipped(tmp_path):
    """COLMAP's glog lines go to the log file only; the terminal gets our progress, warnings and summary.

    Runs in a subprocess so that fd 2 and ``sys.stderr`` are the real thing (as under the CLI). The
    images sit in subfolders, next to a corrupt file that must be skipped with a warning.
    """
    _need(ET)
    img = tmp_path / "img"
    names = [f"{'ab'[i % 2]}/{n}" for i, n in enumerate(sfm.list_images(ET)[:4])]
    for n in names:
        (img / n).parent.mkdir(parents=True, exist_ok=True)
        (img / n).symlink_to(ET / Path(n).name)
    (img / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    ws = Workspace(tmp_path / "ws")
    code = (
        "import sys; from pathlib import Path; "
        "from deepmvs_cli.sfm.reconstruction import run_sfm, SfmOptions; "
        "from deepmvs_cli.core.workspace import Workspace; "
        "run_sfm(Path(sys.argv[1]), Workspace(sys.argv[2]), SfmOptions(max_image_size=320))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(img), str(ws.root)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "TTY_COMPATIBLE": "1"},  # rich draws progress only on a terminal: pretend
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == ""
    assert not GLOG_LINE.search(proc.stderr), proc.stderr[:1000]
    assert "extracting features" in proc.stderr and "sfm: registered" in proc.stderr
    assert "broken.jpg" in proc.stderr and "warning" in proc.stderr
    assert GLOG_LINE.search(ws.colmap_log_path("sfm").read_text())
    log = json.loads(ws.log_path("sfm").read_text())
    assert log["result"]["skipped_images"] == ["broken.jpg"]
    registered = [v.name for v in read_model(ws.sparse_dir).views]
    assert len(registered) >= 3 and all(ws.image_path(n).is_file() for n in registered)
    assert set(registered) <= set(names)


@pytest.mark.realdata
def test_sfm_sacre_coeur(tmp_path):
    _need(SACRE_COEUR)
    ws = Workspace(tmp_path / "ws")
    t = time.perf_counter()
    res = run_sfm(SACRE_COEUR, ws, SfmOptions(max_image_size=800))
    print(f"sacre coeur: {res.num_registered}/10, {res.num_points3D} points, {time.perf_counter() - t:.1f} s")
    assert res.num_input_images == 10
    assert res.num_registered >= 8  # measured 10/10 (several runs)
    assert res.num_points3D > 500


@pytest.mark.realdata
def test_known_poses_are_kept(et_ws, tmp_path):
    """Feed the raw ET model back as trusted poses: points are re-triangulated, poses stay exactly."""
    ws0, res0, _ = et_ws
    raw = ws0.scratch_dir / sfm.RAW_MODEL_DIRNAME
    truth = _poses(raw)
    ws = Workspace(tmp_path / "ws")
    res = run_sfm(ET, ws, SfmOptions(known_poses=raw, matcher="sequential", max_image_size=640))
    assert res.num_registered == len(truth) and res.num_points3D > 300
    for model_dir in (ws.scratch_dir / sfm.RAW_MODEL_DIRNAME, ws.sparse_dir):
        got = _poses(model_dir)
        assert set(got) == set(truth)
        for name, pose in truth.items():
            np.testing.assert_allclose(got[name], pose, atol=1e-9, err_msg=name)
    assert read_model(ws.sparse_dir).views  # undistorted to PINHOLE


@pytest.mark.realdata
def test_known_poses_pinhole_text_model_with_own_ids(et_ws, tmp_path):
    """A posed PINHOLE text model (no points, ids 101..) over the undistorted ET images."""
    ws0, _, _ = et_ws
    model = read_model(ws0.sparse_dir)
    names = [v.name for v in model.views]
    ids = [101 + 3 * i for i in range(len(names))]
    write_model(tmp_path / "poses", names, [v.camera for v in model.views], image_ids=ids, text=True)
    ws = Workspace(tmp_path / "ws")
    res = run_sfm(ws0.images_dir, ws, SfmOptions(known_poses=tmp_path / "poses", max_image_size=640))
    assert res.num_registered == len(names) and res.num_points3D > 300
    got = read_model(ws.sparse_dir)
    assert sorted(v.image_id for v in got.views) == ids
    for v in model.views:
        g = got.by_name(v.name).camera
        np.testing.assert_allclose(g.cam_from_world, v.camera.cam_from_world, atol=1e-9)
        np.testing.assert_allclose(g.K, v.camera.K, atol=1e-6)  # PINHOLE in, same intrinsics out


def test_overwrite_removes_outputs_of_the_replaced_model(synth_scene, tmp_path):
    ws = Workspace(tmp_path / "ws")
    opts = SfmOptions(camera_model="PINHOLE", single_camera=True, max_image_size=640)
    run_sfm(synth_scene / "images", ws, opts)
    ws.views_path.write_text("{}")
    ws.depth_dir.mkdir()
    (ws.depth_dir / "view_000.png.npz").write_bytes(b"old")
    res = run_sfm(synth_scene / "images", ws, dataclasses.replace(opts, overwrite=True))
    assert res.num_registered == 6
    assert not ws.views_path.exists() and not ws.depth_dir.exists()
    assert ws.has_model()


@pytest.mark.realdata
@pytest.mark.parametrize("sample", ["demon_test_dev/rgbd_test_00038", "demon_test_dev/mvs_test_00043"])
def test_known_poses_pair_triangulates_points_and_gets_a_range(sample, tmp_path):
    """Two posed photos (a DeMoN dev pair): two-view tracks and small angles are kept, so select gives
    the reference a disparity range (COLMAP's defaults triangulated 0 points here)."""
    import cv2

    from deepmvs_cli.evaluation.samples import load_demon_sample
    from deepmvs_cli.sfm.select import run_select

    s = load_demon_sample(_need(DATA / sample))
    img = tmp_path / "img"
    img.mkdir()
    names = [f"{i}.png" for i in range(len(s.images))]
    for n, im in zip(names, s.images, strict=True):
        cv2.imwrite(str(img / n), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    write_model(tmp_path / "poses", names, s.cameras)
    ws = Workspace(tmp_path / "ws")
    res = run_sfm(img, ws, SfmOptions(known_poses=tmp_path / "poses"))
    assert res.num_registered == 2 and res.num_points3D >= 20, res
    doc = run_select(ws)
    assert all(v["max_disparity"] and v["max_disparity"] > 0 for v in doc["views"])


def test_spatial_pairs_are_the_nearest_cameras(tmp_path):
    """Each image is paired with its k nearest camera centres, each pair written once."""
    import pycolmap

    from deepmvs_cli.evaluation.synthetic import make_scene, write_scene

    scene = make_scene(seed=1, num_views=6, width=64, height=48)
    write_scene(scene, tmp_path / "scene")
    model = pycolmap.Reconstruction(str(tmp_path / "scene" / "sparse"))
    names = sorted(model.images[i].name for i in model.reg_image_ids())
    n = pairing.write_spatial_pairs(model, names, 2, tmp_path / "pairs.txt")
    lines = (tmp_path / "pairs.txt").read_text().splitlines()
    assert n == len(lines) == len(set(lines)) and 6 <= n <= 12
    by = {model.images[i].name: model.images[i].projection_center() for i in model.reg_image_ids()}
    pairs = {tuple(sorted(ln.split())) for ln in lines}
    for a in names:
        d = sorted((float(np.linalg.norm(by[a] - by[b])), b) for b in names if b != a)
        for _, b in d[:2]:
            assert tuple(sorted((a, b))) in pairs


def test_spatial_matcher_with_known_poses_triangulates(tmp_path):
    from deepmvs_cli.evaluation.synthetic import make_scene, write_scene

    write_scene(make_scene(seed=2, num_views=5, width=320, height=240), tmp_path / "scene")
    ws = Workspace(tmp_path / "ws")
    opts = SfmOptions(known_poses=tmp_path / "scene" / "sparse", matcher="spatial", overlap=2)
    res = run_sfm(tmp_path / "scene" / "images", ws, opts)
    assert res.num_registered == 5 and res.num_points3D > 50


def test_spatial_matcher_without_positions_is_one_clear_error(tmp_path):
    for i in range(3):
        _noise_image(tmp_path / "photos" / f"{i}.png", size=128, seed=i)
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(InputError, match="--matcher spatial needs camera positions"):
        run_sfm(tmp_path / "photos", ws, SfmOptions(matcher="spatial"))
    assert not (tmp_path / "ws" / "sparse").exists()


def test_auto_pairing_by_count_names_and_poses():
    few = [f"IMG_{i:04d}.JPG" for i in range(pairing.AUTO_EXHAUSTIVE_MAX)]
    assert pairing.auto_pairing(few, False)[0] == "exhaustive"  # every pair while that is cheap
    many = [f"IMG_{i:04d}.JPG" for i in range(40)]
    assert pairing.auto_pairing(many, False)[0] == "sequential"  # a phone's numbered photos
    assert pairing.auto_pairing([f"clip/frame_{i:06d}.png" for i in range(40)], False)[0] == "sequential"
    assert pairing.auto_pairing(many, True)[0] == "spatial"  # known poses: nearest cameras
    internet = [f"{1000 + 37 * i}_{9000 - 11 * i}.jpg" for i in range(40)]  # ids, no one sequence
    assert pairing.auto_pairing(internet, False)[0] == "exhaustive"
    mixed = many[:20] + [f"DSC{i:05d}.JPG" for i in range(20)]  # two cameras' numbering
    assert pairing.auto_pairing(mixed, False)[0] == "exhaustive"
    named = many[:39] + ["cover.jpg"]
    assert pairing.auto_pairing(named, False)[0] == "exhaustive"


def test_auto_pairing_orders_unnumbered_photos_by_capture_time():
    names = [f"{('north', 'porch', 'gate', 'tree')[i % 4]}_{i}b.jpg" for i in range(40)]  # not numbered
    times = {n: f"2026:12:22 10:{i // 60:02d}:{i % 60:02d}" for i, n in enumerate(names)}
    assert pairing.auto_pairing(names, False)[0] == "exhaustive"
    assert pairing.auto_pairing(names, False, times) == (
        "sequential-time",
        "40 images ordered by their EXIF capture time",
    )
    assert pairing.auto_pairing(names, False, {**times, names[3]: None})[0] == "exhaustive"  # one without
    same = {n: "2026:12:22 10:00:00" for n in names}  # a camera whose clock was never set
    assert pairing.auto_pairing(names, False, same)[0] == "exhaustive"


def test_sequential_pairs_are_colmaps_next_and_quadratic_steps():
    order = [f"p{i}" for i in range(10)]
    got = pairing.sequential_pairs(order, 2)
    want = {(i, i + s) for i in range(10) for s in (1, 2, 4, 8) if i + s < 10}
    assert sorted(got) == sorted((f"p{i}", f"p{j}") for i, j in want)
    assert len(got) == len(set(got))


def test_capture_time_reads_exif_and_says_none_without(tmp_path):
    from PIL import Image

    from deepmvs_cli.core.images import capture_time

    img = Image.new("RGB", (32, 24), (90, 120, 200))
    exif = Image.Exif()
    exif[0x0132] = "2026:12:22 09:00:00"  # DateTime (IFD0)
    exif.get_ifd(0x8769)[0x9003] = "2026:12:22 10:11:12"  # DateTimeOriginal wins
    exif.get_ifd(0x8769)[0x9291] = "25"
    img.save(tmp_path / "a.jpg", exif=exif)
    assert capture_time(tmp_path / "a.jpg") == "2026:12:22 10:11:12.25"
    img.save(tmp_path / "b.jpg")
    assert capture_time(tmp_path / "b.jpg") is None
    (tmp_path / "c.jpg").write_bytes(b"not a jpeg")
    assert capture_time(tmp_path / "c.jpg") is None


@pytest.mark.realdata
def test_unnumbered_photos_with_capture_times_match_in_time_order(tmp_path, monkeypatch):
    """ET's 9 photos renamed out of order (their EXIF times kept), as if the set were large: auto
    matches each with its next photos in capture time, and every photo registers without a fallback."""
    import shutil

    _need(ET)
    monkeypatch.setattr(pairing, "AUTO_EXHAUSTIVE_MAX", 4)
    src = sorted(ET.glob("*.jpg"))
    photos = tmp_path / "photos"
    photos.mkdir()
    for i, p in enumerate(src):  # names that sort in another order than the photos were taken
        shutil.copy(p, photos / f"{'kqbxwmzrd'[i]}_view.jpg")
    res = run_sfm(photos, Workspace(tmp_path / "ws"), SfmOptions(max_image_size=640))
    assert res.pairing == "sequential-time"
    assert res.first_octave == -1  # 640 x 480 photos: auto keeps COLMAP's doubled first octave
    assert res.num_registered == 9 and "match_fallback" not in res.timings
    pairs = (tmp_path / "ws" / "logs" / "sfm.json").read_text()
    assert "sequential-time" in pairs


@pytest.mark.realdata
def test_auto_falls_back_to_every_pair_when_sequential_pairs_leave_photos_out(tmp_path, monkeypatch):
    """ET's 9 photos as if they were a long numbered set whose sequential pairs cover only the first
    four: mapping registers at most those, so auto matches the remaining pairs and maps again."""
    import pycolmap

    _need(ET)
    monkeypatch.setattr(pairing, "AUTO_EXHAUSTIVE_MAX", 4)
    names = sorted(p.name for p in ET.glob("*.jpg"))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for i, a in enumerate(names[:4]) for b in names[i + 1 : 4]))

    def few_pairs(db_path, matching_options, pairing_options, device):
        imported = pycolmap.ImportedPairingOptions()
        imported.match_list_path = str(pairs)
        pycolmap.match_image_pairs(
            db_path, matching_options=matching_options, pairing_options=imported, device=device
        )

    monkeypatch.setattr(pycolmap, "match_sequential", few_pairs)
    res = run_sfm(ET, Workspace(tmp_path / "ws"), SfmOptions(max_image_size=640))
    assert res.pairing == "sequential+exhaustive"
    assert res.num_registered >= 8  # as exhaustive matching alone (measured 9/9)
    assert {"match_fallback", "map_fallback"} <= set(res.timings)
    with pycolmap.Database.open(tmp_path / "ws" / "database.db") as db:
        assert db.num_verified_image_pairs() > 6  # more than the four photos' pairs


def test_mapping_runs_global_bundle_adjustment_less_often(tmp_path, monkeypatch):
    o = sfm.mapping_options(3)
    assert o.num_threads == 3
    assert o.ba_global_frames_ratio == o.ba_global_points_ratio == sfm.BA_GLOBAL_RATIO == 2.0  # COLMAP 1.1
    assert not o.extract_colors  # the undistortion colours the points from the photos it decodes
    seen = []

    def spy(num_threads=-1):
        seen.append(num_threads)
        raise RuntimeError("stop here")

    monkeypatch.setattr(sfm, "mapping_options", spy)
    _noise_image(tmp_path / "img" / "a.png")
    _noise_image(tmp_path / "img" / "b.png", seed=1)
    with pytest.raises(RuntimeError, match="stop here"):
        run_sfm(tmp_path / "img", Workspace(tmp_path / "ws"), SfmOptions(num_threads=2))
    assert seen == [2]
