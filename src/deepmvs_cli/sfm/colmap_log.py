"""COLMAP's own output during SfM: file descriptors 1 and 2 pointed at the log file while pycolmap runs,
the log read back line by line to drive the progress bars, and COLMAP failures turned into one line."""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import shutil
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from ..core import console as con
from ..core.errors import InputError, PipelineError


# ------------------------------------------------------------------------------------------------
# COLMAP output -> log file, progress from the log
# ------------------------------------------------------------------------------------------------
def _fflush_all() -> None:
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def muted_fds() -> Iterator[None]:
    """Send fds 1 and 2 to /dev/null (C-level decoder warnings), for blocks that print nothing we need."""
    with _fds_to(os.devnull, mode=os.O_WRONLY):
        yield


def _stderr_is_fd2() -> bool:
    try:
        return sys.stderr is not None and sys.stderr.fileno() == 2
    except (AttributeError, OSError, ValueError):
        return False


@contextlib.contextmanager
def _fds_to(path: str | os.PathLike[str], mode: int) -> Iterator[None]:
    """Point fds 1 and 2 at ``path``; the rich console keeps writing to the terminal's stderr."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    _fflush_all()
    target = os.open(path, mode, 0o644)
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    redirect_console = _stderr_is_fd2()
    term = None
    prev_file = getattr(con.console, "_file", None)
    try:
        if redirect_console:
            term = open(os.dup(saved[2]), "w", buffering=1, encoding="utf-8", errors="replace")  # noqa: SIM115
            con.console.file = term
        for fd in (1, 2):
            os.dup2(target, fd)
        yield
    finally:
        _fflush_all()
        for fd in (1, 2):
            os.dup2(saved[fd], fd)
            os.close(saved[fd])
        os.close(target)
        if redirect_console:
            con.console.file = prev_file  # None restores rich's "whatever sys.stderr is now"
            if term is not None:
                term.close()


@contextlib.contextmanager
def colmap_output_to(log_path: Path) -> Iterator[None]:
    """Route all of COLMAP's output (glog, std::cout/cerr) to ``log_path`` (truncated) for the block."""
    import pycolmap

    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    glog = pycolmap.logging
    flags = ("logtostderr", "alsologtostderr", "colorlogtostderr", "stderrthreshold", "minloglevel")
    saved = {}
    for name in flags:
        with contextlib.suppress(Exception):
            saved[name] = getattr(glog, name)
    try:
        glog.logtostderr = True  # glog writes only to stderr (= the log file), never to files of its own
        glog.colorlogtostderr = False
        glog.minloglevel = 0
        with _fds_to(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC):
            yield
    finally:
        for name, value in saved.items():
            with contextlib.suppress(Exception):
                setattr(glog, name, value)


class LogProgress:
    """Tails the COLMAP log and turns known lines into progress updates of the current stage."""

    def __init__(self, log_path: Path, progress: Any) -> None:
        self._path = Path(log_path)
        self._progress = progress
        self._lock = threading.Lock()
        self._stage: tuple[int, re.Pattern[str], Callable[[re.Match[str]], tuple[float, float | None]]] | None
        self._stage = None
        self._count = 0
        self._pos = 0
        self._partial = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="colmap-log-progress", daemon=True)

    def __enter__(self) -> LogProgress:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def watch(
        self, task_id: int, pattern: str, parse: Callable[[re.Match[str]], tuple[float, float | None]]
    ) -> None:
        with self._lock:
            self._stage = (task_id, re.compile(pattern), parse)
            self._count = 0

    def unwatch(self) -> None:
        self.poll()
        with self._lock:
            self._stage = None

    def count(self) -> int:
        with self._lock:
            self._count += 1
            return self._count

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self.poll()
        self.poll()

    def poll(self) -> None:
        with self._lock:
            try:
                with open(self._path, encoding="utf-8", errors="replace") as f:
                    f.seek(self._pos)
                    chunk = f.read()
                    self._pos = f.tell()
            except OSError:
                return
            text = self._partial + chunk
            lines = text.split("\n")
            self._partial = lines.pop()
            stage = self._stage
        if stage is None:
            return
        task_id, pattern, parse = stage
        for line in lines:
            m = pattern.search(line)
            if m:
                completed, total = parse(m)
                if total is not None:
                    self._progress.update(task_id, completed=completed, total=total)
                else:
                    self._progress.update(task_id, completed=completed)


LOW_DISK_BYTES = 64 * 2**20  # below this much free space a COLMAP failure is reported as a full disk


def first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[-1].strip() if text else type(exc).__name__


@contextlib.contextmanager
def colmap_call(what: str, log_path: Path) -> Iterator[None]:
    """Turn pycolmap's exceptions into a one-line :class:`PipelineError` that points at the log."""
    try:
        yield
    except (InputError, PipelineError):
        raise
    except Exception as exc:
        # COLMAP reports a full disk as "std::bad_alloc", "No registered database factory" and the
        # like: say what happened when the workspace's file system is (nearly) full
        try:
            free = shutil.disk_usage(Path(log_path).parent).free
        except OSError:
            free = None
        if free is not None and free < LOW_DISK_BYTES:
            raise PipelineError(
                f"{what} failed: the disk holding {Path(log_path).parent} is full ({free / 2**20:.0f} MiB "
                f"free); free space or choose another -w, then rerun (COLMAP said: {first_line(exc)})"
            ) from exc
        raise PipelineError(f"{what} failed: {first_line(exc)} (COLMAP log: {log_path})") from exc


# ------------------------------------------------------------------------------------------------
# The step
# ------------------------------------------------------------------------------------------------
def block_progress(m: re.Match[str]) -> tuple[float, float | None]:
    i, n, j, k = (int(g) for g in m.groups())
    return (i - 1) * k + (j - 1), n * k


def indexed_progress(m: re.Match[str]) -> tuple[float, float | None]:
    return int(m.group(1)) - 1, int(m.group(2))


def done_progress(m: re.Match[str]) -> tuple[float, float | None]:
    return int(m.group(1)), int(m.group(2))
