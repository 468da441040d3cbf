"""Running the per-view work of the dense stages as Ray tasks (``deepmvs depth --all --ray auto``).

Ray (``pip install deepmvs-cli[ray]``) is the engine: scheduling, retries of tasks whose worker died,
resources per task. This module only maps "one view" to "one task": the driver (the ``deepmvs``
process) holds the workspace lock and submits one task per view that is not done; each task runs
exactly the code the local loop runs for that view, writing its map atomically into the workspace,
which every Ray node must see at the same path (shared storage). A task killed mid-view leaves no
partial map (maps are renamed into place only when complete) and Ray reruns it; a rerun of the
command redoes whatever is still missing. The multi-view consistency pass runs after all view tasks,
as chunks of views in tasks of their own (each view's update reads the disparities only, which no
task changes), so the maps equal the serial run's bit for bit.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

from ..core import console
from ..core.errors import InputError

#: How often Ray retries a task whose worker process died (a task that raised is not retried).
TASK_RETRIES = 3
#: Views are grouped so that one task runs for about this long (measured on the views the driver
#: computes while Ray starts): a one-view task at 160 x 120 (0.35 s) pays about 8 % in Ray's per-task
#: cost, a 2 s group does not. A retried group recomputes its views (same bytes, written atomically).
TASK_SECONDS = 2.0
#: ... but never fewer than this many tasks per worker, so the last ones finish together.
TASKS_PER_SLOT = 4


def _ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise InputError(
            "--ray needs Ray: pip install 'deepmvs-cli[ray]' (or pip install ray), or drop --ray"
        ) from exc
    return ray


def _connect(address: str) -> Any:
    ray = _ray()
    if not console.console.is_terminal:  # a log file or a pipe: the workers' prefixes without colour
        os.environ.setdefault("RAY_COLOR_PREFIX", "0")
    if not ray.is_initialized():
        # the tasks' warnings (a corrected pose, a fallback range) reach the user's stderr, prefixed
        # with the worker; they log at the driver's verbosity (_task)
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True}
        if address == "auto" and not os.environ.get("RAY_ADDRESS"):
            # no cluster named: join one running on this machine, else start a local one
            try:
                ray.init(address="auto", **kw)
            except (ConnectionError, RuntimeError):
                # our own one-machine cluster: its workers are the work, so they run at the driver's
                # priority (Ray's default starts them at nice 15, under the driver and Ray's daemons)
                os.environ.setdefault("RAY_worker_niceness", "0")
                ray.init(**kw)
        else:
            ray.init(address=None if address == "auto" else address, **kw)
    return ray


TaskResult = tuple[str, dict[str, float], str | None, bool]  # name, timings, error, is an input error


def _task(fn: Callable[[Any], Any], item: Any, threads: int, verbosity: int = 1) -> Any:
    """One task in a Ray worker: ``fn(item)`` with this worker's thread budget, logging at the
    driver's verbosity (``-q`` quiets the workers too)."""
    import cv2
    import torch

    torch.set_num_threads(threads)  # workers sharing a node must not fight over its cores
    cv2.setNumThreads(threads)
    console.set_verbosity(verbosity)
    return fn(item)


def _submit(
    ray: Any, fn: Callable[[Any], Any], items: list[Any], cpus: float, gpus: float, what: str
) -> list[Any]:
    remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=TASK_RETRIES)(_task)
    fn_ref = ray.put(fn)  # shipped once (with the model and the matcher), not once per task
    threads = max(1, int(cpus))
    level = console.verbosity()
    pending = [remote.remote(fn_ref, e, threads, level) for e in items]
    console.info(f"ray: {len(pending)} {what} task(s), {cpus:g} CPU / {gpus:g} GPU each")
    return pending


def _collect(ray: Any, pending: list[Any]) -> Iterator[Any]:
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        yield ray.get(ready[0])


def _views(view: Callable[[Any], TaskResult], entries: list[Any]) -> list[TaskResult]:
    """One task's group of views, one after the other (each map written as it is done)."""
    return [view(e) for e in entries]


def group_size(num_views: int, seconds_per_view: float | None, slots: int) -> int:
    """How many views one Ray task runs: about ``TASK_SECONDS`` of work, at least ``TASKS_PER_SLOT``
    tasks per worker slot, and one view per task when nothing was measured."""
    if not seconds_per_view or num_views <= 0:
        return 1
    by_time = max(1, int(TASK_SECONDS / seconds_per_view))
    by_balance = max(1, math.ceil(num_views / (TASKS_PER_SLOT * max(1, slots))))
    return min(by_time, by_balance)


def _slots(ray: Any, cpus: float, gpus: float) -> int:
    res = ray.cluster_resources()
    fits = [res.get("CPU", 1.0) / cpus] if cpus > 0 else []
    if gpus > 0:
        fits.append(res.get("GPU", 0.0) / gpus)
    return max(1, int(min(fits))) if fits else 1


def map_on_ray(
    fn: Callable[[Any], Any], items: list[Any], address: str, cpus: float, gpus: float, what: str
) -> Iterator[Any]:
    """``fn(item)`` for every item as a Ray task (``cpus`` / ``gpus`` each, torch and OpenCV threads
    set to the task's CPUs); yields the results as tasks finish. ``fn`` is shipped to the cluster
    once. ``what`` names the tasks in the log line."""
    ray = _connect(address)
    yield from _collect(ray, _submit(ray, fn, items, cpus, gpus, what))


def run_views_on_ray(
    view: Callable[[Any], TaskResult], entries: list[Any], address: str, cpus: float, gpus: float
) -> Iterator[TaskResult]:
    """Run ``view(entry)`` (the local loop's per-view function: it computes and writes one map, and
    returns (name, timings, error, is_input_error)) for every entry as a Ray task; yields the results
    as tasks finish.

    Starting Ray takes seconds (6-10 s for a local one on two cores), so while ``ray.init`` runs, a
    thread of this process computes views from the front of the list exactly as the local loop
    does; the views it has not started by then go to Ray. A view's map does not depend on where it
    ran (tests compare with the serial run bit for bit). The rest go to Ray in groups of about
    ``TASK_SECONDS`` of work each (``group_size``), timed on the views the driver computed."""
    if _ray().is_initialized():
        yield from map_on_ray(view, entries, address, cpus, gpus, "view")
        return
    queue = list(reversed(entries))
    lock = threading.Lock()
    stop = threading.Event()
    done: list[TaskResult] = []
    seconds: list[float] = []
    crashed: list[BaseException] = []

    def local() -> None:
        while True:
            with lock:
                if stop.is_set() or not queue:
                    return
                entry = queue.pop()
            try:
                t0 = time.perf_counter()
                done.append(view(entry))
                seconds.append(time.perf_counter() - t0)
            except BaseException as exc:  # noqa: BLE001 - re-raised in the driver below
                crashed.append(exc)
                return

    worker = threading.Thread(target=local, name="deepmvs-views-while-ray-starts", daemon=True)
    worker.start()
    try:
        ray = _connect(address)
    finally:
        with lock:
            stop.set()
            rest = list(reversed(queue))
    # the views the driver finished say how long one takes (its first one includes warming up)
    per_view = min(seconds) if seconds else None
    k = group_size(len(rest), per_view, _slots(ray, cpus, gpus))
    groups = [rest[i : i + k] for i in range(0, len(rest), k)]
    what = f"view-group ({k} views each)" if k > 1 else "view"
    pending = _submit(ray, functools.partial(_views, view), groups, cpus, gpus, what) if groups else []
    worker.join()  # the view it was computing when Ray came up
    if crashed:
        raise crashed[0]
    if done:
        console.info(f"ray: {len(done)} view(s) computed by the driver while Ray started")
    yield from done
    for group in _collect(ray, pending):
        yield from group
