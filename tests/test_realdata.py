"""Real data from ../shared/data (skipped with a reason when absent)."""

import pytest

from deepmvs_cli.core.settings import DepthOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.evaluation.runs import evaluate_posed_sample

pytestmark = pytest.mark.realdata

# One sample per group; bounds are the measured classical abs_rel (docs/benchmarks.md) plus a margin.
DEMON_BOUNDS = {
    "mvs_test_00043": 0.10,  # measured 0.047
    "sun3d_test_00009": 0.45,  # measured 0.369
    "rgbd_test_00038": 0.40,  # measured 0.324
    "scenes11_test_00015": 0.45,  # measured 0.375
}


@pytest.mark.parametrize("name", sorted(DEMON_BOUNDS))
def test_known_pose_depth_on_demon_dev(shared_data, tmp_path, name):
    m = evaluate_posed_sample(
        shared_data / "demon_test_dev" / name, Workspace(tmp_path / "ws"), DepthOptions(image_height=480)
    )
    assert m["n"] > 10000
    assert m["abs_rel"] < DEMON_BOUNDS[name], m
