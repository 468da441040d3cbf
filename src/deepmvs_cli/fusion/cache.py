"""The fusion's depth-map cache: which maps a workspace holds (``scan_depth_maps``) and an LRU of loaded maps
(``MapCache``) bounded in bytes."""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..core.errors import WorkspaceError
from ..core.workspace import Workspace
from ..io.depthmap import CAM_FROM_WORLD, IMAGE_ID, IMAGE_NAME, DepthMap, map_names, read_arrays, read_meta


@dataclass(frozen=True)
class MapEntry:
    """What fusion knows of a stored map before reading its pixels."""

    image_id: int
    name: str
    center: np.ndarray  # camera centre (world)


def scan_depth_maps(ws: Workspace) -> list[MapEntry]:
    """Every finished depth map of the model's images (id, name, camera centre; its pixels are not
    read), each checked to hold its own image's map, sorted by image name."""
    names = map_names(ws)
    if not names:
        raise WorkspaceError(f"no depth maps in {ws.depth_dir}: run `deepmvs depth --all -w {ws.root}` first")
    out = []
    for name in names:
        path = ws.depth_path(name)
        arrays = read_arrays(path, (IMAGE_ID, IMAGE_NAME, CAM_FROM_WORLD))
        try:
            pose = np.asarray(arrays[CAM_FROM_WORLD], np.float64).reshape(3, 4)
            image_id = int(arrays[IMAGE_ID])
            if str(arrays[IMAGE_NAME]) != name:
                raise ValueError("another image's map")
        except (KeyError, ValueError, TypeError):
            DepthMap.load(path, name=name)  # raises the checked error naming the file and the fix
            raise
        out.append(MapEntry(image_id, name, -pose[:, :3].T @ pose[:, 3]))
    return out


class MapCache:
    """Depth maps by image id, read on demand and kept least-recently-used while they fit in
    ``capacity`` bytes (the last one read is always kept). An entry is (the map without its confidence,
    its valid mask: finite depth and confidence >= ``min_confidence``); with ``disparity="unrefined"``
    the map's disparity is its ``disparity_unrefined`` where it has one (``fuse --disparity``)."""

    def __init__(
        self,
        ws: Workspace,
        names: dict[int, str],
        min_confidence: float,
        capacity: float,
        disparity: str = "refined",
    ) -> None:
        self._ws, self._names, self._min_confidence = ws, names, min_confidence
        self._unrefined = disparity == "unrefined"
        self.capacity = capacity
        self._held: OrderedDict[int, tuple[DepthMap, np.ndarray]] = OrderedDict()
        self.bytes = 0
        self.loads = 0
        self.peak_entries = 0

    @staticmethod
    def entry_bytes(entry: tuple[DepthMap, np.ndarray]) -> int:
        return entry[0].disparity.nbytes + entry[1].nbytes

    def __len__(self) -> int:
        return len(self._held)

    def swept(self, image_id: int) -> dict[str, np.ndarray]:
        """The neighbours the view's map was swept against with a corrected pose (``depth
        --pose-check``): name -> that ``cam_from_world`` (3, 4). Read from the map's meta each time
        (a few hundred bytes; once per view in the fusion loop)."""
        from ..mvs.posecheck import swept_poses

        return swept_poses(read_meta(self._ws.depth_path(self._names[image_id])).get("pose_check", {}))

    def get(self, image_id: int) -> tuple[DepthMap, np.ndarray]:
        hit = self._held.get(image_id)
        if hit is not None:
            self._held.move_to_end(image_id)
            return hit
        # the evidence's own answer where the map has it (maps made with a CRF), with --disparity unrefined
        dm = DepthMap.load(self._ws.depth_path(self._names[image_id]), self._unrefined)
        valid = (dm.disparity > 0) & (dm.confidence >= self._min_confidence)
        entry = (DepthMap(dm.image_id, dm.name, dm.disparity, _NO_CONFIDENCE, dm.camera), valid)
        self.loads += 1
        size = self.entry_bytes(entry)
        while self._held and self.bytes + size > self.capacity:
            self.bytes -= self.entry_bytes(self._held.popitem(last=False)[1])
        self._held[image_id] = entry
        self.bytes += size
        self.peak_entries = max(self.peak_entries, len(self._held))
        return entry


_NO_CONFIDENCE = np.ones((0, 0), np.float32)
