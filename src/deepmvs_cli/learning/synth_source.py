"""The built-in synthetic training source: sequences rendered from random scenes
(:func:`deepmvs_cli.evaluation.synthetic.make_scene`) with photographic or procedural textures."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..core.camera import Camera
from ..core.errors import InputError
from ..core.images import try_read_rgb
from .sampling import TRAIN_IMAGE_EXTENSIONS, Frame, FrameSequence, Source, depth_to_disparity


@dataclass(frozen=True)
class SynthOptions:
    """The streaming synthetic generator (:func:`evaluation.synthetic.make_scene` plus re-renders)."""

    size: tuple[int, int] = (240, 320)  # (H, W) rendered
    views: tuple[int, int] = (4, 8)  # views on the scene's camera arc
    extra_views: tuple[int, int] = (2, 5)  # extra views from jittered poses (forward motion, zoom ...)
    spread_deg: tuple[float, float] = (4.0, 60.0)  # total angular spread of the arc
    jitter: float = 0.12  # max translation of an extra view, as a fraction of the median depth
    rotate_deg: float = 6.0  # max rotation of an extra view
    zoom: tuple[float, float] = (0.8, 1.25)  # focal length factor of an extra view
    room_prob: float = 0.35
    photo_prob: float = 0.6  # photographic texture mosaic instead of the procedural tile
    mix_prob: float = 0.3  # of those: blended with the procedural tile
    pattern_prob: float = 0.15  # per mosaic cell: a repetitive grating / checker instead of a photo
    low_contrast_prob: float = 0.15  # weak texture: contrast x 0.15 .. 0.5
    plain_prob: float = 0.0  # per object: untextured (smooth shading only), like a white wall or a table top
    supersample: int = 2
    reuse: int = 4  # consecutive batches cut from one scene (per loader worker)
    textures: str | None = None  # a folder of the user's photos, added to scikit-image's samples


# --- synthetic ------------------------------------------------------------------------------------
_PHOTO_CACHE: dict[str, list[np.ndarray]] = {}


_SKIP_PHOTOS = {"page.png"}  # libpng warns about its colour profile on every read


def photo_textures(folder: str | None = None, max_side: int = 1024) -> list[np.ndarray]:
    """RGB uint8 photographs for textures: the sample images shipped in scikit-image's
    ``skimage/data`` (read directly with OpenCV; not imported) plus every image in ``folder``."""
    key = str(folder)
    if key in _PHOTO_CACHE:
        return _PHOTO_CACHE[key]
    paths: list[Path] = []
    import importlib.util

    spec = importlib.util.find_spec("skimage")
    if spec is not None and spec.origin:
        d = Path(spec.origin).parent / "data"
        if d.is_dir():
            paths += sorted(p for p in d.iterdir() if p.suffix.lower() in (".png", ".jpg"))
    if folder:
        f = Path(folder)
        if not f.is_dir():
            raise InputError(f"--textures {folder}: not a folder")
        paths += sorted(p for p in f.rglob("*") if p.suffix.lower() in TRAIN_IMAGE_EXTENSIONS)
    out = []
    for p in paths:
        if p.parent.name == "data" and p.name in _SKIP_PHOTOS:
            continue
        img = try_read_rgb(p)
        if img is None or min(img.shape[:2]) < 64:
            continue
        s = max_side / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        if float(img.std()) < 8.0:  # nearly flat images teach nothing
            continue
        out.append(img)
    _PHOTO_CACHE[key] = out
    return out


def _pattern(rng: np.random.Generator, n: int) -> np.ndarray:
    """A repetitive (n, n, 3) uint8 grating or checkerboard in two random colours."""
    v, u = np.mgrid[0:n, 0:n].astype(np.float32)
    a = rng.uniform(0, np.pi)
    period = rng.uniform(6, 60)
    if rng.random() < 0.5:
        s = np.sin((u * np.cos(a) + v * np.sin(a)) * (2 * np.pi / period)) > 0
    else:
        s = (np.floor(u / period) + np.floor(v / period)) % 2 > 0
    c0, c1 = rng.integers(0, 256, 3), rng.integers(0, 256, 3)
    return np.where(s[..., None], c0, c1).astype(np.uint8)


def texture_tile(
    rng: np.random.Generator, procedural: np.ndarray, photos: list[np.ndarray], opt: SynthOptions
) -> np.ndarray:
    """A texture tile like the renderer's (square uint8 RGB, periodic by wrap-around): the procedural
    tile, or a mosaic of random photo crops (some cells repetitive patterns), possibly blended with the
    procedural tile, possibly with a weak contrast."""
    size = procedural.shape[0]
    tile = procedural
    if photos and rng.random() < opt.photo_prob:
        g = int(rng.choice([1, 2, 4], p=[0.2, 0.5, 0.3]))
        cell = size // g
        mosaic = np.empty((g * cell, g * cell, 3), np.uint8)
        for i in range(g):
            for j in range(g):
                if rng.random() < opt.pattern_prob:
                    patch = _pattern(rng, cell)
                else:
                    p = photos[int(rng.integers(len(photos)))]
                    side = int(min(p.shape[:2]) * rng.uniform(0.35, 1.0))
                    y, x = (
                        int(rng.integers(0, p.shape[0] - side + 1)),
                        int(rng.integers(0, p.shape[1] - side + 1)),
                    )
                    patch = np.rot90(p[y : y + side, x : x + side], int(rng.integers(4)))
                    if rng.random() < 0.5:
                        patch = patch[:, ::-1]
                    patch = cv2.resize(
                        np.ascontiguousarray(patch), (cell, cell), interpolation=cv2.INTER_LINEAR
                    )
                mosaic[i * cell : (i + 1) * cell, j * cell : (j + 1) * cell] = patch
        if mosaic.shape[0] != size:
            mosaic = cv2.resize(mosaic, (size, size), interpolation=cv2.INTER_LINEAR)
        if rng.random() < opt.mix_prob:
            a = float(rng.uniform(0.3, 0.7))
            mosaic = cv2.addWeighted(mosaic, a, procedural, 1.0 - a, 0.0)
        tile = mosaic
    if rng.random() < opt.low_contrast_prob:
        c = float(rng.uniform(0.15, 0.5))
        m = tile.reshape(-1, 3).mean(0)
        tile = np.clip(m + (tile.astype(np.float32) - m) * c, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(tile)


def _small_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rng.uniform(0, max_deg))
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * Kx + (1 - np.cos(ang)) * Kx @ Kx


def synth_sequence(
    scene_seed: int, opt: SynthOptions, photos: list[np.ndarray] | None = None
) -> FrameSequence:
    """A synthetic sequence: :func:`make_scene` (its camera arc, rendered tiny only to get the
    cameras and depths), a texture swapped in (:func:`texture_tile`), extra cameras jittered from the
    arc (sideways, forward / backward, rotation, zoom); frames are rendered lazily at ``opt.size``.
    Sky is depth 0 in the renderer, i.e. valid disparity 0."""
    from ..evaluation.synthetic import make_scene

    rng = np.random.default_rng([scene_seed, 7])
    kind = "room" if rng.random() < opt.room_prob else "outdoor"
    H, W = opt.size
    n_arc = int(rng.integers(opt.views[0], opt.views[1] + 1))
    sw = 32
    sh = max(8, int(round(sw * H / W)))
    scene = make_scene(
        seed=int(scene_seed),
        num_views=n_arc,
        width=sw,
        height=sh,
        kind=kind,
        baseline=float(rng.uniform(*opt.spread_deg)),
        supersample=1,
    )
    ren = scene.renderer
    ren.supersample = int(opt.supersample)
    ren.tile = texture_tile(
        rng, ren.tile, photos if photos is not None else photo_textures(opt.textures), opt
    )
    if opt.plain_prob > 0:
        # textureless surfaces at finite depth, so that "no texture" does not mean "sky"; a separate
        # stream keeps every other draw of the scene unchanged
        prng = np.random.default_rng([scene_seed, 11])
        n = len(ren.textured) - 1  # the last entry is the sky
        ren.textured[:n] &= prng.random(n) >= opt.plain_prob
    cams = [v.camera.resized(W, H) for v in scene.views]
    for _ in range(int(rng.integers(opt.extra_views[0], opt.extra_views[1] + 1))):
        b = int(rng.integers(n_arc))
        base, dsmall = cams[b], scene.views[b].depth
        pos = dsmall[dsmall > 0]
        med = float(np.median(pos)) if len(pos) else 5.0
        near = float(np.quantile(pos, 0.05)) if len(pos) else med
        R = base.R
        side = med * opt.jitter * (rng.uniform(-1, 1) * R[0] + 0.5 * rng.uniform(-1, 1) * R[1])
        reach = 2.0 * opt.jitter * med  # forward never closer than 70 % of the near depth
        move = side + R[2] * rng.uniform(-reach, min(reach, 0.3 * near))
        Rn = _small_rotation(rng, opt.rotate_deg) @ R
        C = base.center + move
        K = base.K.copy()
        z = rng.uniform(*opt.zoom)
        K[0, 0] *= z
        K[1, 1] *= z
        cams.append(Camera(K, np.concatenate([Rn, (-Rn @ C)[:, None]], axis=1), W, H))

    def load(k: int) -> Frame:
        img, depth = ren.render(cams[k])
        disp, valid = depth_to_disparity(depth, zero_is_sky=True)
        return Frame(img, cams[k], disp, valid)

    return FrameSequence(f"synth:{kind}:{scene_seed}", cams, load, max_cached=len(cams))


class SynthSource(Source):
    """The procedural generator, streaming: one new scene per block of batches (scene seeds < 2**31,
    derived from the stream seed and the block; validation uses :data:`VAL_SEED_BASE` + i)."""

    name = "synth"
    cache_size = 2

    def __init__(self, options: SynthOptions = SynthOptions(), seed: int = 0) -> None:
        self.options = options
        self.seed = int(seed)

    def key(self, block: int, rng: np.random.Generator, attempt: int = 0) -> Any:
        return int(np.random.SeedSequence([self.seed, block, 11, attempt]).generate_state(1)[0] >> 1)

    def sequence(self, key: Any) -> FrameSequence:
        return synth_sequence(int(key), self.options)
