"""Nothing silently wrong (issue 26, the third reliability probe): each test is one finding's
reproduction (``../shared/reliability/round3.sh CASE``) turned into an assertion."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli import cli
from deepmvs_cli.core.errors import InputError, WorkspaceError
from deepmvs_cli.core.workspace import Workspace
from helpers import one_error_line


def _run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


# 1. exif: photos are read as COLMAP reads them (stored pixels), never squashed ------------------
def test_exif_rotated_photo_is_read_as_stored_and_never_squashed(tmp_path):
    from PIL import Image

    from deepmvs_cli.core.images import image_size, read_bgr, try_read_rgb, workspace_rgb

    rng = np.random.default_rng(0)
    stored = cv2.GaussianBlur((rng.random((80, 60, 3)) * 255).astype(np.uint8), (0, 0), 3)  # stored sideways
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 degrees to display
    path = tmp_path / "images" / "p.jpg"
    path.parent.mkdir()
    Image.fromarray(stored).save(path, exif=exif, quality=100)
    assert image_size(path) == (60, 80)  # what COLMAP sees (and the camera describes)
    rgb = try_read_rgb(path, (60, 80))
    assert rgb.shape == (80, 60, 3)
    assert np.corrcoef(rgb.astype(float).ravel(), stored.astype(float).ravel())[0, 1] > 0.95
    assert read_bgr(path).shape == (80, 60, 3)

    class Cam:  # a camera of the rotated size: the resize would squash the image
        width, height = 80, 60

    with pytest.raises(InputError, match="squash"):
        try_read_rgb(path, (80, 60))
    with pytest.raises(WorkspaceError, match="squash"):
        workspace_rgb(Workspace(tmp_path), "p.jpg", Cam)
    assert try_read_rgb(path, (30, 40)).shape == (40, 30, 3)  # a plain downscale still works


@pytest.fixture(scope="module")
def _done_ws(tmp_path_factory):
    """posed_ws's three views of a plane with views.json and every depth map (made once)."""

    from deepmvs_cli.core.camera import Camera
    from deepmvs_cli.core.settings import DepthOptions
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.select import run_select
    from helpers import pinhole, render_plane, rot_y, texture

    tex = texture(np.random.default_rng(0))
    cams = [
        Camera(pinhole(), np.c_[rot_y(a), [tx, 0, 0]], 160, 120)
        for a, tx in [(0, 0), (0.03, -0.3), (-0.03, 0.3)]
    ]
    ws = Workspace(tmp_path_factory.mktemp("done") / "ws")
    write_posed_workspace(
        ws,
        PosedSample(["a.png", "b.png", "c.png"], [render_plane(c, 3.0, tex) for c in cams], cams, [None] * 3),
    )
    run_select(ws)
    run_depth(ws, [], True, DepthOptions(max_disparity=1.0, num_disparities=16))
    return ws


@pytest.fixture()
def done_ws(_done_ws, tmp_path):
    import shutil

    shutil.copytree(_done_ws.root, tmp_path / "ws", symlinks=True)
    return Workspace(tmp_path / "ws")


# 2. symlock: no writer follows a symlink inside the workspace ------------------------------------
def test_a_symlinked_lock_file_is_refused_and_its_target_untouched(done_ws, tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("my precious file")
    lock = done_ws.root / ".deepmvs.lock"
    lock.unlink(missing_ok=True)
    lock.symlink_to(victim)
    one_error_line(_run("depth", "--all", "-w", done_ws.root), 2, "symbolic link")
    assert victim.read_text() == "my precious file"


@pytest.mark.parametrize("link", ["stereo", "export/pfm"])
def test_export_never_writes_through_a_symlinked_folder(done_ws, tmp_path, link):
    outside = tmp_path / "outside"
    outside.mkdir()
    (done_ws.root / link).parent.mkdir(parents=True, exist_ok=True)
    (done_ws.root / link).symlink_to(outside, target_is_directory=True)
    fmt = "colmap" if link == "stereo" else "pfm"
    one_error_line(_run("export", "-w", done_ws.root, "--format", fmt), 2, "symbolic link")
    assert list(outside.rglob("*")) == []


def test_stale_temp_clean_up_never_deletes_through_a_symlinked_folder(done_ws, tmp_path):
    import shutil
    import time

    from deepmvs_cli.core.workspace import clean_stale

    outside = tmp_path / "outside"
    shutil.move(done_ws.depth_dir, outside)
    done_ws.depth_dir.symlink_to(outside, target_is_directory=True)
    theirs = outside / ".tmp-theirs.npz"
    theirs.write_bytes(b"keep")
    old = time.time() - 3600
    os.utime(theirs, (old, old))
    clean_stale(done_ws.root)
    assert theirs.exists()
    one_error_line(_run("depth", "--ref", "a.png", "--overwrite", "-w", done_ws.root), 2, "symbolic link")


# 3. trunc: a corrupt or empty map is not finished: status, depth's skip and fuse agree ------------
@pytest.mark.parametrize("damage", ["half", "empty", "nan", "negative"])
def test_a_corrupt_map_is_recomputed_with_a_warning_not_skipped(done_ws, damage):
    from deepmvs_cli.core.workspace import write_npz
    from deepmvs_cli.mvs.status import workspace_status

    path = done_ws.depth_path("b.png")
    if damage in ("nan", "negative"):  # a readable map without one valid pixel
        with np.load(path) as z:
            arrays = dict(z)
        arrays["disparity"] = np.full_like(arrays["disparity"], np.nan if damage == "nan" else -0.5)
        write_npz(path, **arrays)
    else:
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2] if damage == "half" else b"")
    assert workspace_status(done_ws).missing == ["b.png"]
    res = _run("depth", "--all", "-w", done_ws.root)
    assert res.exit_code == 0, res.output
    assert "b.png.npz" in res.stderr and "recomputing it" in res.stderr
    assert workspace_status(done_ws).missing == []
    assert _run("fuse", "-w", done_ws.root, "--min-views", "1").exit_code == 0


# 4. stray: only the model's views are fused, meshed and exported, each map checked to be its own ----
def test_a_stray_map_is_not_fused_and_a_misnamed_map_is_refused(done_ws):
    import shutil

    shutil.copy(done_ws.depth_path("a.png"), done_ws.depth_dir / "ghost.png.npz")  # not in the model
    res = _run("fuse", "-w", done_ws.root, "--min-views", "1", "--json")
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["num_views"] == 3 and "ghost.png" in res.stderr
    assert "ghost.png" in _run("mesh", "-w", done_ws.root).stderr
    (done_ws.depth_dir / "ghost.png.npz").unlink()
    shutil.copy(done_ws.depth_path("a.png"), done_ws.depth_path("c.png"))  # c's file holds a's map
    one_error_line(_run("fuse", "-w", done_ws.root), 2, "holds the map of 'a.png', not of 'c.png'")
    one_error_line(_run("export", "-w", done_ws.root, "--format", "colmap"), 2, "not of 'c.png'")
    from deepmvs_cli.mvs.status import workspace_status

    assert workspace_status(done_ws).missing == ["c.png"]


def _plane_ws(root: Path, poses, names=None) -> Workspace:
    """A posed workspace of views of a textured plane at depth 3, one per (rotation angle, x shift)."""
    from deepmvs_cli.core.camera import Camera
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from helpers import pinhole, render_plane, rot_y, texture

    tex = texture(np.random.default_rng(0))
    cams = [Camera(pinhole(), np.c_[rot_y(a), [tx, 0, 0]], 160, 120) for a, tx in poses]
    names = names or [f"{chr(97 + i)}.png" for i in range(len(cams))]
    ws = Workspace(root)
    write_posed_workspace(
        ws, PosedSample(names, [render_plane(c, 3.0, tex) for c in cams], cams, [None] * len(cams))
    )
    return ws


# 5. dupimg: a duplicate photo (zero baseline) is never a neighbour, and select says so -------------
def test_a_duplicate_photo_is_not_a_neighbour(tmp_path, capsys):
    from deepmvs_cli.io.views import load_views
    from deepmvs_cli.sfm.select import run_select

    poses = [(0, 0), (0.03, -0.3), (-0.03, 0.3), (0, 0)]  # d.png: a.png again
    ws = _plane_ws(tmp_path / "ws", poses)
    run_select(ws)
    by_name = {e.name: [n.name for n in e.neighbors] for e in load_views(ws)}
    assert "d.png" not in by_name["a.png"] and "a.png" not in by_name["d.png"]
    assert by_name["a.png"] and by_name["b.png"]
    err = capsys.readouterr().err
    assert "a.png: d.png was taken from the same place" in err and "duplicate" in err


# 6. focal: known-pose intrinsics (and poses, names) are checked on import ------------------------
@pytest.mark.parametrize(
    "K, t, names, pattern",
    [
        ([[0.0, 0, 31.5], [0, 0.0, 31.5]], 0.0, ["a.png", "b.png"], "focal length (0, 0) is not positive"),
        (
            [[-50.0, 0, 31.5], [0, 50.0, 31.5]],
            0.0,
            ["a.png", "b.png"],
            "focal length (-50, 50) is not positive",
        ),
        ([[50.0, 0, 500], [0, 50.0, 31.5]], 0.0, ["a.png", "b.png"], "outside the 64x64 image"),
        (
            [[50.0, 0, 31.5], [0, 50.0, 31.5]],
            np.nan,
            ["a.png", "b.png"],
            "non-finite translation (b.png)",
        ),
        ([[50.0, 0, 31.5], [0, 50.0, 31.5]], 0.0, ["a.png", "a.png", "b.png"], "listed twice (a.png)"),
    ],
)
def test_bad_known_pose_intrinsics_are_one_line_on_import(tmp_path, K, t, names, pattern):
    from deepmvs_cli.core.camera import Camera
    from deepmvs_cli.io.colmap_model import write_model

    img = tmp_path / "img"
    img.mkdir()
    rng = np.random.default_rng(0)
    for n in ("a.png", "b.png"):
        cv2.imwrite(str(img / n), (rng.random((64, 64, 3)) * 255).astype(np.uint8))
    Km = np.array([*K, [0, 0, 1]], np.float64)
    cams = [Camera(Km, np.c_[np.eye(3), [i, t if i else 0.0, 0.0]], 64, 64) for i in range(len(names))]
    write_model(tmp_path / "poses", names, cams)  # binary: a text NaN would not even parse
    one_error_line(_run("sfm", img, "-w", tmp_path / "ws", "--known-poses", tmp_path / "poses"), 2, pattern)
    assert not (tmp_path / "ws").exists()


# 7. viewsjson: views.json is cross-checked with the model before any map is computed ---------------
def _edit_views(ws, edit):
    doc = json.loads(ws.views_path.read_text())
    edit(doc["views"])
    ws.views_path.write_text(json.dumps(doc))


def _swap_ids(v):
    v[0]["id"], v[1]["id"] = v[1]["id"], v[0]["id"]


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (
            lambda v: v[0]["neighbors"].insert(0, {"id": 99, "name": "ghost.png"}),
            "image id 99 is not in the model",
        ),
        (lambda v: v[0]["neighbors"].insert(0, {"id": v[0]["id"], "name": v[0]["name"]}), "lists itself"),
        (_swap_ids, "in the model, not 'a.png'"),
        (lambda v: v[0]["neighbors"].append(dict(v[0]["neighbors"][0])), "lists a neighbour twice"),
        (lambda v: v[0].update(max_disparity=1e30), "not a finite positive number"),
        (lambda v: v[0].update(max_disparity=1e-30), "not a finite positive number"),
    ],
)
def test_views_json_is_cross_checked_with_the_model(done_ws, edit, pattern):
    before = done_ws.depth_path("a.png").read_bytes()
    _edit_views(done_ws, edit)
    one_error_line(_run("depth", "--all", "--overwrite", "-w", done_ws.root), 2, pattern)
    assert done_ws.depth_path("a.png").read_bytes() == before


# 8. runlock: `run` holds the workspace lock across its steps --------------------------------------
def test_run_holds_the_lock_between_its_steps(tmp_path, monkeypatch):
    import fcntl

    from deepmvs_cli import pipeline
    from deepmvs_cli.core.settings import DepthOptions, FuseOptions, SelectOptions, SfmOptions
    from deepmvs_cli.evaluation.synthetic import make_scene, write_scene

    write_scene(make_scene(seed=1, num_views=3, width=160, height=120), tmp_path / "s")
    ws = Workspace(tmp_path / "ws")
    free_at: list[str] = []

    class Probe:  # at each step's start, before the step takes its own lock: could another writer?
        @staticmethod
        def info(msg):
            lock = ws.root / ".deepmvs.lock"
            if not lock.exists():
                free_at.append(msg)
                return
            fd = os.open(lock, os.O_RDWR)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                free_at.append(msg)
            except OSError:
                pass
            finally:
                os.close(fd)

    monkeypatch.setattr(pipeline, "console", Probe)
    sfm = SfmOptions(known_poses=tmp_path / "s" / "sparse")
    depth = DepthOptions(num_disparities=16, consistency=False)
    pipeline.run_pipeline(
        tmp_path / "s" / "images", ws, None, sfm, SelectOptions(), depth, FuseOptions(min_views=1)
    )
    assert free_at == [] and ws.fused_path.exists()


# 14. shardnote: a refusal while job-array parts run names them, not a dead pid's step --------------
def test_the_refusal_during_shards_names_the_shards(done_ws):
    import subprocess
    import sys
    import textwrap

    (done_ws.root / ".deepmvs.lock").write_text("deepmvs pid 1 running sfm")  # a dead holder's note
    code = textwrap.dedent(f"""
        import sys
        from deepmvs_cli.core.workspace import workspace_lock
        with workspace_lock({str(done_ws.root)!r}, "depth", shared=True):
            print("held", flush=True)
            sys.stdin.read()
    """)
    holder = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        one_error_line(_run("fuse", "-w", done_ws.root), 2, "in use (deepmvs job-array parts running depth)")
    finally:
        holder.communicate("")


# 10. toml_bool: a number for a boolean or a boolean for a number in deepmvs.toml is one line -------
@pytest.mark.parametrize(
    "text, pattern",
    [
        ("[depth]\ncrf = 0\n", "crf = 0 must be true or false"),
        ("[depth]\nno-crf = 1\n", "must be true or false"),
        ("[depth]\nmax-disparity = true\n", "max-disparity = True must be a number"),
        ("[depth]\nmax-disparity = [1]\n", "must be a number"),
    ],
)
def test_toml_types_are_checked(done_ws, text, pattern):
    (done_ws.root / "deepmvs.toml").write_text(text)
    one_error_line(_run("depth", "--ref", "a.png", "--overwrite", "-w", done_ws.root), 2, pattern)


# 14. emptyref: `status | depth --ref -` with nothing left is not a failure (set -e job scripts) ------
def test_depth_ref_stdin_with_nothing_left_exits_0(done_ws):
    status = CliRunner().invoke(cli, ["status", "-w", str(done_ws.root)])
    assert status.exit_code == 0 and status.stdout.strip() == ""
    res = CliRunner().invoke(cli, ["depth", "--ref", "-", "-w", str(done_ws.root)], input=status.stdout)
    assert res.exit_code == 0, res.output
    assert "nothing to do" in res.stderr


# 12. mesh1px: a too small --image-height is refused; open3d's failures are one line ----------------
def test_a_one_pixel_image_height_is_refused(done_ws):
    one_error_line(
        _run("depth", "--ref", "a.png", "--overwrite", "--image-height", "1", "-w", done_ws.root),
        2,
        "--image-height 1 is too small",
    )


def test_an_open3d_integration_failure_is_one_line(done_ws, monkeypatch):
    from deepmvs_cli.fusion import mesh

    def boom(*a, **k):
        raise RuntimeError("[Open3D Error] (void open3d::t::geometry::kernel::voxel_grid::DepthTouchCPU ...)")

    monkeypatch.setattr(mesh, "tsdf_mesh", boom)
    one_error_line(_run("mesh", "-w", done_ws.root), 1, "open3d could not integrate the 3 depth map(s)")


# 9. train_enospc: torch's zip writer failing on a full disk is the disk-full line, not a traceback --
def test_a_checkpoint_on_a_full_disk_is_an_enospc_error(tmp_path, monkeypatch):
    import errno
    import shutil
    from collections import namedtuple

    import torch

    from deepmvs_cli.learning import weights

    def full(obj, f, *a, **k):
        Path(f).write_bytes(b"\0" * 10)  # half written
        raise RuntimeError(
            "[enforce fail at inline_container.cc:626] . PytorchStreamWriter failed writing file data/3: "
            "file write failed"
        )

    monkeypatch.setattr(torch, "save", full)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(8 << 20, 8 << 20, 0))
    with pytest.raises(OSError) as exc:
        weights.save_torch({"a": torch.zeros(3)}, tmp_path / "ck" / "step_1.pt")
    assert exc.value.errno == errno.ENOSPC and exc.value.filename == str(tmp_path / "ck" / "step_1.pt")
    assert list((tmp_path / "ck").iterdir()) == []  # nothing half-written is left


# 11. ply: crafted or odd PLY files are one line (or a warning), never a traceback ----------------
def test_crafted_ply_files_are_one_line_in_preview_and_report(done_ws, tmp_path):
    import struct

    hdr = (
        "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    )
    bad = tmp_path / "badface.ply"
    bad.write_bytes(
        hdr.encode() + struct.pack("<9f", 0, 0, 0, 1, 0, 0, 0, 1, 0) + struct.pack("<B3i", 3, 0, 1, 10**9)
    )
    one_error_line(_run("preview", bad, "-o", tmp_path / "p.png"), 2, "face 0 names vertex 1000000000")
    ascii_hdr = "ply\nformat ascii 1.0\nelement vertex {}\n" + "".join(
        f"property double {k}\n" for k in "xyz"
    )
    ascii_hdr += "end_header\n"
    far = tmp_path / "far.ply"
    far.write_text(ascii_hdr.format(4) + "1e300 1e300 1e300\n-1e300 0 0\n0 0 0\n0 0 1\n")
    res = _run("preview", far, "-o", tmp_path / "p.png")
    assert res.exit_code == 0 and "ignoring 2 point(s)" in res.stderr, res.output
    allbad = tmp_path / "allbad.ply"
    allbad.write_text(ascii_hdr.format(2) + "1e300 0 0\ninf 0 0\n")
    one_error_line(_run("preview", allbad, "-o", tmp_path / "p.png"), 2, "no point has finite coordinates")
    done_ws.fused_path.write_text(ascii_hdr.format(4) + "nan nan nan\ninf 0 0\n0 0 0\n0 1 0\n")
    res = _run("report", "-w", done_ws.root)
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output


# 13. sigterm: pycolmap's glog handler does not replace deepmvs's (one line, exit 143) ---------------
def test_sigterm_after_pycolmap_is_imported_is_one_line(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    code = (
        "import sys, time\n"
        "from deepmvs_cli import cli as c\n"
        "from deepmvs_cli.cli.main import main\n"
        "@c.cli.command('sleepy')\n"
        "def sleepy():\n"
        "    import pycolmap  # noqa: F401 - installs glog's signal handlers\n"
        "    print('ready', flush=True); time.sleep(30)\n"
        "sys.argv = ['deepmvs', 'sleepy']\n"
        "main()\n"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert p.stdout.readline().strip() == "ready"
    time.sleep(0.2)
    os.kill(p.pid, signal.SIGTERM)
    _, err = p.communicate(timeout=20)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert p.returncode == 143 and len(lines) == 1 and "terminated" in lines[0], err


# 14. fuse warns about a registered view missing from views.json; png16 on a full disk says so -----
def test_fuse_warns_about_a_registered_view_missing_from_views_json(done_ws):
    _edit_views(done_ws, lambda v: v.pop())  # c.png is registered but no longer listed
    res = _run("fuse", "-w", done_ws.root, "--min-views", "1")
    assert res.exit_code == 0, res.output
    assert "1 registered view(s) are not in" in res.stderr and "c.png" in res.stderr


def test_png16_export_on_a_full_disk_says_the_disk_is_full(done_ws, monkeypatch):
    import shutil
    from collections import namedtuple

    from deepmvs_cli.io import export

    monkeypatch.setattr(export.cv2, "imwrite", lambda *a, **k: False)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(8 << 20, 8 << 20, 0))
    one_error_line(_run("export", "-w", done_ws.root, "--format", "png16"), 1, "the disk is full")
