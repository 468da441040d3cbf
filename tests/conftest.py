from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # tests/helpers.py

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
    from deepmvs_cli.synth import make_scene, write_scene

    out = tmp_path_factory.mktemp("scene")
    write_scene(make_scene(seed=3, num_views=6, width=320, height=240), out)
    return out
