import numpy as np
import pytest

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.core.settings import SelectOptions
from deepmvs_cli.io.colmap_model import SparseModel, View
from deepmvs_cli.sfm.select import max_disparity_from_points, select_views
from helpers import pinhole, rot_y


def _view(i, R, t, ids):
    return View(i, f"img{i}.png", Camera(pinhole(), np.c_[R, t], 160, 120), np.array(sorted(ids), np.int64))


def test_neighbours_ranked_by_shared_points():
    pts = np.random.default_rng(0).uniform([-1, -1, 4], [1, 1, 6], (100, 3))
    ids = np.arange(100)
    v1 = _view(1, np.eye(3), np.zeros(3), range(0, 100))
    v2 = _view(2, np.eye(3), [-0.1, 0, 0], range(0, 30))
    v3 = _view(3, np.eye(3), [-0.2, 0, 0], range(0, 60))
    v4 = _view(4, np.eye(3), [-0.3, 0, 0], range(0, 45))
    v5 = _view(5, np.eye(3), [5, 0, 0], [])  # shares nothing: dropped
    doc = select_views(SparseModel([v1, v2, v3, v4, v5], ids, pts), SelectOptions(max_neighbors=2))
    e1 = doc["views"][0]
    assert e1["neighbor_rule"] == "shared_points"
    assert [n["id"] for n in e1["neighbors"]] == [3, 4]
    assert [n["shared_points"] for n in e1["neighbors"]] == [60, 45]
    e2 = doc["views"][1]
    assert [n["id"] for n in e2["neighbors"]] == [1, 3]


def test_range_rule_quantile_times_stretch():
    z = np.linspace(1.0, 10.0, 1000)
    pts = np.c_[np.zeros_like(z), np.zeros_like(z), z]
    behind = np.array([[0, 0, -2.0]])
    v = _view(1, np.eye(3), np.zeros(3), [])
    m, n = max_disparity_from_points(v, np.r_[pts, behind], 0.99, 1.333333)
    assert n == 1000
    assert m == pytest.approx(np.quantile(1 / z, 0.99) * 1.333333)


def test_pose_fallback_when_points_are_too_few():
    pts = np.array([[0, 0, 5.0]] * 3)
    ids = np.arange(3)
    a = _view(1, np.eye(3), np.zeros(3), [0, 1, 2])
    b = _view(2, rot_y(0.1), [-0.5, 0, 0], [0])
    c = _view(3, rot_y(0.4), [-1.5, 0, 0], [])
    d = _view(4, rot_y(np.pi), [0, 0, 0], [])  # looks away: not a neighbour
    doc = select_views(SparseModel([a, b, c, d], ids, pts), SelectOptions())
    e = doc["views"][0]
    assert e["neighbor_rule"] == "viewing_direction"
    assert [n["id"] for n in e["neighbors"]] == [2, 3]
    assert e["max_disparity"] is None and e["num_points"] == 3


def test_bad_options():
    with pytest.raises(InputError):
        select_views(SparseModel([], np.zeros(0, np.int64), np.zeros((0, 3))), SelectOptions(max_neighbors=0))


def test_shared_point_counts_from_the_index_equal_pairwise_intersections():
    from deepmvs_cli.sfm.select import SharedPoints

    rng = np.random.default_rng(5)
    cam = Camera(pinhole(), np.c_[np.eye(3), np.zeros(3)], 160, 120)
    views = [
        View(i, f"v{i}.png", cam, np.unique(rng.integers(0, 300, rng.integers(0, 80))).astype(np.int64))
        for i in rng.permutation(40) + 1
    ]
    sp = SharedPoints(views)
    for ref in views:
        want = sorted(
            (
                (v.image_id, int(np.intersect1d(ref.point3D_ids, v.point3D_ids).size))
                for v in views
                if v is not ref
            ),
            key=lambda x: (-x[1], x[0]),
        )
        want = [w for w in want if w[1] > 0]
        assert [(v.image_id, n) for v, n in sp.ranked(ref)] == want
        assert [(v.image_id, n) for v, n in sp.ranked(ref, 3)] == want[:3]


def test_a_view_with_few_points_of_its_own_takes_its_range_from_the_points_inside_its_view():
    rng = np.random.default_rng(1)
    inside = rng.uniform([-0.5, -0.5, 2], [0.5, 0.5, 8], (50, 3))  # in front of both cameras
    behind = np.array([[0, 0, -1.0]] * 5)  # behind view 1: no evidence of its range
    aside = np.array([[40.0, 0, 1.0]] * 5)  # outside its image
    pts = np.r_[inside, behind, aside]
    ids = np.arange(len(pts))
    a = _view(1, np.eye(3), np.zeros(3), [0, 1])  # two of its own (< min_points)
    b = _view(2, np.eye(3), [-0.2, 0, 0], range(len(pts)))
    doc = select_views(SparseModel([a, b], ids, pts), SelectOptions())
    e = doc["views"][0]
    assert e["range_rule"] == "frustum_points" and e["num_points"] == 50
    assert e["max_disparity"] == pytest.approx(np.quantile(1 / inside[:, 2], 0.99) * 1.333333)
    assert doc["views"][1]["range_rule"] == "own_points"
