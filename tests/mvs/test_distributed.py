"""Ray tasks and job-array shards give the serial run's maps bit for bit; status; dying workers."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from deepmvs_cli.cli.main import cli
from deepmvs_cli.core.errors import InputError
from deepmvs_cli.core.settings import DepthOptions, SelectOptions
from deepmvs_cli.core.workspace import Workspace
from deepmvs_cli.io.views import parse_shard, shard_entries
from deepmvs_cli.mvs.stages import run_depth
from deepmvs_cli.mvs.status import workspace_status
from deepmvs_cli.sfm.select import run_select

# the scheduling tests compare maps bit for bit: the classical matcher's plane chunks do not depend
# on the thread count; the network's convolutions do (oneDNN splits its sums by threads), so the
# default matcher gets a tolerance test of its own below
OPTS = DepthOptions(method="classical", max_disparity=1.0, num_disparities=24, image_height=0)


def _arrays(ws: Workspace, name: str) -> dict[str, np.ndarray]:
    with np.load(ws.depth_path(name)) as z:
        return {k: z[k] for k in z.files}


def _same_maps(a: Workspace, b: Workspace, names: list[str]) -> None:
    for n in names:
        x, y = _arrays(a, n), _arrays(b, n)
        assert sorted(x) == sorted(y), n
        for k in x:
            assert np.array_equal(x[k], y[k]), (n, k)


@pytest.fixture()
def three(posed_ws, tmp_path):
    """The posed 3-view workspace after `select`, plus two fresh copies of it."""
    run_select(posed_ws, SelectOptions())
    copies = []
    for tag in ("b", "c"):
        dst = tmp_path / f"ws-{tag}"
        shutil.copytree(posed_ws.root, dst)
        copies.append(Workspace(dst))
    return posed_ws, *copies


def test_shards_are_disjoint_cover_everything_and_are_deterministic():
    entries = [{"id": i, "name": f"{i}.png"} for i in (5, 1, 9, 3, 7)]
    parts = [shard_entries(entries, (i, 3)) for i in range(3)]
    names = [e["name"] for p in parts for e in p]
    assert sorted(names) == sorted(e["name"] for e in entries) and len(set(names)) == 5
    assert [e["id"] for e in parts[0]] == [1, 7] and max(map(len, parts)) - min(map(len, parts)) <= 1
    assert shard_entries(list(reversed(entries)), (1, 3)) == parts[1]
    assert parse_shard("2/8") == (2, 8)
    for bad in ("8/8", "-1/2", "1", "a/b", "0/0"):
        with pytest.raises(InputError, match="--shard"):
            parse_shard(bad)


def test_job_array_shards_then_a_final_run_equal_the_serial_run(three):
    serial, sharded, _ = three
    names = ["a.png", "b.png", "c.png"]
    run_depth(serial, [], True, OPTS)
    run_depth(sharded, [], True, dataclasses.replace(OPTS, shard="0/2"))
    st = workspace_status(sharded)
    assert st.views == 3 and len(st.done) == 2 and len(st.missing) == 1 and not st.complete
    assert sorted(st.consistency_pending) == sorted(st.done)  # shards leave the consistency to the end
    assert workspace_status(sharded, "1/2").missing == st.missing
    assert (sharded.logs_dir / "depth.shard-0-of-2.json").is_file()
    run_depth(sharded, [], True, dataclasses.replace(OPTS, shard="1/2"))
    assert len(workspace_status(sharded).consistency_pending) == 3
    rep = run_depth(sharded, [], True, OPTS)  # everything skipped: only the consistency pass runs
    assert sorted(rep.skipped) == names and not rep.done
    st = workspace_status(sharded)
    assert st.complete and not st.consistency_pending
    _same_maps(serial, sharded, names)


def test_status_cli_lists_what_is_left_on_stdout(three):
    ws, _, _ = three
    run_depth(ws, ["b.png"], False, OPTS)
    res = CliRunner().invoke(cli, ["status", "-w", str(ws.root)])
    assert res.exit_code == 0, res.output
    assert res.stdout.split() == ["a.png", "c.png"]
    res = CliRunner().invoke(cli, ["status", "-w", str(ws.root), "--json"])
    doc = json.loads(res.stdout)
    assert doc["done"] == ["b.png"] and doc["complete"] is False


@pytest.mark.slow
def test_ray_tasks_equal_the_serial_run_and_survive_a_dying_worker(three, tmp_path):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'deepmvs-cli[ray]')")
    from deepmvs_cli.mvs.distributed import run_views_on_ray

    serial, on_ray, _ = three
    names = ["a.png", "b.png", "c.png"]
    run_depth(serial, [], True, OPTS)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        rep = run_depth(on_ray, [], True, dataclasses.replace(OPTS, ray="auto"))
        assert sorted(rep.done) == names
        _same_maps(serial, on_ray, names)

        # a worker that dies mid-task (os._exit: no exception, no cleanup) is replaced and the task
        # rerun; the first attempt's half-written file never becomes an output
        marker, out = tmp_path / "died-once", tmp_path / "out"
        out.mkdir()

        def view(entry):  # noqa: ANN001
            from deepmvs_cli.core.workspace import atomic_path

            with atomic_path(out / entry["name"]) as tmp:
                Path(tmp).write_text("half")
                if not marker.exists():
                    marker.write_text("x")
                    os._exit(1)
                Path(tmp).write_text("whole")
            return entry["name"], {}, None, False

        results = list(run_views_on_ray(view, [{"name": "v.txt"}], "auto", 1, 0))
        assert results == [("v.txt", {}, None, False)] and marker.exists()
        assert (out / "v.txt").read_text() == "whole"
    finally:
        ray.shutdown()


def test_a_task_logs_at_the_drivers_verbosity_with_its_thread_budget():
    import torch

    from deepmvs_cli.core import console
    from deepmvs_cli.mvs import distributed

    before, threads = console.verbosity(), torch.get_num_threads()
    try:
        seen = distributed._task(lambda _: (console.verbosity(), torch.get_num_threads()), None, 1, 0)
    finally:
        console.set_verbosity(before)
        torch.set_num_threads(threads)
    assert seen == (0, 1)


def test_group_size_aims_at_task_seconds_but_keeps_every_worker_busy():
    from deepmvs_cli.mvs.distributed import TASK_SECONDS, TASKS_PER_SLOT, group_size

    assert group_size(1000, None, 2) == 1  # nothing measured: one view a task
    assert group_size(1000, TASK_SECONDS / 5, 2) == 5  # small views: about TASK_SECONDS a task
    assert group_size(1000, TASK_SECONDS * 3, 2) == 1  # big views: one each
    assert group_size(20, TASK_SECONDS / 50, 2) == -(-20 // (TASKS_PER_SLOT * 2))  # balance wins
    assert group_size(0, 0.1, 2) == 1


def test_views_go_to_ray_in_groups_and_each_comes_back_once(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'deepmvs-cli[ray]')")
    from deepmvs_cli.mvs import distributed

    assert not ray.is_initialized()
    sizes = []

    def size(n, sec, slots):  # noqa: ANN001, ANN202
        sizes.append((n, sec, slots))
        return 3

    marker, driver = tmp_path / "ray-is-up", os.getpid()

    def connect(address):  # noqa: ANN001, ANN202 - the brief's local test cluster
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        marker.write_text("up")
        return ray

    def touch(entry):  # noqa: ANN001, ANN202 - a stand-in for the per-view function
        import time

        time.sleep(0.2)
        Path(entry["dir"], entry["name"]).write_text(str(os.getpid()))
        t0 = time.monotonic()
        later = entry["name"] != "00"  # the driver's first view is timed; the next waits for Ray
        while later and os.getpid() == driver and not marker.exists() and time.monotonic() - t0 < 120:
            time.sleep(0.01)  # (so views are left for Ray however slowly it starts)
        return entry["name"], {"t": 0.2}, None, False

    monkeypatch.setattr(distributed, "group_size", size)
    monkeypatch.setattr(distributed, "_connect", connect)
    entries = [{"dir": str(tmp_path), "name": f"{i:02d}"} for i in range(60)]
    try:
        out = list(distributed.run_views_on_ray(touch, entries, "auto", 1, 0))
    finally:
        ray.shutdown()
    assert sorted(r[0] for r in out) == [e["name"] for e in entries]  # each view once
    assert all(r[2] is None for r in out) and all((tmp_path / e["name"]).exists() for e in entries)
    ((n, sec, slots),) = sizes
    assert n > 0 and slots == 2 and sec is not None and sec >= 0.2  # timed on the driver's views
    pids = {(tmp_path / e["name"]).read_text() for e in entries}
    assert str(os.getpid()) in pids and len(pids) > 1  # the driver and Ray workers both ran views


def test_views_computed_while_ray_starts_equal_the_serial_run(three, monkeypatch, capsys):
    """While Ray starts, the driver computes views itself; the rest go to Ray; the maps are the
    serial run's. A slow start is simulated: Ray comes up once the driver has written a map."""
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'deepmvs-cli[ray]')")
    import time

    from deepmvs_cli.mvs import distributed

    serial, on_ray, _ = three
    names = ["a.png", "b.png", "c.png"]
    run_depth(serial, [], True, OPTS)
    assert not ray.is_initialized()

    def slow_start(address):  # noqa: ANN001
        if ray.is_initialized():  # the consistency pass's tasks, after the views
            return ray
        t0 = time.monotonic()
        while not any(on_ray.depth_path(n).exists() for n in names) and time.monotonic() - t0 < 120:
            time.sleep(0.02)
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        return ray

    monkeypatch.setattr(distributed, "_connect", slow_start)
    try:
        rep = run_depth(on_ray, [], True, dataclasses.replace(OPTS, ray="auto"))
    finally:
        ray.shutdown()
    assert sorted(rep.done) == names
    err = capsys.readouterr().err
    assert "computed by the driver while Ray started" in err
    _same_maps(serial, on_ray, names)


def test_shards_share_the_lock_and_exclude_other_writers(three):
    import subprocess
    import sys
    import textwrap

    from deepmvs_cli.core.errors import WorkspaceError

    ws, _, _ = three
    code = textwrap.dedent(f"""
        import sys
        from deepmvs_cli.core.workspace import workspace_lock
        with workspace_lock({str(ws.root)!r}, "depth", shared=True):  # another part of the job array
            print("held", flush=True)
            sys.stdin.read()
    """)
    holder = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        rep = run_depth(ws, [], True, dataclasses.replace(OPTS, shard="1/3"))
        assert len(rep.done) == 1
        with pytest.raises(WorkspaceError, match="in use"):
            run_depth(ws, [], True, OPTS)  # a whole-workspace writer waits for the parts
    finally:
        holder.communicate("")


def test_two_views_at_once_equal_one_at_a_time(three, monkeypatch):
    from deepmvs_cli.mvs import consistency

    one, two, _ = three
    names = ["a.png", "b.png", "c.png"]
    monkeypatch.setattr(consistency, "CONSISTENCY_MIN_PER_THREAD", 1)  # the consistency on 2 threads too
    run_depth(one, [], True, dataclasses.replace(OPTS, jobs=1))
    rep = run_depth(two, [], True, dataclasses.replace(OPTS, jobs=2))
    assert sorted(rep.done) == names
    _same_maps(one, two, names)
    log = json.loads(two.log_path("depth").read_text())
    assert log["jobs"] == 2 and log["wall_s"] > 0  # the stage's wall time beside its view-seconds
    assert json.loads(one.log_path("depth").read_text())["jobs"] == 1


def test_the_default_network_two_views_at_once_agree_with_one_at_a_time(three):
    one, two, _ = three
    names = ["a.png", "b.png", "c.png"]
    net = DepthOptions(max_disparity=1.0, num_disparities=24, image_height=0)
    assert net.method == "deepmvs"
    run_depth(one, [], True, dataclasses.replace(net, jobs=1))
    run_depth(two, [], True, dataclasses.replace(net, jobs=2))
    for n in names:
        x, y = _arrays(one, n), _arrays(two, n)
        assert sorted(x) == sorted(y), n
        step = 1.0 / 23
        # float rounding of the correction may flip a pixel's plane where two are near-equal: rare
        assert np.mean(np.abs(x["disparity"] - y["disparity"]) > 0.5 * step) < 0.01, n
        assert np.median(np.abs(x["disparity"] - y["disparity"])) < 1e-4, n


def test_views_at_once_keep_order_share_the_threads_and_report_a_failing_view():
    import threading

    import torch

    from deepmvs_cli.mvs import stages

    seen = []

    def work(model, entry, rep):  # noqa: ANN001, ANN202 - a stand-in for the per-view function
        seen.append((threading.get_ident(), torch.get_num_threads()))
        if entry.name == "b":
            raise InputError("b: unreadable")
        rep.add_time("t", 1.0)

    entries = [dataclasses.make_dataclass("E", ["name"])(n) for n in "abcd"]
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(4)
        out = list(stages._local_views(work, None, entries, False, 2))
        assert torch.get_num_threads() == 4  # the caller's count is back
    finally:
        torch.set_num_threads(threads)
    assert [o[0] for o in out] == ["a", "b", "c", "d"]
    assert out[1][2:] == ("b: unreadable", True) and all(o[2] is None for o in out if o[0] != "b")
    assert {t for _, t in seen} == {2} and len({i for i, _ in seen}) <= 2  # two workers of 2 threads
    assert threading.get_ident() not in {i for i, _ in seen}


def test_views_at_once_rule(posed_ws, monkeypatch):
    import torch

    from deepmvs_cli.io.colmap_model import read_model
    from deepmvs_cli.io.views import load_views, resolve_refs
    from deepmvs_cli.mvs import stages

    run_select(posed_ws, SelectOptions())
    model = read_model(posed_ws.sparse_dir)
    todo = resolve_refs(load_views(posed_ws), [], True)
    opts = DepthOptions(device="cpu", num_disparities=64)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert stages.views_at_once(opts, model, todo) == 2
        assert stages.views_at_once(opts, model, todo[:1]) == 1  # one view: nothing to overlap
        assert stages.views_at_once(dataclasses.replace(opts, jobs=1), model, todo) == 1
        assert stages.views_at_once(dataclasses.replace(opts, jobs=8), model, todo) == 3  # <= views
        monkeypatch.setattr(stages, "available_memory", lambda: 10 * 2**20)  # two maps would not fit
        assert stages.views_at_once(opts, model, todo) == 1
        monkeypatch.setattr(stages, "available_memory", lambda: 64 * 2**30)
        assert stages.views_at_once(opts, model, todo) == 2
        torch.set_num_threads(1)
        assert stages.views_at_once(opts, model, todo) == 1  # one thread: one view
    finally:
        torch.set_num_threads(threads)
