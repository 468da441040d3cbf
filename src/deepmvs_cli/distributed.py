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

import os
import threading
from collections.abc import Callable, Iterator
from typing import Any

from . import console
from .errors import InputError

#: How often Ray retries a task whose worker process died (a task that raised is not retried).
TASK_RETRIES = 3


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
    if not ray.is_initialized():
        kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address == "auto" and not os.environ.get("RAY_ADDRESS"):
            # no cluster named: join one running on this machine, else start a local one
            try:
                ray.init(address="auto", **kw)
            except (ConnectionError, RuntimeError):
                ray.init(**kw)
        else:
            ray.init(address=None if address == "auto" else address, **kw)
    return ray


TaskResult = tuple[str, dict[str, float], str | None, bool]  # name, timings, error, is an input error


def _task(fn: Callable[[Any], Any], item: Any, threads: int) -> Any:
    """One task in a Ray worker: ``fn(item)`` with this worker's thread budget."""
    import cv2
    import torch

    torch.set_num_threads(threads)  # workers sharing a node must not fight over its cores
    cv2.setNumThreads(threads)
    return fn(item)


def _submit(
    ray: Any, fn: Callable[[Any], Any], items: list[Any], cpus: float, gpus: float, what: str
) -> list[Any]:
    remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=TASK_RETRIES)(_task)
    fn_ref = ray.put(fn)  # shipped once (with the model and the matcher), not once per task
    threads = max(1, int(cpus))
    pending = [remote.remote(fn_ref, e, threads) for e in items]
    console.info(f"ray: {len(pending)} {what} task(s), {cpus:g} CPU / {gpus:g} GPU each")
    return pending


def _collect(ray: Any, pending: list[Any]) -> Iterator[Any]:
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        yield ray.get(ready[0])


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
    ran (tests compare with the serial run bit for bit)."""
    if _ray().is_initialized():
        yield from map_on_ray(view, entries, address, cpus, gpus, "view")
        return
    queue = list(reversed(entries))
    lock = threading.Lock()
    stop = threading.Event()
    done: list[TaskResult] = []
    crashed: list[BaseException] = []

    def local() -> None:
        while True:
            with lock:
                if stop.is_set() or not queue:
                    return
                entry = queue.pop()
            try:
                done.append(view(entry))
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
    pending = _submit(ray, view, rest, cpus, gpus, "view") if rest else []
    worker.join()  # the view it was computing when Ray came up
    if crashed:
        raise crashed[0]
    if done:
        console.info(f"ray: {len(done)} view(s) computed by the driver while Ray started")
    yield from done
    yield from _collect(ray, pending)
