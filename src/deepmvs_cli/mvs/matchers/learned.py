"""The DeepMVS network in the matcher slot: ``DeepMVSMatcher(sweep) -> (D, H, W) log-probabilities``.

Inference (REFERENCE section 4):

``lite`` (default model)
    Fully convolutional: runs once on the whole reference; neighbours are processed one at a time with a
    running max of their aggregated features (memory independent of N). Needs the neighbour images
    (an on-the-fly sweep): a stored sweep volume (``deepmvs sweep``) holds warped RGB, not the images the
    lite model extracts features from, and is refused with an InputError.

``paper`` / ``paper-stage1``, ``mode="tiled"`` (the authors' procedure)
    128 x 128 reference tiles with stride 64 (tile starts k * 64, the last one flush with the image
    border); each tile keeps the central 64 x 64 of its logits (tiles on the image border keep up to the
    border). Per tile, neighbours are run one at a time with a running max; a neighbour whose warped
    tile is entirely invalid (all zero) is skipped; a tile no neighbour sees gets zero logits (uniform).
    VGG-19 runs once on the whole reference; its maps are cropped per tile at offset // 2^level.

``paper``, ``mode="full"`` (faster)
    Patch matching (``layer_0`` / ``layer_1``, 89 % of the compute) runs once per neighbour on the whole
    image instead of on overlapping tiles (4x less work); the U-Net, the max over neighbours and
    ``layer_3`` still run on the same tiles, so the result equals ``tiled`` except for the zero padding
    of the 5x5 matching convolutions at tile borders (8 pixels deep; the kept centres are 32 pixels
    away but the U-Net sees the whole tile, hence small differences).

Both paper modes keep only each tile's kept region plus the 2-pixel receptive margin of ``layer_3``
per neighbour max, which gives exactly the logits of running ``layer_3`` on the whole tile there.
Pixel convention: array-index (see :mod:`deepmvs_cli.mvs.sweep`).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from ...core.devices import resolve_device
from ...core.errors import InputError
from ...core.settings import DEFAULT_MODEL
from ...learning.backbones import MobileNetV2Stem
from ...learning.grids import translation_matrix
from ...learning.model_config import MODEL_PRESETS, VGG_INPUTS
from ...learning.network import DeepMVSNet
from ...learning.weights import load_vgg19, load_weights
from ..sweep import PlaneSweep, warp_stack
from .classical import upsample_planes

MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
MODES = ("tiled", "full")


def shipped_weights(preset: str = DEFAULT_MODEL) -> Path | None:
    """The weights shipped with the package for ``preset`` (``models/<preset>.safetensors`` or ``.pt``)."""
    for ext in (".pt", ".safetensors"):
        p = MODELS_DIR / f"{preset}{ext}"
        if p.is_file():
            return p
    return None


def _device(device: str | torch.device | None) -> torch.device | None:
    """None (the sweep's device, decided per call) or :func:`devices.resolve_device`."""
    return None if device is None else resolve_device(device)


def axis_tiles(length: int, tile: int, stride: int, multiple: int = 16) -> list[tuple[int, int, int, int]]:
    """Tiles along one axis: [(start, size, keep_lo, keep_hi)] in image coordinates (the authors' rule).

    Starts are k * stride, the last tile is flush with the end; tile i keeps [seam_{i-1}, seam_i) with
    seams at border + (i + 1) * stride, border = (tile - stride) / 2 (the first keeps from 0, the last
    up to ``length``). An axis shorter than ``tile`` uses the largest multiple of ``multiple`` that fits
    (stride halved accordingly).
    """
    if length < tile:
        tile = (length // multiple) * multiple
        if tile < multiple:
            raise InputError(f"the image side {length} is smaller than the network's minimum {multiple}")
        stride = tile // 2
    border = (tile - stride) // 2
    count = max(1, (length - 2 * border - 1) // stride + 1)
    starts = [k * stride for k in range(count - 1)] + [length - tile]
    seams = [border + (k + 1) * stride for k in range(count - 1)]
    lo = [0, *seams]
    hi = [*seams, length]
    return [(s, tile, a, b) for s, a, b in zip(starts, lo, hi, strict=True)]


class DeepMVSMatcher:
    """DeepMVS network inference for the matcher slot (see the module docstring).

    Args:
        model: a preset name ("residual", the default as on the command line; "lite", "lite2", "paper",
            "paper-stage1") or the PATH of a weights file (ours, which carries its config, a checkpoint
            of ``deepmvs train``, or the authors' ``DeepMVS_final.model``).
        weights: weights for a preset name (default: the shipped ``models/<preset>.*``, shipped for
            "residual" and "lite"; none are shipped for the paper presets).
        device: "cpu", "cuda", "auto" or None (= the sweep's device).
        mode: "full" (default) or "tiled" -- the paper presets' inference; the lite always runs whole-image.
        vgg_weights: torchvision VGG-19 file (paper stage 2; default: the torch hub cache).
        vgg_input: "imagenet" or "raw"; default: what the weights were trained with (config.vgg_input).
        tile, stride: paper tiling (128, 64); tile must be a multiple of 16.
        plane_chunk: planes per batch in patch matching (memory); None = automatic.
    """

    name = "deepmvs"

    def __init__(
        self,
        model: str | Path = DEFAULT_MODEL,
        weights: Path | str | None = None,
        device: str | torch.device | None = None,
        mode: str = "full",
        vgg_weights: Path | str | None = None,
        vgg_input: str | None = None,
        tile: int = 128,
        stride: int = 64,
        plane_chunk: int | None = None,
    ) -> None:
        if mode not in MODES:
            raise InputError(f"unknown DeepMVS inference mode {mode!r}; choose one of: {', '.join(MODES)}")
        if vgg_input is not None and vgg_input not in VGG_INPUTS:
            raise InputError(f"unknown VGG input mode {vgg_input!r}; choose one of: {', '.join(VGG_INPUTS)}")
        if tile % 16 or tile <= stride or stride <= 0 or (tile - stride) % 2:
            raise InputError(f"bad tiling {tile}/{stride}: tile a multiple of 16, 0 < stride < tile")
        self.mode, self.tile, self.stride, self.plane_chunk = mode, int(tile), int(stride), plane_chunk
        self.device = _device(device)
        self.net, self.meta = self._load(str(model), weights)
        if vgg_input is not None and vgg_input != self.net.config.vgg_input:
            self.net.config = replace(self.net.config, vgg_input=vgg_input)
        if self.net.config.uses_vgg:
            self.vgg_file = load_vgg19(self.net, vgg_weights)
        self.net.eval().requires_grad_(False)
        for stem in [m for m in self.net.modules() if isinstance(m, MobileNetV2Stem)]:
            stem.fold_batch_norm()  # inference only: 0.14 -> 0.067 s for a 486 x 864 reference, one core
        if self.net.config.arch == "residual" and mode != "full":
            raise InputError("the residual model runs on the whole image (no --mode tiled)")
        if self.device is not None:
            self.net.to(self.device)

    @staticmethod
    def _load(model: str, weights: Path | str | None) -> tuple[DeepMVSNet, dict[str, Any]]:
        if model in MODEL_PRESETS:
            if weights is None:
                weights = shipped_weights(model)
                if weights is None:
                    extra = {
                        "paper": " (e.g. the authors' DeepMVS_final.model)",
                        "paper-stage1": " (e.g. the authors' DeepMVS_final.model)",
                        "residual": " (e.g. the committed checkpoint training/checkpoints/residual.pt)",
                    }.get(model, "")
                    raise InputError(
                        f"no trained weights are shipped for the {model!r} DeepMVS model and none were "
                        "given: "
                        f"pass a weights file with --model PATH{extra} (it carries its configuration), "
                        "or train one with `deepmvs train`"
                    )
            net, meta = load_weights(weights)
            if (
                net.config.arch != MODEL_PRESETS[model].arch
                or net.config.aggregation != MODEL_PRESETS[model].aggregation
            ):
                raise InputError(
                    f"{weights}: these weights are for the {net.config.name!r} model, not {model!r}"
                )
            return net, meta
        p = Path(model).expanduser()
        if not p.is_file():
            raise InputError(
                f"DeepMVS model {model!r} is neither a preset ({', '.join(MODEL_PRESETS)}) nor an existing "
                "weights file"
            )
        if weights is not None:
            raise InputError("give either --model PATH or a preset with weights, not both")
        return load_weights(p)

    @property
    def config(self):  # noqa: ANN201 - ModelConfig
        return self.net.config

    @property
    def default_planes(self) -> int:
        """The plane count when ``--num-disparities`` is not given: the one the network was trained for
        (these networks take no other, see :meth:`logits`)."""
        return int(self.net.config.num_planes)

    # ------------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def __call__(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, H, W) float32 log_softmax of the logits, on the sweep's device."""
        logits = self.logits(sweep)
        return torch.log_softmax(logits.float(), dim=0).to(sweep.ref_image.device)

    @torch.no_grad()
    def logits(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, H, W) raw logits (on the compute device)."""
        cfg = self.net.config
        if sweep.num_planes != cfg.num_planes:
            raise InputError(
                f"the sweep has {sweep.num_planes} planes but the {cfg.name} DeepMVS model was trained for "
                f"{cfg.num_planes}: sweep with {cfg.num_planes} planes"
            )
        if sweep.num_neighbors == 0:
            raise InputError("DeepMVS needs at least one neighbour view")
        dev = self.device or sweep.ref_image.device
        self.net.to(dev)
        if cfg.arch == "lite":
            return self._lite(sweep, dev)
        return self._paper(sweep, dev)

    # -- lite ---------------------------------------------------------------------------------------------
    def _lite(self, sweep: PlaneSweep, dev: torch.device) -> torch.Tensor:
        if sweep.stored is not None:
            raise InputError(
                "the lite DeepMVS model extracts features from the neighbour images and cannot use a stored "
                "sweep volume (WS/sweep holds warped RGB only); run `deepmvs depth` (sweeps on the fly) or "
                "delete the stored sweep before `deepmvs infer`"
            )
        net = self.net
        if min(sweep.hw) < 16:
            raise InputError(f"the reference image {sweep.hw} is too small for the lite network (min 16 px)")
        ref = sweep.ref_image.to(dev)[None]
        ctx = net.reference_context(ref)
        agg = None
        fh, fw = net.feature_hw(sweep.hw)
        chunk = self.plane_chunk or max(1, int(2e5 // (fh * fw)))  # ~10 planes at 160 x 120 (cache-sized)
        zsum = zcnt = None
        for n in range(sweep.num_neighbors):
            nbr = sweep.nbr_images[n].to(dev)[None, None]
            hom = sweep.homographies[n].to(dev)[None, None]  # float64: exact rescaling to the 1/4 grid
            ev: list[torch.Tensor] = []
            f = net.neighbor_features(ctx, ref, nbr, hom, plane_chunk=chunk, evidence=ev)[:, 0]
            agg = f if agg is None else torch.maximum(agg, f)
            if ev:  # running totals of the ZNCC evidence (lite2's skip connection)
                s_, c_ = net.zncc_totals(ev[0])
                zsum, zcnt = (s_, c_) if zsum is None else (zsum + s_, zcnt + c_)
        assert agg is not None
        z = (zsum, zcnt) if zsum is not None else None
        return net.predict(net.aggregate(agg[:, None]), ctx, sweep.hw, z)[0]

    # -- paper ---------------------------------------------------------------------------------------------
    def tiles(self, hw: tuple[int, int]) -> list[tuple[int, int, int, int, tuple[int, int, int, int]]]:
        """Paper tiles of an (H, W) image: [(y0, x0, th, tw, (ylo, yhi, xlo, xhi) kept region)]."""
        m = max(16, self.net.config.size_multiple)
        H, W = hw
        return [
            (y0, x0, th, tw, (ylo, yhi, xlo, xhi))
            for (y0, th, ylo, yhi) in axis_tiles(H, self.tile, self.stride, m)
            for (x0, tw, xlo, xhi) in axis_tiles(W, self.tile, self.stride, m)
        ]

    def _warp_tile(
        self, sweep: PlaneSweep, n: int, y0: int, x0: int, th: int, tw: int, dev: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Neighbour n on all planes for the tile at (y0, x0): ((D, 3, th, tw), (D, 1, th, tw) bool)."""
        if sweep.stored is not None:
            vol, valid = sweep.warp(n, rows=slice(y0, y0 + th))
            return vol[..., x0 : x0 + tw].to(dev), valid[..., x0 : x0 + tw].to(dev)
        img = sweep.nbr_images[n].to(dev)[None]
        hom = sweep.homographies[n].to(dev) @ translation_matrix(x0, y0, device=dev)
        warped, valid = warp_stack(img, hom[None], (th, tw))
        return warped[0].transpose(0, 1), valid[0].transpose(0, 1) > 0

    def _match(self, ref_l0: torch.Tensor, warped: torch.Tensor) -> torch.Tensor:
        """(1, 64, h, w), (D, 3, h, w) -> (1, 4D, h, w) patch-matching volume, planes in chunks."""
        D = warped.shape[0]
        h, w = warped.shape[-2:]
        chunk = self.plane_chunk or max(1, min(D, int(2.5e6 // (h * w)) or 1))
        parts = [self.net.match_pairs(ref_l0, warped[None, p : p + chunk]) for p in range(0, D, chunk)]
        return torch.cat(parts, dim=1)

    def _paper(self, sweep: PlaneSweep, dev: torch.device) -> torch.Tensor:
        net, cfg = self.net, self.net.config
        H, W = sweep.hw
        D = cfg.num_planes
        ref = sweep.ref_image.to(dev)[None]
        vgg_full = net.vgg_features(ref, (H, W), None) if cfg.uses_vgg else None
        margin = 2  # layer_3: two 3x3 convolutions
        tiles = self.tiles((H, W))

        def tile_geom(t):  # noqa: ANN001, ANN202 - kept region + margin, in tile coordinates
            y0, x0, th, tw, (ylo, yhi, xlo, xhi) = t
            a0, a1 = max(0, ylo - y0 - margin), min(th, yhi - y0 + margin)
            b0, b1 = max(0, xlo - x0 - margin), min(tw, xhi - x0 + margin)
            return y0, x0, th, tw, (a0, a1, b0, b1)

        def vgg_tile(y0, x0, th, tw):  # noqa: ANN001, ANN202
            if vgg_full is None:
                return None
            out = []
            for lvl, f in enumerate(vgg_full):
                s = 2**lvl
                out.append(f[..., y0 // s : y0 // s + th // s, x0 // s : x0 // s + tw // s])
            return out

        bufs: list[torch.Tensor | None] = [None] * len(tiles)
        if self.mode == "tiled":
            for i, t in enumerate(tiles):
                y0, x0, th, tw, (a0, a1, b0, b1) = tile_geom(t)
                ref_l0 = net.layer_0(ref[..., y0 : y0 + th, x0 : x0 + tw])
                vt = vgg_tile(y0, x0, th, tw)
                for n in range(sweep.num_neighbors):
                    warped, valid = self._warp_tile(sweep, n, y0, x0, th, tw, dev)
                    if not bool(valid.any()):
                        continue
                    f = net.aggregate_volume(self._match(ref_l0, warped), vt)[..., a0:a1, b0:b1]
                    bufs[i] = f if bufs[i] is None else torch.maximum(bufs[i], f)  # type: ignore[arg-type]
        else:
            ref_l0 = net.layer_0(ref)
            for n in range(sweep.num_neighbors):
                warped, valid = self._warp_tile(sweep, n, 0, 0, H, W, dev)
                seen = valid.any(dim=0)[0]  # (H, W)
                vol = self._match(ref_l0, warped)
                del warped
                for i, t in enumerate(tiles):
                    y0, x0, th, tw, (a0, a1, b0, b1) = tile_geom(t)
                    if not bool(seen[y0 : y0 + th, x0 : x0 + tw].any()):
                        continue
                    v = vol[..., y0 : y0 + th, x0 : x0 + tw]
                    f = net.aggregate_volume(v, vgg_tile(y0, x0, th, tw))[..., a0:a1, b0:b1]
                    bufs[i] = f if bufs[i] is None else torch.maximum(bufs[i], f)  # type: ignore[arg-type]
                del vol
        out = torch.zeros(D, H, W, device=dev)
        for i, t in enumerate(tiles):
            if bufs[i] is None:
                continue  # no neighbour sees this tile: zero logits (uniform)
            y0, x0, th, tw, (a0, a1, b0, b1) = tile_geom(t)
            ylo, yhi, xlo, xhi = t[4]
            lg = net.layer_3(bufs[i])[0]  # (D, a1 - a0, b1 - b0)
            bufs[i] = None
            r0, c0 = ylo - y0 - a0, xlo - x0 - b0
            out[:, ylo:yhi, xlo:xhi] = lg[:, r0 : r0 + yhi - ylo, c0 : c0 + xhi - xlo]
        return out


class ResidualMatcher:
    """The ``residual`` network in the matcher slot (:mod:`deepmvs_cli.learning.residual`): the classical
    matcher's grid logits (``--method classical`` exactly, default options) plus the learned correction.
    Like the classical matcher it answers on its stride-2 grid (:meth:`grid_log_probs`), which the guided
    aggregation and the CRF take as they take the classical evidence; with a zero correction (an
    untrained model) the maps equal ``--method classical``'s bit for bit. Any plane count, any N >= 1."""

    name = "deepmvs"

    #: the plane count when ``--num-disparities`` is not given (100 until 2026-12-24): with the shipped
    #: weights, 64 planes gave lower multi-view error in 7 of 10 rows and ET's cloud its old coverage in
    #: about half the time, at +4 % abs_rel on the two-view DeMoN pairs (docs/benchmarks.md "Planes and
    #: map size with the network")
    default_planes: int = 64

    def __init__(self, loaded: DeepMVSMatcher) -> None:
        self.net, self.meta, self.device = loaded.net, loaded.meta, loaded.device

    @property
    def config(self):  # noqa: ANN201 - ModelConfig
        return self.net.config

    @torch.no_grad()
    def grid_logits(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, h, w) classical logits + correction on the classical grid, on the sweep's device."""
        if sweep.num_neighbors == 0:
            raise InputError("DeepMVS needs at least one neighbour view")
        # a stored sweep (``deepmvs sweep``, then ``infer``): the evidence from its warped volumes,
        # as ``--method classical`` scores them there (the torch path; within float rounding of the
        # on-the-fly OpenCV kernel the network was trained on)
        dev = self.device or sweep.ref_image.device
        self.net.to(dev)
        scores, vis = self.net.sweep_evidence(sweep)
        visible = None if vis is None else vis.to(dev)[None]
        logits = self.net.grid_logits(sweep.ref_image.to(dev)[None], scores.to(dev)[None], visible)[0]
        return logits.float().to(sweep.ref_image.device)

    def grid_log_probs(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, h, w) log-probabilities on the stride grid (the aggregation upsamples them)."""
        return torch.log_softmax(self.grid_logits(sweep), dim=0)

    def __call__(self, sweep: PlaneSweep) -> torch.Tensor:
        """(D, H, W) log-probabilities at the sweep resolution (bilinear from the grid)."""
        return torch.log_softmax(upsample_planes(self.grid_logits(sweep), sweep.hw), dim=0)
