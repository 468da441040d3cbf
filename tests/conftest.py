from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # tests/helpers.py

from deepmvs_cli.core.camera import Camera  # noqa: E402
from deepmvs_cli.core.workspace import Workspace  # noqa: E402
from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace  # noqa: E402
from helpers import pinhole, render_plane, rot_y, texture  # noqa: E402

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data (real third-party data); tests that need it skip with a reason when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not available: {SHARED_DATA} not found (see ../shared/data/INDEX.md)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def synth_scene(tmp_path_factory) -> Path:
    """A small synthetic outdoor scene on disk (6 views, 320 x 240), shared by the end-to-end tests."""
    from deepmvs_cli.evaluation.synthetic import make_scene, write_scene

    out = tmp_path_factory.mktemp("scene")
    write_scene(make_scene(seed=3, num_views=6, width=320, height=240), out)
    return out


@pytest.fixture()
def posed_ws(tmp_path):
    """A workspace with three posed views of a textured plane (no SfM needed)."""
    rng = np.random.default_rng(0)
    tex = texture(rng)
    cams = [
        Camera(pinhole(), np.c_[rot_y(a), [tx, 0, 0]], 160, 120)
        for a, tx in [(0, 0), (0.03, -0.3), (-0.03, 0.3)]
    ]
    imgs = [render_plane(c, 3.0, tex) for c in cams]
    ws = Workspace(tmp_path / "ws")
    write_posed_workspace(ws, PosedSample(["a.png", "b.png", "c.png"], imgs, cams, [None] * 3))
    return ws
