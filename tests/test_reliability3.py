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
from deepmvs_cli.errors import InputError, WorkspaceError
from deepmvs_cli.workspace import Workspace
from helpers import one_error_line


def _run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


# 1. exif: photos are read as COLMAP reads them (stored pixels), never squashed ------------------
def test_exif_rotated_photo_is_read_as_stored_and_never_squashed(tmp_path):
    from PIL import Image

    from deepmvs_cli.images import image_size, read_bgr, try_read_rgb, workspace_rgb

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

