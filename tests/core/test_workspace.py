import numpy as np
import pytest

from deepmvs_cli.core.errors import WorkspaceError
from deepmvs_cli.core.workspace import TMP_MARK, Workspace, atomic_dir, atomic_path, write_npz


def test_atomic_path_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "depth" / "a.jpg.npz"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed")
    assert not target.exists()
    assert list(target.parent.iterdir()) == []


def test_atomic_path_keeps_old_file_until_success(tmp_path):
    target = tmp_path / "x.npz"
    write_npz(target, a=np.arange(3))
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"garbage")
        raise RuntimeError
    assert np.load(target)["a"].tolist() == [0, 1, 2]
    write_npz(target, a=np.arange(2))
    assert np.load(target)["a"].tolist() == [0, 1]


def test_atomic_dir_swaps_whole_folder(tmp_path):
    d = tmp_path / "sparse"
    with atomic_dir(d) as t:
        (t / "images.bin").write_text("v1")
    with pytest.raises(ValueError), atomic_dir(d) as t:
        (t / "images.bin").write_text("v2-partial")
        raise ValueError
    assert (d / "images.bin").read_text() == "v1"
    with atomic_dir(d) as t:
        (t / "images.bin").write_text("v2")
    assert (d / "images.bin").read_text() == "v2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]


def test_layout_uses_full_image_names(tmp_path):
    ws = Workspace(tmp_path)
    assert ws.depth_path("sub/IMG_0012.jpg") == tmp_path / "depth" / "sub" / "IMG_0012.jpg.npz"
    assert ws.depth_path("IMG_0012.png") != ws.depth_path("IMG_0012.jpg")
    write_npz(ws.depth_path("sub/IMG_0012.jpg"), a=np.zeros(1))
    (ws.depth_dir / f"{TMP_MARK}junk.npz").write_bytes(b"")
    assert ws.depth_names() == ["sub/IMG_0012.jpg"]


def test_missing_workspace_and_model_errors(tmp_path):
    with pytest.raises(WorkspaceError, match="does not exist"):
        Workspace(tmp_path / "nope").require_model()
    with pytest.raises(WorkspaceError, match="no sparse model"):
        Workspace(tmp_path).require_model()
