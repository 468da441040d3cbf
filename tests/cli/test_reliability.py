"""Nothing lost, nothing half-written, nothing outside the workspace (issue: reliability findings).

Each test reproduces one finding on a tiny scene and asserts the fixed behaviour."""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.errors import WorkspaceError
from deepmvs_cli.core.workspace import Workspace, safe_name
from helpers import one_error_line


def _run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


_one_error_line = one_error_line


def _md5s(folder):
    return {p.name: hashlib.md5(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


# 1. the user's photos are never overwritten -------------------------------------------------------
def test_sfm_refuses_to_write_into_the_photo_folder(tmp_path):
    proj = tmp_path / "proj"
    (proj / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(proj / "images" / f"{i}.jpg"), (rng.random((60, 80, 3)) * 255).astype(np.uint8))
    before = _md5s(proj / "images")
    _one_error_line(_run("sfm", proj / "images", "-w", proj), 2, "would be overwritten")
    _one_error_line(_run("sfm", proj, "-w", proj), 2, "inside the photo folder")  # photos hold the workspace
    _one_error_line(_run("sfm", proj, "-w", proj / "ws"), 2, "inside the photo folder")
    assert _md5s(proj / "images") == before and not (proj / "sparse").exists()


# 4. paths from workspace files stay inside the workspace ------------------------------------------
@pytest.mark.parametrize("name", ["../../esc/x.png", "/etc/x.png", "a/../../x.png", "", "./a.png"])
def test_image_names_that_leave_the_workspace_are_refused(tmp_path, name):
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(WorkspaceError, match="not a plain relative path"):
        ws.depth_path(name)
    assert safe_name("sub/dir/a.png") == "sub/dir/a.png"


def test_crafted_model_cannot_write_outside(posed_ws, tmp_path):
    import pycolmap

    rec = pycolmap.Reconstruction(str(posed_ws.sparse_dir))
    first = sorted(rec.images)[0]
    rec.images[first].name = "../../esc/x.png"
    rec.write(str(posed_ws.sparse_dir))
    res = _run("select", "-w", posed_ws.root)
    assert res.exit_code in (0, 2)
    res = _run("depth", "--all", "--max-disparity", "0.5", "-w", posed_ws.root)
    assert res.exit_code == 2 and "not a plain relative path" in res.stderr
    assert not (tmp_path / "esc").exists() and not (posed_ws.root.parent.parent / "esc").exists()


def test_workspace_config_cannot_point_outside(posed_ws, tmp_path):
    victim = tmp_path / "victim.ply"
    victim.write_text("precious")
    (posed_ws.root / "deepmvs.toml").write_text(f'[fuse]\noutput = "{victim}"\n')
    _one_error_line(_run("fuse", "-w", posed_ws.root), 2, "points outside the workspace")
    assert victim.read_text() == "precious"
    (posed_ws.root / "deepmvs.toml").write_text('[fuse]\noutput = "../victim.ply"\n')
    _one_error_line(_run("fuse", "-w", posed_ws.root), 2, "points outside the workspace")
    assert victim.read_text() == "precious"


# 5. NaN / inf / negative ranges are rejected, never stored as finished maps ---------------------
@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0"])
def test_bad_max_disparity_option_is_rejected(posed_ws, value):
    assert _run("select", "-w", posed_ws.root).exit_code == 0
    res = _run("depth", "--ref", "a.png", "--max-disparity", value, "-w", posed_ws.root)
    assert res.exit_code == 2 and "max-disparity" in res.stderr
    assert not posed_ws.depth_path("a.png").exists()


@pytest.mark.parametrize("value", [float("nan"), -2.0, "big", True])
def test_bad_range_in_views_json_is_rejected(posed_ws, value):
    assert _run("select", "-w", posed_ws.root).exit_code == 0
    doc = json.loads(posed_ws.views_path.read_text())
    doc["views"][0]["max_disparity"] = value
    posed_ws.views_path.write_text(json.dumps(doc))
    name = doc["views"][0]["name"]
    res = _run("depth", "--ref", name, "-w", posed_ws.root)
    assert res.exit_code == 2 and "not a finite positive number" in res.stderr, res.stderr
    assert not posed_ws.depth_path(name).exists()


# 8 / 10. config files: unknown tables, floats for integers and non-UTF-8 text are one clear line --
@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        (b"[deph]\nneighbors = 8\n", "unknown table [deph]"),
        (b"[depth]\nneighbors = 2.7\n", "must be a whole number"),
        (b"[depth]\nneighbors = true\n", "must be a whole number"),
        (b"[depth]\n# caf\xe9\n", "not UTF-8"),
    ],
)
def test_bad_workspace_config_is_one_clear_line(posed_ws, text, pattern):
    (posed_ws.root / "deepmvs.toml").write_bytes(text)
    _one_error_line(_run("depth", "--all", "-w", posed_ws.root), 2, pattern)
    assert not posed_ws.depth_dir.exists() or not any(posed_ws.depth_dir.iterdir())


# 9 / 11. SIGTERM is handled like Ctrl-C; outputs honour the umask ---------------------------------
def test_sigterm_is_one_line_and_exit_143(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    code = (
        "import os, signal, threading, time\n"
        "from deepmvs_cli import cli as c\n"
        "from deepmvs_cli.cli.base import on_sigterm\n"
        "signal.signal(signal.SIGTERM, on_sigterm)\n"
        "import click\n"
        "@c.cli.command('sleepy')\n"
        "def sleepy():\n"
        "    print('ready', flush=True); time.sleep(30)\n"
        "c.cli(['sleepy'], prog_name='deepmvs')\n"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert p.stdout.readline().strip() == "ready"
    time.sleep(0.2)
    os.kill(p.pid, signal.SIGTERM)
    _, err = p.communicate(timeout=20)
    assert p.returncode == 143
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "terminated" in lines[0], err


def test_atomic_outputs_honour_the_umask(tmp_path):
    import os

    from deepmvs_cli.core.workspace import atomic_dir, atomic_path

    old = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "a.txt") as t:
            t.write_text("x")
        with atomic_dir(tmp_path / "d") as d:
            (d / "f").write_text("y")
    finally:
        os.umask(old)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755


# 2 / 3 / 8. a short write (full disk) never becomes a final file; ENOSPC is one clear line ----------
def test_truncated_ply_is_never_renamed_into_place(tmp_path):
    import open3d as o3d

    from deepmvs_cli.core.errors import PipelineError
    from deepmvs_cli.io.ply import expected_size, write_verified

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((500, 3))))
    out = tmp_path / "cloud.ply"
    write_verified(out, lambda t: o3d.io.write_point_cloud(t, pcd, write_ascii=False), "cloud")
    want, got = expected_size(out)
    assert want == got and len(o3d.io.read_point_cloud(str(out)).points) == 500
    mesh = o3d.geometry.TriangleMesh.create_sphere(0.5)
    write_verified(tmp_path / "m.ply", lambda t: o3d.io.write_triangle_mesh(t, mesh), "mesh")
    assert expected_size(tmp_path / "m.ply")[0] == (tmp_path / "m.ply").stat().st_size

    def short_write(t):  # what open3d does on a full disk: a whole header, part of the body, "success"
        o3d.io.write_point_cloud(t, pcd, write_ascii=False)
        data = Path(t).read_bytes()
        Path(t).write_bytes(data[: len(data) // 2])
        return True

    bad = tmp_path / "bad.ply"
    with pytest.raises(PipelineError, match="disk full"):
        write_verified(bad, short_write, "cloud")
    assert not bad.exists() and not list(tmp_path.glob(".tmp-*"))


def test_disk_full_is_one_line_exit_1(monkeypatch):
    import errno

    import click

    from deepmvs_cli import cli as c

    @click.command("fill-disk")
    def fill_disk():
        raise OSError(errno.ENOSPC, "No space left on device", "/ws/depth/a.png.npz")

    c.cli.add_command(fill_disk)
    try:
        res = CliRunner().invoke(c.cli, ["fill-disk"])
    finally:
        c.cli.commands.pop("fill-disk")
    one_error_line(res, 1, "cannot write /ws/depth/a.png.npz: the disk is full")


# 2. a truncated sparse model is never skipped as done ---------------------------------------------
def test_truncated_model_is_recomputed_not_skipped(synth_scene, tmp_path):
    from deepmvs_cli.core.settings import SfmOptions
    from deepmvs_cli.io.colmap_model import read_model
    from deepmvs_cli.sfm.reconstruction import run_sfm

    ws = Workspace(tmp_path / "ws")
    opts = SfmOptions(camera_model="PINHOLE", single_camera=True, max_image_size=640)
    run_sfm(synth_scene / "images", ws, opts)
    data = (ws.sparse_dir / "images.bin").read_bytes()
    (ws.sparse_dir / "images.bin").write_bytes(data[:20])  # what a full disk left behind
    (ws.sparse_dir / "points3D.bin").write_bytes(b"")
    res = run_sfm(synth_scene / "images", ws, opts)
    assert res.num_registered == 6 and len(read_model(ws.sparse_dir).views) == 6


# --- one writer per workspace ------------------------------------------------------------------
def test_a_second_writer_of_a_workspace_gets_one_clear_line(posed_ws):
    import subprocess
    import sys
    import textwrap

    from deepmvs_cli.core.errors import WorkspaceError
    from deepmvs_cli.core.settings import DepthOptions
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.select import run_select

    run_select(posed_ws)
    # another process holds the workspace (as a running `depth --all` would)
    code = textwrap.dedent(f"""
        import sys, time
        from deepmvs_cli.core.workspace import workspace_lock
        with workspace_lock({str(posed_ws.root)!r}, "depth"):
            print("held", flush=True)
            sys.stdin.read()
    """)
    holder = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(WorkspaceError, match=r"in use \(deepmvs pid \d+ running depth\)"):
            run_depth(posed_ws, ["a.png"], False, DepthOptions(max_disparity=1.0, num_disparities=8))
        with pytest.raises(WorkspaceError, match="in use"):
            run_select(posed_ws)
        assert not posed_ws.depth_path("a.png").exists()
    finally:
        holder.communicate("")
    # released when the holder exits; re-entrant within one process (run chains the steps)
    from deepmvs_cli.core.workspace import workspace_lock

    with workspace_lock(posed_ws.root, "run"):
        run_select(posed_ws)
        run_depth(posed_ws, ["a.png"], False, DepthOptions(max_disparity=1.0, num_disparities=8))
    assert posed_ws.depth_path("a.png").exists()


def test_leftovers_of_a_killed_writer_are_cleaned_by_the_next_one(posed_ws):
    from deepmvs_cli.sfm.select import run_select

    stale_file = posed_ws.depth_dir / ".tmp-a.png.npz.x1y2.npz"  # as atomic_path names them
    stale_file.parent.mkdir(parents=True, exist_ok=True)
    stale_file.write_bytes(b"\0" * 1000)
    stale_dir = posed_ws.scratch_dir / "sfm-abc123"
    (stale_dir / "raw").mkdir(parents=True)
    keep = posed_ws.depth_dir / "notes.txt"
    keep.write_text("mine")
    fresh = posed_ws.depth_dir / ".tmp-b.png.npz.q.npz"  # being written right now (e.g. by a reader)
    fresh.write_bytes(b"\0")
    old = time.time() - 3600
    for p in (stale_file, stale_dir):
        os.utime(p, (old, old))
    run_select(posed_ws)
    assert not stale_file.exists() and not stale_dir.exists() and keep.exists() and fresh.exists()


def test_a_failed_first_step_leaves_no_workspace_folder(tmp_path):
    from deepmvs_cli.core.errors import WorkspaceError
    from deepmvs_cli.sfm.select import run_select

    ws = Workspace(tmp_path / "new")
    with pytest.raises(WorkspaceError):
        run_select(ws)  # no model: fails inside the lock
    assert not ws.root.exists()


# --- crafted files are one clear line --------------------------------------------------------
@pytest.mark.parametrize(
    "doc, pattern",
    [
        ([1, 2], 'an object with a "views" list'),
        ({"views": [{"id": "x", "name": "a.png"}]}, 'integer "id"'),
        ({"views": [{"id": 1, "name": "a.png", "neighbors": [3]}]}, '"neighbors" must be a list'),
        ({"views": [{"id": 1, "name": "a.png", "neighbors": [], "max_disparity": "far"}]}, "max_disparity"),
    ],
)
def test_a_malformed_views_json_is_one_line(posed_ws, doc, pattern):
    from deepmvs_cli.sfm.select import run_select

    run_select(posed_ws)
    posed_ws.views_path.write_text(json.dumps(doc))
    res = CliRunner().invoke(cli, ["depth", "--all", "-w", str(posed_ws.root)])
    one_error_line(res, 2, pattern)
    assert "views.json" in res.stderr and "deepmvs select" in res.stderr


def test_an_object_array_gt_is_one_line(posed_ws, tmp_path):
    from deepmvs_cli.core.workspace import write_npz
    from deepmvs_cli.sfm.select import run_select

    run_select(posed_ws)
    write_npz(
        posed_ws.depth_path("a.png"),
        disparity=np.full((120, 160), 1 / 3, np.float32),
        K=np.eye(3),
        cam_from_world=np.c_[np.eye(3), np.zeros(3)],
    )
    gt = tmp_path / "gt"
    gt.mkdir()
    np.save(gt / "a.png.npy", np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    res = CliRunner().invoke(
        cli, ["eval", "-w", str(posed_ws.root), "--gt", str(gt), "-o", str(tmp_path / "o")]
    )
    one_error_line(res, 2, "a.png.npy: not a numeric depth array")
    np.save(gt / "a.png.npy", np.ones((120, 160, 3), np.float32))
    res = CliRunner().invoke(
        cli, ["eval", "-w", str(posed_ws.root), "--gt", str(gt), "-o", str(tmp_path / "o")]
    )
    one_error_line(res, 2, "must be an H x W numeric array")
    np.save(gt / "a.png.npy", np.ones((100, 100), np.float32))
    res = CliRunner().invoke(
        cli, ["eval", "-w", str(posed_ws.root), "--gt", str(gt), "-o", str(tmp_path / "o")]
    )
    one_error_line(res, 2, "another aspect ratio")


def test_report_refuses_a_folder_that_is_not_a_workspace(tmp_path):
    other = tmp_path / "photos"
    other.mkdir()
    (other / "holiday.jpg").write_bytes(b"x")
    res = CliRunner().invoke(cli, ["report", "-w", str(other)])
    one_error_line(res, 2, "is not a deepmvs workspace")
    assert sorted(p.name for p in other.iterdir()) == ["holiday.jpg"]


def test_select_writes_its_step_log(posed_ws):
    from deepmvs_cli.sfm.select import run_select

    run_select(posed_ws)
    log = json.loads(posed_ws.log_path("select").read_text())
    assert log["views"] == 3 and sorted(log["without_range"]) == ["a.png", "b.png", "c.png"]


def test_a_depth_map_whose_size_does_not_match_its_camera_is_one_line(posed_ws):
    from deepmvs_cli.core.settings import DepthOptions
    from deepmvs_cli.core.workspace import write_npz
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.select import run_select

    run_select(posed_ws)
    run_depth(posed_ws, [], True, DepthOptions(max_disparity=1.0, num_disparities=16))
    with np.load(posed_ws.depth_path("b.png")) as z:
        arrays = dict(z)
    arrays["disparity"] = np.full((10, 10), 0.3, np.float32)  # a 10 x 10 map with the 160 x 120 K
    arrays["confidence"] = np.ones((10, 10), np.float32)
    arrays["disparity_label"] = arrays["disparity"]
    write_npz(posed_ws.depth_path("b.png"), **arrays)
    res = CliRunner().invoke(cli, ["fuse", "-w", str(posed_ws.root)])
    one_error_line(res, 2, "does not describe a 10 x 10 map")
    assert not posed_ws.fused_path.exists()


def test_fuse_warns_about_views_without_a_map(posed_ws):
    from deepmvs_cli.core.settings import DepthOptions
    from deepmvs_cli.mvs.stages import run_depth
    from deepmvs_cli.sfm.select import run_select

    run_select(posed_ws)
    run_depth(posed_ws, ["a.png", "b.png"], False, DepthOptions(max_disparity=1.0, num_disparities=16))
    res = CliRunner().invoke(cli, ["fuse", "-w", str(posed_ws.root), "--min-views", "1"])
    assert res.exit_code == 0, res.output
    assert "fusing 2 of 3 views: no depth map for c.png" in res.stderr


class _RunsCode:  # a pickle that would run code if loaded with weights_only=False
    def __reduce__(self):
        return (print, ("this must never run",))


def test_a_pickled_code_checkpoint_is_refused_without_advice_to_trust_it(tmp_path, capsys):
    import torch

    from deepmvs_cli.core.errors import InputError
    from deepmvs_cli.learning.weights import read_weights

    bad = tmp_path / "evil.pt"
    torch.save({"model": _RunsCode()}, bad)
    with pytest.raises(InputError) as info:
        read_weights(bad)
    msg = str(info.value)
    assert "weights-only" in msg and "evil.pt" in msg
    assert "weights_only=False" not in msg and "weights_only set to False" not in msg and "\n" not in msg
    assert "this must never run" not in capsys.readouterr().out


def test_a_colmap_failure_on_a_full_disk_says_so(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from deepmvs_cli.core.errors import PipelineError
    from deepmvs_cli.sfm import reconstruction as sfm

    usage = namedtuple("usage", "total used free")
    log = tmp_path / "logs" / "colmap.log"
    log.parent.mkdir()
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 2**20, 2**20))
    full = r"the disk holding .* is full \(1 MiB free\).*std::bad_alloc"
    with pytest.raises(PipelineError, match=full), sfm.colmap_call("feature extraction", log):
        raise RuntimeError("std::bad_alloc")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**12, 0, 10**12))
    plain = r"feature extraction failed: std::bad_alloc \(COLMAP log"
    with pytest.raises(PipelineError, match=plain), sfm.colmap_call("feature extraction", log):
        raise RuntimeError("std::bad_alloc")


def test_a_single_readable_photo_is_named_as_too_few_not_as_corrupt(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "only.png"), np.full((32, 32, 3), 128, np.uint8))
    res = CliRunner().invoke(cli, ["sfm", str(photos), "-w", str(tmp_path / "ws")])
    one_error_line(res, 2, "holds 1 image; SfM needs at least 2")
    assert "corrupt" not in res.stderr and not (tmp_path / "ws").exists()
