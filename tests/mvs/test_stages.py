"""The depth stage: the two-pass disparity range (``two_pass_range``), the baseline range fallback,
cost aggregation."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from deepmvs_cli.core.errors import InputError
from deepmvs_cli.core.settings import DepthOptions, SelectOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.mvs.ranges import narrowed_range
from deepmvs_cli.mvs.stages import run_depth
from deepmvs_cli.sfm.select import run_select


def _log_probs(labels: np.ndarray, D: int) -> torch.Tensor:
    lp = torch.full((D, *labels.shape), -10.0)
    lp.scatter_(0, torch.from_numpy(labels)[None], 0.0)
    return lp


def test_narrowed_range_follows_the_answered_planes():
    opt = DepthOptions(two_pass_range=True)
    D = 100
    labels = np.random.default_rng(0).integers(5, 11, (40, 50))  # the scene in planes 5..10 of 0..99
    labels[:10] = 0  # sky: no evidence of the near end
    new = narrowed_range(_log_probs(labels, D), 2.0, opt)
    assert new is not None and abs(new - 1.25 * 11 * 2.0 / 99) < 1e-9
    labels[0, 0] = 99  # one outlier does not widen the 98 % quantile
    assert abs(narrowed_range(_log_probs(labels, D), 2.0, opt) - new) < 1e-9
    assert narrowed_range(_log_probs(np.full((40, 50), 90), D), 2.0, opt) is None  # already tight
    assert narrowed_range(_log_probs(np.zeros((40, 50), np.int64), D), 2.0, opt) is None  # all sky


def test_two_pass_range_resweeps_a_wide_range_at_the_finer_step(posed_ws):
    ws = posed_ws
    run_select(ws, SelectOptions())
    errs = {}
    for rr in (False, True):
        opts = DepthOptions(
            method="classical",
            max_disparity=3.0,
            num_disparities=48,
            image_height=0,
            two_pass_range=rr,
            overwrite=True,
            subplane=False,
        )
        run_depth(ws, ["a.png"], False, opts)
        with np.load(ws.depth_path("a.png")) as z:
            meta = json.loads(str(z["meta"]))
            errs[rr] = float(np.median(np.abs(z["disparity"][20:-20, 20:-20] - 1 / 3.0)))
        if rr:
            assert abs(meta["first_max_disparity"] - 3.0) < 1e-9
            assert 1 / 3.0 < meta["max_disparity"] < 1.0  # narrowed around the plane at disparity 1/3
            assert errs[rr] < 0.5 * meta["max_disparity"] / 47 + 1e-6  # within half a fine plane step
        else:
            assert abs(meta["max_disparity"] - 3.0) < 1e-9
    assert errs[True] < errs[False]


def test_a_view_without_sparse_points_takes_its_range_from_its_own_triangulated_matches(posed_ws, capsys):
    ws = posed_ws
    run_select(ws, SelectOptions())
    entry = next(e for e in json.loads(ws.views_path.read_text())["views"] if e["name"] == "a.png")
    assert entry["max_disparity"] is None  # posed input, no points: no range from select
    opts = DepthOptions(method="classical", num_disparities=48, image_height=0, num_neighbors=2)
    run_depth(ws, ["a.png"], False, opts)
    assert "SIFT matches with the neighbours" in " ".join(capsys.readouterr().err.split())
    with np.load(ws.depth_path("a.png")) as z:
        meta = json.loads(str(z["meta"]))
        disp = z["disparity"]
    # select's rule (99th percentile of 1 / z, x 4/3) on the plane at depth 3: about 0.44, where the
    # baseline rule (1 / the median baseline, 0.3) would sweep to 3.3
    assert 1 / 3.0 < meta["max_disparity"] < 0.6
    assert np.median(np.abs(disp[20:-20, 20:-20] - 1 / 3.0)) < 0.02  # the plane at depth 3


def test_without_points_or_matches_the_range_falls_back_to_the_baseline(posed_ws, capsys):
    from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
    from deepmvs_cli.io.colmap_model import read_model

    model = read_model(posed_ws.sparse_dir)
    blank = np.full((120, 160, 3), 128, np.uint8)  # nothing to match
    cams = [v.camera for v in model.views]
    ws = Workspace(posed_ws.root.parent / "blank")
    write_posed_workspace(ws, PosedSample([v.name for v in model.views], [blank] * 3, cams, [None] * 3))
    run_select(ws, SelectOptions())
    opts = DepthOptions(method="classical", num_disparities=8, image_height=0, num_neighbors=2)
    run_depth(ws, ["a.png"], False, opts)
    assert "baseline" in capsys.readouterr().err
    with np.load(ws.depth_path("a.png")) as z:
        meta = json.loads(str(z["meta"]))
    assert abs(meta["max_disparity"] - 1 / 0.3) < 1e-6  # 1 / the median baseline to b and c (0.3)


@pytest.mark.parametrize("aggregate", ["sgm", "guided"])
def test_aggregation_keeps_a_well_textured_plane(posed_ws, aggregate):
    ws = posed_ws
    run_select(ws, SelectOptions())
    opts = DepthOptions(
        method="classical", max_disparity=1.0, num_disparities=48, image_height=0, aggregate=aggregate
    )
    run_depth(ws, ["a.png"], False, opts)
    with np.load(ws.depth_path("a.png")) as z:
        meta = json.loads(str(z["meta"]))
        disp, conf = z["disparity"], z["confidence"]
    assert meta["aggregate"] == aggregate
    assert np.median(np.abs(disp[20:-20, 20:-20] - 1 / 3.0)) < 1.0 / 47
    assert np.isfinite(conf).all() and conf.min() >= 0 and conf.max() <= 1


def test_an_unknown_aggregation_is_an_input_error(posed_ws):
    run_select(posed_ws, SelectOptions())
    with pytest.raises(InputError, match="aggregation"):
        run_depth(posed_ws, ["a.png"], False, DepthOptions(max_disparity=1.0, aggregate="median"))


def test_a_map_that_cannot_fit_in_memory_is_refused_before_any_work(posed_ws, monkeypatch):
    from deepmvs_cli.mvs import memory

    run_select(posed_ws, SelectOptions())
    opts = DepthOptions(max_disparity=1.0, num_disparities=48, image_height=0)
    need = memory.estimated_bytes(120, 160, 48, opts)
    monkeypatch.setattr(memory, "available_memory", lambda: need // 4)
    with pytest.raises(InputError, match=r"--image-height (\d+)") as info:
        run_depth(posed_ws, ["a.png"], False, opts)
    assert not posed_ws.depth_path("a.png").exists()
    suggested = int(info.value.args[0].split("--image-height ")[1].split()[0])
    assert 0 < suggested <= 60  # a quarter of the memory: at most half the height
    monkeypatch.setattr(memory, "available_memory", lambda: need * 2)
    run_depth(posed_ws, ["a.png"], False, opts)
    assert posed_ws.depth_path("a.png").exists()


def test_an_allocation_failure_is_one_clear_line(posed_ws, monkeypatch):
    from deepmvs_cli.core.errors import PipelineError
    from deepmvs_cli.mvs import stages as depth_mod

    run_select(posed_ws, SelectOptions())

    def boom(*a, **k):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:117] DefaultCPUAllocator: not enough memory")

    monkeypatch.setattr(depth_mod, "aggregate_and_refine", boom)
    with pytest.raises(PipelineError, match="out of memory.*--image-height"):
        run_depth(posed_ws, ["a.png"], False, DepthOptions(max_disparity=1.0, num_disparities=16))
    assert not posed_ws.depth_path("a.png").exists()


def test_a_missing_preview_is_restored_when_the_map_is_skipped(posed_ws):
    run_select(posed_ws, SelectOptions())
    opts = DepthOptions(max_disparity=1.0, num_disparities=16, image_height=0)
    run_depth(posed_ws, ["a.png"], False, opts)
    png = posed_ws.depth_preview_path("a.png")
    first = png.read_bytes()
    png.unlink()  # as after a kill between the map and its preview
    rep = run_depth(posed_ws, ["a.png"], False, opts)
    assert rep.skipped == ["a.png"] and png.read_bytes() == first


def test_multi_view_consistency_lowers_the_confidence_where_views_disagree(posed_ws):
    from deepmvs_cli.core.workspace import write_npz
    from deepmvs_cli.io.depthmap import DepthMap
    from deepmvs_cli.mvs.consistency import depth_disagreement

    run_select(posed_ws, SelectOptions())
    opts = DepthOptions(max_disparity=1.0, num_disparities=32, image_height=0)
    run_depth(posed_ws, [], True, opts)  # all three views: each map is checked against the others
    with np.load(posed_ws.depth_path("a.png")) as z:
        meta = json.loads(str(z["meta"]))
        conf, photo, dis = z["confidence"], z["confidence_photometric"], z["disagreement"]
    assert sorted(meta["consistency_with"]) == ["b.png", "c.png"]
    inner = (slice(20, -20), slice(20, -20))
    assert np.median(dis[inner]) < 0.02  # the plane is found in every view: they agree
    assert np.allclose(conf, photo * np.exp(-dis / 0.05), atol=1e-6)
    # corrupt b's map: a's disagreement with b alone becomes large, so its confidence drops
    b = DepthMap.load(posed_ws.depth_path("b.png"))
    a = DepthMap.load(posed_ws.depth_path("a.png"))
    wrong = DepthMap(b.image_id, b.name, b.disparity * 2.0, b.confidence, b.camera)
    assert np.median(depth_disagreement(a, [wrong])[inner]) > 0.5
    with np.load(posed_ws.depth_path("b.png")) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["disparity"] = (arrays["disparity"] * 2.0).astype(np.float32)
    write_npz(posed_ws.depth_path("b.png"), **arrays)
    run_depth(posed_ws, ["c.png"], False, dataclasses.replace(opts, overwrite=True))  # refresh a's check
    with np.load(posed_ws.depth_path("a.png")) as z:
        assert np.allclose(z["confidence_photometric"], photo)  # idempotent: the photometric part is kept
        assert np.median(z["disagreement"][inner]) < 0.02  # c still agrees with a


def test_match_stride_reaches_the_classical_matcher_and_the_cli_declares_it_once():
    from click.testing import CliRunner

    from deepmvs_cli.cli.main import cli
    from deepmvs_cli.mvs.matchers import get_matcher

    classical = DepthOptions(method="classical")
    assert get_matcher("classical", **classical.matcher_kwargs()).stride == 2
    assert (
        get_matcher("classical", **DepthOptions(method="classical", match_stride=1).matcher_kwargs()).stride
        == 1
    )
    for cmd in ("depth", "eval"):  # one declaration, shown by every command that runs the matcher
        out = CliRunner().invoke(cli, [cmd, "--help"]).output
        assert "--match-stride" in out and "--crf-stride" in out


def test_the_image_cache_decodes_once_and_rereads_a_rewritten_file(posed_ws, monkeypatch):
    import os

    import cv2

    from deepmvs_cli.core.camera import Camera
    from deepmvs_cli.mvs import stages

    cache = stages._ImageCache()
    reads = []
    real = stages.workspace_rgb
    monkeypatch.setattr(stages, "workspace_rgb", lambda *a: reads.append(a[1]) or real(*a))
    path = posed_ws.image_path("a.png")
    h, w = cv2.imread(str(path)).shape[:2]
    cam = Camera(np.eye(3), np.c_[np.eye(3), np.zeros(3)], w, h)
    a = cache.get(posed_ws, "a.png", cam)
    assert cache.get(posed_ws, "a.png", cam) is a and reads == ["a.png"]  # the second read is a hit
    assert not a.flags.writeable  # shared between sweeps: read-only
    small = Camera(np.eye(3), np.c_[np.eye(3), np.zeros(3)], w // 2, h // 2)
    assert cache.get(posed_ws, "a.png", small).shape == (h // 2, w // 2, 3)  # another size: its own entry
    cv2.imwrite(str(path), 255 - cv2.imread(str(path)))  # the image rewritten (a rerun sfm)
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    b = cache.get(posed_ws, "a.png", cam)
    assert reads == ["a.png", "a.png", "a.png"] and np.array_equal(b, 255 - a)
    tiny = stages._ImageCache(budget=a.nbytes)  # room for one image: the older is evicted
    tiny.get(posed_ws, "a.png", cam)
    tiny.get(posed_ws, "b.png", cam)
    assert len(tiny.items) == 1


def test_the_plane_count_defaults_per_matcher_and_an_explicit_one_wins(posed_ws):
    from deepmvs_cli.mvs.stages import with_default_planes

    assert DepthOptions().method == "deepmvs" and DepthOptions().num_disparities is None
    assert with_default_planes(DepthOptions()).planes == 64  # the residual network takes any count
    assert with_default_planes(DepthOptions(model="lite")).planes == 100  # trained for 100, takes only 100
    assert with_default_planes(DepthOptions(method="classical")).planes == 100
    assert with_default_planes(DepthOptions(method="classical", num_disparities=12)).planes == 12
    with pytest.raises(ValueError, match="not resolved"):
        _ = DepthOptions().planes
    run_select(posed_ws, SelectOptions())
    run_depth(posed_ws, ["a.png"], False, DepthOptions(method="classical", num_neighbors=1))
    with np.load(posed_ws.depth_path("a.png")) as z:
        assert json.loads(str(z["meta"]))["num_disparities"] == 100
        assert int(z["disparity_label"].max()) <= 99
