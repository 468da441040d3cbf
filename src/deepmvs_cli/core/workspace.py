"""The workspace: the one module that knows where every file lives, and how files are written.

Layout (COLMAP-compatible, so COLMAP, pycolmap and OpenMVS tools can read it)::

    WS/database.db                    pycolmap feature database
    WS/sparse/                        undistorted PINHOLE model (cameras/images/points3D .bin)
    WS/images/                        undistorted images, same names as in the model
    WS/views.json                     neighbours + disparity range per image (select)
    WS/sweep/<image name>.npz         optional stored plane-sweep volumes (sweep)
    WS/probs/<image name>.npz         per-plane log-probabilities (infer)
    WS/depth/<image name>.npz + .png  final disparity maps and a colour preview (refine / depth)
    WS/fused.ply                      default fusion output
    WS/logs/<step>.json               resolved options, versions, timings of each run

Every file is written under a temporary name in the same folder and renamed into place
(:func:`atomic_path`), so a killed run never leaves a half-written file that a later step would read.
A writer never follows a symbolic link inside a workspace it holds the lock of (:func:`refuse_links`):
a workspace received from someone else cannot make deepmvs write or delete files elsewhere.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import stat
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import WorkspaceError

if TYPE_CHECKING:  # numpy is imported where it is used: the CLI imports this module for --help
    import numpy as np

DEFAULT_WORKSPACE = "deepmvs-ws"
TMP_MARK = ".tmp-"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_WRITING: set[str] = set()  # absolute (unresolved) roots of the workspaces whose lock this process holds


def _link_below(path: Path) -> tuple[Path, Path] | None:
    """(the first symlink, the workspace root) among the folders from a workspace this process writes
    down to ``path`` (``path`` included), else None (also for paths outside every such workspace)."""
    a = Path(os.path.abspath(path))
    for root in _WRITING:
        r = Path(root)
        try:
            rel = a.relative_to(r)
        except ValueError:
            continue
        p = r
        for part in rel.parts:
            p = p / part
            if p.is_symlink():
                return p, r
    return None


def refuse_links(path: Path) -> None:
    """WorkspaceError when ``path`` or a folder above it, inside a workspace this process holds the
    lock of, is a symbolic link: writing through it could replace or delete a file outside."""
    hit = _link_below(path)
    if hit is not None:
        link, root = hit
        raise WorkspaceError(
            f"{link} is a symbolic link: deepmvs does not write through links inside the workspace {root} "
            "(it could change files outside it); replace it with a real folder or file"
        )


@contextlib.contextmanager
def atomic_path(path: Path, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    ``suffix`` keeps a file extension on the temporary name for writers that look at it
    (open3d picks the format from the extension). Refuses a folder that is a symbolic link inside
    a locked workspace (:func:`refuse_links`).
    """
    path = Path(path)
    refuse_links(path.parent)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(prefix=TMP_MARK + path.name + ".", suffix=suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600: honour the user's umask
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a fresh temporary folder beside ``path``; on success it replaces ``path`` (an existing
    folder is moved aside first and deleted only after the swap), on failure it is removed."""
    import shutil

    path = Path(path)
    refuse_links(path.parent)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=TMP_MARK + path.name + ".", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700: honour the user's umask
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=TMP_MARK + path.name + ".old.", dir=path.parent))
            os.replace(path, old / path.name)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def safe_name(name: str) -> str:
    """``name`` if it is a relative POSIX path with no empty, "." or ".." part (an image name as COLMAP
    stores it); else WorkspaceError: such a name would lead outside the workspace folders."""
    parts = str(name).replace("\\", "/").split("/")
    if not name or str(name).startswith("/") or any(p in ("", ".", "..") for p in parts) or ":" in parts[0]:
        raise WorkspaceError(
            f"image name {name!r} in the workspace model is not a plain relative path (it would lead outside "
            "the workspace); rename the image or rebuild the model with `deepmvs sfm`"
        )
    return str(name)


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically; flushed to disk before the rename (a failed write raises, so nothing
    short is ever renamed into place)."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(obj, indent=2, default=_json_default) + "\n")
        f.flush()
        os.fsync(f.fileno())


def write_npz(path: Path, compress: bool = True, **arrays: np.ndarray) -> None:
    """Write an .npz atomically (``np.savez`` would append '.npz' to a name without it), flushed to
    disk before the rename."""
    import numpy as np

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)
        f.flush()
        os.fsync(f.fileno())


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def versions() -> dict[str, str]:
    """Versions of the libraries a result depends on (for the step logs)."""
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for mod in ("deepmvs_cli", "numpy", "torch", "pycolmap", "open3d", "cv2"):
        m = sys.modules.get(mod)
        if m is not None:
            out[mod] = str(getattr(m, "__version__", "?"))
    return out


LOCK_NAME = ".deepmvs.lock"
_HELD: set[str] = set()  # resolved lock paths this process holds: the lock is re-entrant


@contextlib.contextmanager
def workspace_lock(root: Path, step: str, create: bool = True, shared: bool = False) -> Iterator[None]:
    """Exclusive advisory lock (``flock``) on ``root/.deepmvs.lock`` while ``step`` writes the workspace.

    A second deepmvs writing the same workspace (two ``depth --all`` with different options, ``fuse``
    while ``depth`` runs) gets one clear error naming the holder instead of mixing results. Re-entrant
    in one process (``run`` chains the steps); the lock dies with its process (kill -9 included), so
    it never needs cleaning. Where ``fcntl`` is missing (Windows) no lock is taken, nor where ``root``
    does not exist and ``create`` is false (the step then reports the missing workspace itself).

    ``shared``: the parts of a job array (``depth --shard I/N``) write disjoint maps, so they share the
    lock with each other, and still exclude every other writer (and are excluded by them).
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    root = Path(root)
    made = not root.exists()
    if made and not create:
        yield
        return
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_NAME
    key = str(path.resolve())
    if key in _HELD:  # an outer step of this process holds it (and releases it)
        yield
        return
    refuse_links(root)  # a held workspace above (sfm's scratch) must not lead elsewhere either
    try:  # never through a link: a crafted WS/.deepmvs.lock -> ~/file would be overwritten
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o666 & ~_umask())
    except OSError as exc:
        if not path.is_symlink():
            raise
        raise WorkspaceError(
            f"{path} is a symbolic link: deepmvs does not write through it (it could overwrite the file it "
            "points to); delete the link and rerun"
        ) from exc
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise WorkspaceError(f"{path} is not a regular file; delete it and rerun")
    try:
        fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except OSError:
        try:
            holder = os.read(fd, 200).decode("utf-8", "replace").strip() or "another process"
        finally:
            os.close(fd)
        raise WorkspaceError(
            f"{root} is in use ({holder}); wait for it to finish or use another workspace"
        ) from None
    try:  # the note a refused writer shows; job-array parts share one (no pid: any of them may end first)
        note = (
            f"deepmvs job-array parts running {step}"
            if shared
            else f"deepmvs pid {os.getpid()} running {step}"
        )
        os.ftruncate(fd, 0)
        os.write(fd, note.encode())
    except OSError:
        pass  # the lock holds even if its note cannot be written (full disk)
    _HELD.add(key)
    _WRITING.add(os.path.abspath(root))
    try:
        if not shared:  # another part may be writing its temporary files right now
            clean_stale(root)
        yield
    finally:
        _HELD.discard(key)
        _WRITING.discard(os.path.abspath(root))
        if made and {p.name for p in root.iterdir()} <= {LOCK_NAME}:  # the step left nothing: no folder
            path.unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                root.rmdir()
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def clean_stale(root: Path, min_age: float = 120.0) -> list[Path]:
    """Remove what killed writers left behind: temporary files and folders of :func:`atomic_path` /
    :func:`atomic_dir` (``.tmp-*``, two levels deep) and ``scratch/sfm-*`` work folders, untouched for
    ``min_age`` seconds. Only called under the workspace lock, when no other writer can own them (the
    age spares a temporary file that a reader such as ``report`` is writing right now). Returns what
    was removed."""
    import shutil

    gone: list[Path] = []
    candidates = [*root.glob(TMP_MARK + "*"), *root.glob("*/" + TMP_MARK + "*"), *root.glob("scratch/sfm-*")]
    now = time.time()
    for p in candidates:
        if p.parent != root and p.parent.is_symlink():  # WS/depth -> elsewhere: not ours to delete
            continue
        try:
            if now - p.lstat().st_mtime < min_age:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            gone.append(p)
        except OSError:
            continue
    return gone


def locked(step: str, create: bool = False):  # noqa: ANN201 - decorator
    """Decorator: run a stage function under :func:`workspace_lock` of its :class:`Workspace` argument
    (``create``: the step makes the workspace folder, as ``sfm`` does); shared when its options name a
    ``shard``."""
    import functools

    def wrap(fn):  # noqa: ANN001, ANN202
        @functools.wraps(fn)
        def inner(*args: Any, **kwargs: Any) -> Any:
            ws = next((a for a in (*args, *kwargs.values()) if isinstance(a, Workspace)), None)
            if ws is None:
                return fn(*args, **kwargs)
            shared = any(getattr(a, "shard", None) for a in (*args, *kwargs.values()))  # job-array parts
            with workspace_lock(ws.root, step, create, shared=shared):
                return fn(*args, **kwargs)

        return inner

    return wrap


class Workspace:
    """Paths of one workspace folder. Nothing else in the package joins workspace paths."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"Workspace({str(self.root)!r})"

    # --- fixed paths -------------------------------------------------------------------------
    @property
    def database_path(self) -> Path:
        return self.root / "database.db"

    @property
    def sparse_dir(self) -> Path:
        return self.root / "sparse"

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def views_path(self) -> Path:
        return self.root / "views.json"

    @property
    def sweep_dir(self) -> Path:
        return self.root / "sweep"

    @property
    def probs_dir(self) -> Path:
        return self.root / "probs"

    @property
    def depth_dir(self) -> Path:
        return self.root / "depth"

    @property
    def fused_path(self) -> Path:
        return self.root / "fused.ply"

    @property
    def logs_dir(self) -> Path:
        return self.root / "logs"

    @property
    def scratch_dir(self) -> Path:
        """Intermediate SfM outputs (raw model before undistortion)."""
        return self.root / "scratch"

    # --- per-image paths (the full image name, so extensions and subfolders never collide) ---
    # Image names come from workspace files (the COLMAP model, views.json): each is checked to be a
    # relative path without "..", so a crafted model cannot make a step read or write outside.
    def image_path(self, name: str) -> Path:
        return self.images_dir / safe_name(name)

    def sweep_path(self, name: str) -> Path:
        return self.sweep_dir / f"{safe_name(name)}.npz"

    def probs_path(self, name: str) -> Path:
        return self.probs_dir / f"{safe_name(name)}.npz"

    def depth_path(self, name: str) -> Path:
        return self.depth_dir / f"{safe_name(name)}.npz"

    def depth_preview_path(self, name: str) -> Path:
        return self.depth_dir / f"{safe_name(name)}.png"

    def log_path(self, step: str) -> Path:
        return self.logs_dir / f"{step}.json"

    def colmap_log_path(self, step: str) -> Path:
        return self.logs_dir / f"{step}.colmap.log"

    def depth_names(self) -> list[str]:
        """Image names that have a finished depth map, sorted."""
        if not self.depth_dir.is_dir():
            return []
        out = []
        for p in self.depth_dir.rglob("*.npz"):
            if p.name.startswith(TMP_MARK):
                continue
            out.append(p.relative_to(self.depth_dir).as_posix()[: -len(".npz")])
        return sorted(out)

    # --- checks ------------------------------------------------------------------------------
    def require_exists(self) -> None:
        if not self.root.is_dir():
            raise WorkspaceError(
                f"workspace {self.root} does not exist: run `deepmvs sfm IMAGES -w {self.root}` first "
                "(or pass -w to point at an existing workspace)"
            )

    def require_workspace(self) -> None:
        """The folder exists and holds something a deepmvs step wrote (a model, views.json, depth maps
        or step logs): commands that write reports into a workspace refuse any other folder."""
        self.require_exists()
        marks = (self.sparse_dir, self.views_path, self.depth_dir, self.logs_dir, self.database_path)
        if not any(p.exists() for p in marks):
            raise WorkspaceError(
                f"{self.root} is not a deepmvs workspace (no sparse/, views.json, depth/ or logs/): "
                "pass the -w folder that `deepmvs sfm` created"
            )

    def has_model(self) -> bool:
        return is_colmap_model(self.sparse_dir)

    def require_model(self) -> None:
        self.require_exists()
        if not self.has_model():
            raise WorkspaceError(
                f"no sparse model in {self.sparse_dir}: run `deepmvs sfm IMAGES -w {self.root}` first"
            )

    def require_views(self) -> None:
        self.require_model()
        if not self.views_path.is_file():
            raise WorkspaceError(f"{self.views_path} is missing: run `deepmvs select -w {self.root}` first")

    # --- logs --------------------------------------------------------------------------------
    def write_log(self, step: str, options: dict[str, Any], timings: dict[str, float], **extra: Any) -> Path:
        """Record the resolved options, library versions and timings of a step run."""
        path = self.log_path(step)
        write_json(
            path,
            {
                "step": step,
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "options": options,
                "timings_s": timings,
                "versions": versions(),
                **extra,
            },
        )
        return path

    # --- exports, imports and meshes (io/export.py, io/pose_import.py, fusion/mesh.py) ----------------
    # COLMAP's dense workspace is the workspace root itself: images/, sparse/, stereo/.
    @property
    def stereo_dir(self) -> Path:
        return self.root / "stereo"

    def colmap_depth_map_path(self, name: str, input_type: str = "geometric") -> Path:
        return self.stereo_dir / "depth_maps" / f"{name}.{input_type}.bin"

    def colmap_normal_map_path(self, name: str, input_type: str = "geometric") -> Path:
        return self.stereo_dir / "normal_maps" / f"{name}.{input_type}.bin"

    @property
    def colmap_fusion_cfg_path(self) -> Path:
        return self.stereo_dir / "fusion.cfg"

    @property
    def colmap_patch_match_cfg_path(self) -> Path:
        return self.stereo_dir / "patch-match.cfg"

    @property
    def colmap_fusion_scratch_dir(self) -> Path:
        """COLMAP dense workspace for ``pycolmap.stereo_fusion``; its sparse model encodes our view graph."""
        return self.scratch_dir / "colmap_fusion"

    @property
    def export_dir(self) -> Path:
        return self.root / "export"

    def export_format_dir(self, fmt: str) -> Path:
        """``export/<fmt>/``: per-image files of the plain formats (pfm, png16, npy) and the mvsnet tree."""
        return self.export_dir / fmt

    def export_file(self, fmt: str, name: str, suffix: str) -> Path:
        """``export/<fmt>/<image name><suffix>``, e.g. ``export/pfm/IMG_1.jpg.depth.pfm``."""
        return self.export_format_dir(fmt) / f"{safe_name(name)}{suffix}"

    def contains(self, path: str | os.PathLike[str]) -> bool:
        """Whether ``path`` (resolved, symlinks followed) lies inside the workspace root."""
        try:
            Path(path).resolve().relative_to(self.root.resolve())
        except ValueError:
            return False
        return True

    def mvsnet_cam_path(self, index: int) -> Path:
        return self.export_format_dir("mvsnet") / "cams" / f"{index:08d}_cam.txt"

    def mvsnet_image_path(self, index: int) -> Path:
        return self.export_format_dir("mvsnet") / "images" / f"{index:08d}.jpg"

    @property
    def mvsnet_pair_path(self) -> Path:
        return self.export_format_dir("mvsnet") / "pair.txt"

    @property
    def mvsnet_names_path(self) -> Path:
        """``index name`` per line: which workspace image each MVSNet index is."""
        return self.export_format_dir("mvsnet") / "image_names.txt"

    @property
    def mesh_path(self) -> Path:
        return self.root / "mesh.ply"

    @property
    def pose_check_features_dir(self) -> Path:
        """SIFT features of the images ``depth --pose-check`` compared (``sift-*.npz``, named by the
        pixels' hash): computed once for all the processes of a run and for later runs."""
        return self.scratch_dir / "pose_check"

    @property
    def imported_poses_dir(self) -> Path:
        """COLMAP model converted from MVSNet cams / transforms.json for ``--known-poses``."""
        return self.scratch_dir / "known_poses"

    # --- report (report.py, `deepmvs report`) ----------------------------------------------------
    @property
    def report_dir(self) -> Path:
        return self.root / "report"

    @property
    def report_index_path(self) -> Path:
        return self.report_dir / "index.html"

    def report_asset_path(self, name: str) -> Path:
        """``report/assets/<name>``: the thumbnails and plots ``index.html`` links to (relative links)."""
        return self.report_dir / "assets" / name

    def log_steps(self) -> list[str]:
        """Steps that have a finished log ``logs/<step>.json``, sorted by name."""
        if not self.logs_dir.is_dir():
            return []
        return sorted(p.stem for p in self.logs_dir.glob("*.json") if not p.name.startswith(TMP_MARK))


def is_colmap_model(path: Path) -> bool:
    """The one test of a COLMAP model folder: a folder with ``images.bin`` or ``images.txt``."""
    path = Path(path)
    return path.is_dir() and any((path / f"images.{e}").is_file() for e in ("bin", "txt"))
