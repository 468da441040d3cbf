"""Known-poses imports: MVSNet cams and NeRF transforms.json, with hand-made files of known answer."""

import json

import cv2
import numpy as np
import pytest

from deepmvs_cli.core.camera import Camera, K_to_colmap
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.core.workspace import Workspace, write_npz
from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
from deepmvs_cli.evaluation.synthetic import look_at
from deepmvs_cli.io.colmap_model import read_model, write_model
from deepmvs_cli.io.pose_import import (
    detect_pose_format,
    known_poses_to_model,
    parse_mvsnet_cam,
    pose_format_neighbors,
    read_mvsnet_cams,
    read_mvsnet_pairs,
    read_transforms_json,
    write_mvsnet_cam,
)
from helpers import pinhole


def _png(path, w=64, h=48):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.zeros((h, w, 3), np.uint8))


def _gl_c2w(cam: Camera) -> np.ndarray:
    """Camera-to-world with OpenGL axes (x right, y up, z back), as NeRF tools write it."""
    M = np.eye(4)
    M[:3, :3] = cam.R.T @ np.diag([1.0, -1.0, -1.0])
    M[:3, 3] = cam.center
    return M


def test_transforms_hand_computed_pose(tmp_path):
    """Identity OpenGL camera-to-world at (0, 0, 5): it looks down world -z with world +y up."""
    _png(tmp_path / "images" / "a.png")
    doc = {
        "fl_x": 50.0,
        "fl_y": 51.0,
        "cx": 32.0,
        "cy": 24.0,
        "w": 64,
        "h": 48,
        "frames": [
            {
                "file_path": "images/a",
                "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 5], [0, 0, 0, 1]],
            }
        ],
    }
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    names, cams = read_transforms_json(tmp_path / "transforms.json")
    assert names == ["images/a.png"]  # extension found on disk
    c = cams[0]
    np.testing.assert_allclose(c.R, np.diag([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(c.t, [0, 0, 5])
    np.testing.assert_allclose(c.K, [[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])  # continuous cx -> array-index
    uv, z = c.project(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]]))
    assert z[0] == pytest.approx(5.0)
    assert uv[1, 0] > uv[0, 0] and uv[1, 1] < uv[0, 1]  # world +x is image right, world +y is image up


def test_transforms_round_trip_and_camera_angle(tmp_path):
    rng = np.random.default_rng(0)
    cams = []
    frames = []
    for i in range(4):
        pose = look_at(rng.normal(0, 3, 3) + [0, -8, 2], rng.normal(0, 0.5, 3), roll=rng.uniform(-0.2, 0.2))
        cam = Camera(pinhole(64, 48, 55.0), pose, 64, 48)
        cams.append(cam)
        _png(tmp_path / "imgs" / f"f{i}.jpg")
        frames.append({"file_path": f"./imgs/f{i}.jpg", "transform_matrix": _gl_c2w(cam).tolist()})
    Kc = K_to_colmap(cams[0].K)
    doc = {
        "fl_x": Kc[0, 0],
        "fl_y": Kc[1, 1],
        "cx": Kc[0, 2],
        "cy": Kc[1, 2],
        "w": 64,
        "h": 48,
        "frames": frames,
    }
    (tmp_path / "transforms.json").write_text(json.dumps(doc))
    names, got = read_transforms_json(tmp_path, images_dir=tmp_path / "imgs")  # the folder works too
    assert names == [f"f{i}.jpg" for i in range(4)]  # relative to images_dir
    for a, b in zip(cams, got, strict=True):
        np.testing.assert_allclose(b.cam_from_world, a.cam_from_world, atol=1e-12)
        np.testing.assert_allclose(b.K, a.K, atol=1e-12)
    # Blender style: camera_angle_x only, principal point at the image centre, sizes from the images
    doc2 = {"camera_angle_x": 2 * np.arctan(32 / 55.0), "frames": [dict(f) for f in frames]}
    (tmp_path / "t2.json").write_text(json.dumps(doc2))
    _, got2 = read_transforms_json(tmp_path / "t2.json")
    np.testing.assert_allclose(got2[0].K, pinhole(64, 48, 55.0), atol=1e-9)
    # -> a COLMAP model that sfm's known-poses path reads
    out = known_poses_to_model(tmp_path / "transforms.json", tmp_path / "model", tmp_path / "imgs")
    model = read_model(out)
    assert [v.name for v in model.views] == names
    for a, v in zip(cams, model.views, strict=True):
        np.testing.assert_allclose(v.camera.cam_from_world, a.cam_from_world, atol=1e-9)
        np.testing.assert_allclose(v.camera.K, a.K, atol=1e-9)


def test_transforms_distortion_and_errors(tmp_path):
    import pycolmap

    _png(tmp_path / "a.png")
    base = {"fl_x": 50.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48}
    frame = {"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}
    (tmp_path / "d.json").write_text(json.dumps({**base, "k1": -0.1, "p2": 0.01, "frames": [frame]}))
    out = known_poses_to_model(tmp_path / "d.json", tmp_path / "m", tmp_path)
    cam = pycolmap.Reconstruction(str(out)).camera(1)
    assert cam.model_name == "OPENCV"
    np.testing.assert_allclose(list(cam.params), [50, 50, 32, 24, -0.1, 0, 0, 0.01])
    (tmp_path / "f.json").write_text(
        json.dumps({**base, "camera_model": "OPENCV_FISHEYE", "frames": [frame]})
    )
    with pytest.raises(InputError, match="fisheye"):
        read_transforms_json(tmp_path / "f.json")
    (tmp_path / "s.json").write_text(json.dumps({**base, "w": 128, "h": 96, "frames": [frame]}))
    with pytest.raises(InputError, match="64x48 but the intrinsics are for 128x96"):
        read_transforms_json(tmp_path / "s.json")
    bad = {"file_path": "a.png", "transform_matrix": (2 * np.eye(4)).tolist()}
    (tmp_path / "b.json").write_text(json.dumps({**base, "frames": [bad]}))
    with pytest.raises(InputError, match="not a rotation"):
        read_transforms_json(tmp_path / "b.json")


def test_mvsnet_hand_made_cam(tmp_path):
    text = """extrinsic
0 -1 0 0.5
1 0 0 -1
0 0 1 2
0 0 0 1

intrinsic
100 0 32
0 110 24
0 0 1

425 2.5 192 905
"""
    (tmp_path / "cams").mkdir()
    (tmp_path / "cams" / "00000003_cam.txt").write_text(text)
    (tmp_path / "pair.txt").write_text("1\n3\n2 5 10.5 7 3\n")
    _png(tmp_path / "images" / "00000003.png")
    pose, Kc, rng = parse_mvsnet_cam(text)
    assert rng == [425, 2.5, 192, 905]
    names, cams = read_mvsnet_cams(tmp_path)
    assert names == ["00000003.png"]
    np.testing.assert_allclose(cams[0].cam_from_world, [[0, -1, 0, 0.5], [1, 0, 0, -1], [0, 0, 1, 2]])
    np.testing.assert_allclose(cams[0].K, [[100, 0, 31.5], [0, 110, 23.5], [0, 0, 1]])  # COLMAP convention in
    assert (cams[0].width, cams[0].height) == (64, 48)
    assert read_mvsnet_pairs(tmp_path / "pair.txt") == {3: [(5, 10.5), (7, 3.0)]}
    assert detect_pose_format(tmp_path) == "mvsnet" and detect_pose_format(tmp_path / "cams") == "mvsnet"
    with pytest.raises(InputError, match="pair.txt"):
        (tmp_path / "bad.txt").write_text("2\n0\n3 1 2\n")
        read_mvsnet_pairs(tmp_path / "bad.txt")


def test_mvsnet_intrinsics_for_another_size_are_refused(tmp_path):
    cam = Camera(pinhole(256, 192, 200.0), np.c_[np.eye(3), np.zeros(3)], 256, 192)
    write_mvsnet_cam(tmp_path / "cams" / "00000000_cam.txt", cam, (1, 0.1, 10, 2))
    _png(tmp_path / "images" / "00000000.jpg", 64, 48)  # a quarter-size image: cx = 128 is outside
    with pytest.raises(InputError, match="another image size"):
        read_mvsnet_cams(tmp_path)


def test_detection(tmp_path):
    write_model(tmp_path / "colmap", ["a.png"], [Camera(pinhole(), np.c_[np.eye(3), np.zeros(3)], 160, 120)])
    assert detect_pose_format(tmp_path / "colmap") == "colmap"
    assert known_poses_to_model(tmp_path / "colmap", tmp_path / "out") == tmp_path / "colmap"  # as it is
    (tmp_path / "t.json").write_text("{}")
    assert detect_pose_format(tmp_path / "t.json") == "transforms"
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a COLMAP model folder"):
        detect_pose_format(tmp_path / "empty")
    with pytest.raises(InputError, match="no 'frames'"):
        known_poses_to_model(tmp_path / "t.json", tmp_path / "out")


def test_mvsnet_export_import_round_trip(tmp_path):
    """deepmvs export --format mvsnet, then read back: the same cam_from_world and K, by index and by name."""
    from deepmvs_cli.core.settings import SelectOptions
    from deepmvs_cli.io.export import run_export
    from deepmvs_cli.sfm.select import run_select

    rng = np.random.default_rng(1)
    names = ["a.png", "sub/b.png", "c.png"]
    cams = [
        Camera(pinhole(), look_at(rng.normal(0, 0.3, 3) + [0, 0, -4], [0, 0, 0]), 160, 120) for _ in names
    ]
    ws = Workspace(tmp_path / "ws")
    imgs = [(rng.random((120, 160, 3)) * 255).astype(np.uint8) for _ in names]
    write_posed_workspace(ws, PosedSample(names, imgs, cams, [None] * 3))
    for i, (n, c) in enumerate(zip(names, cams, strict=True)):
        write_npz(
            ws.depth_path(n),
            disparity=np.full((60, 80), 0.25, np.float32),
            confidence=np.ones((60, 80), np.float32),
            K=c.resized(80, 60).K,
            cam_from_world=c.cam_from_world,
            image_id=np.int64(i + 1),
            image_name=np.str_(n),
        )
    run_select(ws, SelectOptions())
    run_export(ws, ["mvsnet"])
    scan = ws.export_format_dir("mvsnet")
    got_names, got = read_mvsnet_cams(scan)
    assert got_names == ["00000000.jpg", "00000001.jpg", "00000002.jpg"]
    for a, b in zip(cams, got, strict=True):
        np.testing.assert_allclose(b.cam_from_world, a.cam_from_world, atol=1e-9)
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        assert (b.width, b.height) == (a.width, a.height)
    # against the original images: image_names.txt maps the indices back to the workspace names
    by_name, _ = read_mvsnet_cams(scan / "cams", images_dir=ws.images_dir)
    assert by_name == names
    model = read_model(known_poses_to_model(scan, tmp_path / "model", ws.images_dir))
    assert sorted(v.name for v in model.views) == sorted(names)
    for v in model.views:
        a = cams[names.index(v.name)]
        np.testing.assert_allclose(v.camera.cam_from_world, a.cam_from_world, atol=1e-9)
    nb = pose_format_neighbors(scan)
    assert set(nb) == {"00000000.jpg", "00000001.jpg", "00000002.jpg"} and all(
        len(x) == 2 for x in nb.values()
    )


def test_cli_import_poses(tmp_path):
    from click.testing import CliRunner

    from deepmvs_cli.cli.main import cli

    _png(tmp_path / "imgs" / "a.png")
    _png(tmp_path / "imgs" / "b.png")
    frames = [
        {"file_path": f"imgs/{n}", "transform_matrix": np.c_[np.eye(4)[:, :3], [x, 0, 5, 1]].tolist()}
        for n, x in (("a", 0.0), ("b", 1.0))
    ]
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": 1.0, "frames": frames}))
    res = CliRunner().invoke(
        cli,
        [
            "import-poses",
            str(tmp_path / "transforms.json"),
            str(tmp_path / "m"),
            "--images",
            str(tmp_path / "imgs"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == str(tmp_path / "m")
    model = read_model(tmp_path / "m")
    assert [v.name for v in model.views] == ["a.png", "b.png"]
    np.testing.assert_allclose(model.views[1].camera.center, [1, 0, 5], atol=1e-12)
    res = CliRunner().invoke(cli, ["import-poses", str(tmp_path / "imgs"), str(tmp_path / "m2")])
    assert res.exit_code == 2 and "not a COLMAP model folder" in res.stderr
