"""Seconds for the DeepMVS networks in the matcher slot (random weights: timing only).

Usage: .venv/bin/python benchmarks/lite_speed.py [--device cpu|cuda] [--repeats 3] [--paper-size 128x128]

Rows:
  * lite and lite2 (``--lite-presets``), 640x480 reference, 4 neighbours, D = 100: ``build_sweep``
    (resize, homographies; the warps are lazy) + the network (features, feature warping, matching --
    lite2: with the ZNCC evidence --, U-Net, max, head, upsampling, log_softmax).
  * lite training step: forward + backward + Adam on one 4-neighbour sample (64x64 reference patch,
    neighbours cropped with ``crop_neighbors``), and the same with whole 640x480 neighbour images.
  * paper (stage 2) and paper-stage1 on a small input (``--paper-size``, 2 neighbours, D = 100), both
    inference modes (tiled 128/64 and full), with a random local VGG-19.
The scene is a textured fronto-parallel plane seen by translated / rotated pinhole cameras.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from deepmvs_cli.core.camera import Camera
from deepmvs_cli.learning import weights as W
from deepmvs_cli.learning.grids import crop_neighbors, translation_matrix
from deepmvs_cli.learning.network import build_model
from deepmvs_cli.mvs.matchers.learned import DeepMVSMatcher
from deepmvs_cli.mvs.sweep import build_sweep


def _scene(
    w: int, h: int, n: int, seed: int = 0
) -> tuple[np.ndarray, Camera, list[np.ndarray], list[Camera]]:
    """A random-texture plane at depth 3 seen by a reference and n neighbours (uint8 RGB images)."""
    rng = np.random.default_rng(seed)
    f = 0.9 * w
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    tex = (rng.random((64, 64, 3)) * 255).astype(np.uint8)

    def render(cam: Camera) -> np.ndarray:
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T @ cam.R  # world directions
        c = cam.center
        s = (3.0 - c[2]) / rays[..., 2]
        p = c + rays * s[..., None]
        iu = ((p[..., 0] * 40) % 64).astype(int)
        iv = ((p[..., 1] * 40) % 64).astype(int)
        return tex[iv, iu]

    def rot_y(a: float) -> np.ndarray:
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    ref = Camera(K, np.c_[np.eye(3), np.zeros(3)], w, h)
    cams = [Camera(K, np.c_[rot_y(0.02 * (i + 1)), [-0.1 * (i + 1), 0.03, 0.0]], w, h) for i in range(n)]
    return render(ref), ref, [render(c) for c in cams], cams


def _best(fn, repeats: int) -> float:  # noqa: ANN001
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--paper-size", default="128x128", help="WxH of the paper-preset input")
    ap.add_argument("--paper-neighbors", type=int, default=2, help="neighbours of the paper-preset input")
    ap.add_argument("--paper-presets", default="paper,paper-stage1", help="comma list of presets to time")
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--lite-presets", default="lite,lite2", help="comma list of lite-family presets to time")
    args = ap.parse_args()
    dev = torch.device(args.device)
    torch.manual_seed(0)
    rows: list[tuple[str, str, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        # --- lite-family inference -------------------------------------------------------------------------
        ref_rgb, ref_cam, nbr_rgbs, nbr_cams = _scene(640, 480, 4)
        state: dict = {}

        def sweep() -> None:
            state["sweep"] = build_sweep(ref_rgb, ref_cam, nbr_rgbs, nbr_cams, 0.5, 100, None, dev)

        sweep()
        t_sweep = _best(sweep, args.repeats)
        params = {}
        for preset in args.lite_presets.split(","):
            net_m = build_model(preset)
            params[preset] = net_m.num_trainable()
            path = W.save_weights(net_m, tmpd / f"{preset}.pt", {"note": "random weights"})
            m = DeepMVSMatcher(str(path), device=dev)

            def net(m: DeepMVSMatcher = m) -> None:
                state["lp"] = m(state["sweep"])
                if dev.type == "cuda":
                    torch.cuda.synchronize()

            net()  # warm-up
            t_net = _best(net, args.repeats)
            rows += [
                (f"{preset}: sweep set-up", "640x480, N=4, D=100", t_sweep),
                (f"{preset}: network", "640x480, N=4, D=100", t_net),
                (f"{preset}: sweep + network", "640x480, N=4, D=100", t_sweep + t_net),
            ]
        # --- lite training step ----------------------------------------------------------------------------
        train = build_model("lite").to(dev).train()
        opt = torch.optim.Adam(train.parameters(), lr=1e-4)
        sw = state["sweep"]
        y0, x0, s = 208, 288, 64
        ref = sw.ref_image[None, :, y0 : y0 + s, x0 : x0 + s]
        nbrs = torch.stack(sw.nbr_images)[None]
        hs = torch.stack([h.to(dev) @ translation_matrix(x0, y0, device=dev) for h in sw.homographies])[None]
        hs = hs.float()
        label = torch.randint(0, 100, (1, s, s), device=dev)

        def step(nb: torch.Tensor, hh: torch.Tensor) -> None:
            opt.zero_grad()
            F.cross_entropy(train(ref, nb, hh), label, ignore_index=-1).backward()
            opt.step()
            if dev.type == "cuda":
                torch.cuda.synchronize()

        crops, hc, _ = crop_neighbors(nbrs, hs, (s, s))
        step(crops, hc)
        rows.append(
            (
                "lite: train step (fwd+bwd+Adam)",
                f"64x64 patch, N=4, nbr crops {crops.shape[-1]}x{crops.shape[-2]}",
                _best(lambda: step(crops, hc), args.repeats),
            )
        )
        rows.append(
            (
                "lite: train step (fwd+bwd+Adam)",
                "64x64 patch, N=4, whole 640x480 nbrs",
                _best(lambda: step(nbrs, hs), 1),
            )
        )
        # --- paper presets ---------------------------------------------------------------------------------
        if not args.skip_paper:
            pw, ph = (int(v) for v in args.paper_size.lower().split("x"))
            ref_rgb, ref_cam, nbr_rgbs, nbr_cams = _scene(pw, ph, args.paper_neighbors)
            sw = build_sweep(ref_rgb, ref_cam, nbr_rgbs, nbr_cams, 0.5, 100, None, dev)
            vgg = tmpd / "vgg19.pth"
            shapes = build_model("paper").vgg.conv_shapes()  # type: ignore[union-attr]
            torch.save({k: torch.randn(v) * 0.02 for k, v in shapes.items()}, vgg)
            for preset in args.paper_presets.split(","):
                p = W.save_weights(build_model(preset), tmpd / f"{preset}.pt", {})
                for mode in ("tiled", "full"):
                    mm = DeepMVSMatcher(str(p), device=dev, mode=mode, vgg_weights=vgg)

                    def run(mm: DeepMVSMatcher = mm) -> None:
                        mm(sw)
                        if dev.type == "cuda":
                            torch.cuda.synchronize()

                    rows.append(
                        (f"{preset}: {mode}", f"{pw}x{ph}, N={args.paper_neighbors}, D=100", _best(run, 1))
                    )
    cpu = platform.processor() or platform.machine()
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"{cpu}, {os.cpu_count()} cores"
    print(f"device: {dev} ({name}); torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("trainable parameters: " + ", ".join(f"{k} {v:,}" for k, v in params.items()))
    w1, w2 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    print(f"{'what':<{w1}}  {'input':<{w2}}  seconds")
    for a, b, t in rows:
        print(f"{a:<{w1}}  {b:<{w2}}  {t:7.3f}")


if __name__ == "__main__":
    main()
