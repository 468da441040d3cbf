"""Meshes (TSDF, Poisson) from exact synthetic depth maps, measured against the true surface."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.errors import PipelineError
from deepmvs_cli.core.settings import MeshOptions
from deepmvs_cli.core.workspace import Workspace, write_npz
from deepmvs_cli.evaluation.samples import PosedSample, write_posed_workspace
from deepmvs_cli.fusion.mesh import run_mesh


def _distance(mesh, pts):
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return rc.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def _write_maps(ws, scene, confidence=None, disparity_scale=None):
    for i, v in enumerate(scene.views):
        disp = np.where(v.depth > 0, 1.0 / np.maximum(v.depth, 1e-12), 0).astype(np.float32)  # 0 = sky
        if disparity_scale is not None:
            disp *= disparity_scale[i]
        conf = np.ones_like(disp) if confidence is None else np.full_like(disp, confidence[i])
        write_npz(
            ws.depth_path(v.name),
            disparity=disp,
            confidence=conf,
            K=v.camera.K,
            cam_from_world=v.camera.cam_from_world,
            image_id=np.int64(i + 1),
            image_name=np.str_(v.name),
            meta=np.str_(json.dumps({"max_disparity": float(disp.max())})),
        )


@pytest.fixture(scope="module")
def scene_ws(tmp_path_factory):
    from deepmvs_cli.evaluation.synthetic import make_scene, sample_surface

    scene = make_scene(seed=3, num_views=5, width=160, height=120)
    ws = Workspace(tmp_path_factory.mktemp("ws"))
    sample = PosedSample(
        [v.name for v in scene.views],
        [v.image for v in scene.views],
        [v.camera for v in scene.views],
        [None] * 5,
    )
    write_posed_workspace(ws, sample)
    _write_maps(ws, scene)
    gt = sample_surface(scene, 20000, seed=1, visible_only=True)
    near = np.min([np.linalg.norm(gt - v.camera.center, axis=1) for v in scene.views], axis=0) < 10
    return scene, ws, gt[near]  # the far ground is seen at grazing angles by a few pixels only


def test_tsdf_mesh_matches_the_true_surface(scene_ws):
    import open3d as o3d

    scene, ws, gt_near = scene_ws
    rep = run_mesh(ws, ws.root / "tsdf.ply", MeshOptions())
    vox = rep.voxel_size
    assert rep.sdf_trunc == pytest.approx(4 * vox) and rep.num_triangles > 10000
    mesh = o3d.io.read_triangle_mesh(rep.output)
    acc = _distance(scene.mesh, np.asarray(mesh.vertices))
    assert np.median(acc) < 0.3 * vox and np.percentile(acc, 99) < 2 * vox  # sky never became surface
    comp = _distance(mesh, gt_near)
    assert np.mean(comp < 3 * vox) > 0.75
    assert mesh.has_vertex_colors()


def test_tsdf_confidence_weights_and_mask(scene_ws, tmp_path):
    scene, _, _ = scene_ws
    ws = Workspace(tmp_path / "ws")
    sample = PosedSample(
        [v.name for v in scene.views],
        [v.image for v in scene.views],
        [v.camera for v in scene.views],
        [None] * 5,
    )
    write_posed_workspace(ws, sample)
    # view 2's map is 2 % too near everywhere (within the truncation band), but nearly without confidence
    _write_maps(ws, scene, confidence=[1, 1, 0.02, 1, 1], disparity_scale=[1, 1, 1.02, 1, 1])
    weighted = run_mesh(ws, tmp_path / "w.ply", MeshOptions(voxel_size=0.05))
    plain = run_mesh(ws, tmp_path / "p.ply", MeshOptions(voxel_size=0.05, confidence_weights=False))
    import open3d as o3d

    err_w = _distance(scene.mesh, np.asarray(o3d.io.read_triangle_mesh(weighted.output).vertices))
    err_p = _distance(scene.mesh, np.asarray(o3d.io.read_triangle_mesh(plain.output).vertices))
    assert np.percentile(err_w, 90) < 0.5 * np.percentile(err_p, 90)
    with pytest.raises(PipelineError, match="empty"):
        run_mesh(ws, tmp_path / "m.ply", MeshOptions(voxel_size=0.05, min_confidence=1.5))


def test_poisson_mesh_with_density_trimming(scene_ws):
    import open3d as o3d

    scene, ws, gt_near = scene_ws
    rep = run_mesh(ws, ws.root / "poisson.ply", MeshOptions(method="poisson", density_quantile=0.05))
    assert 6 <= rep.poisson_depth <= 12
    mesh = o3d.io.read_triangle_mesh(rep.output)
    acc = _distance(scene.mesh, np.asarray(mesh.vertices))
    assert np.median(acc) < 0.5 * rep.voxel_size
    assert np.mean(_distance(mesh, gt_near) < 3 * rep.voxel_size) > 0.7
    untrimmed = run_mesh(ws, ws.root / "p0.ply", MeshOptions(method="poisson", density_quantile=0.0))
    assert untrimmed.num_vertices > rep.num_vertices


def test_cli_mesh(scene_ws):
    _, ws, _ = scene_ws
    out = ws.root / "cli.ply"
    res = CliRunner().invoke(
        cli, ["mesh", "-w", str(ws.root), "-o", str(out), "--voxel-size", "0.08", "--json"]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["output"] == str(out) and out.is_file() and doc["voxel_size"] == 0.08
    res = CliRunner().invoke(cli, ["mesh", "-w", str(ws.root), "-o", str(ws.root / "x.obj")])
    assert res.exit_code == 2 and "must end in .ply" in res.stderr
