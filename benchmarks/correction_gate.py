"""An ablation, not a product path: the residual network's correction scaled per pixel at inference by
a gate computed from the neighbours' visible share, then any benchmark script run in this process.

Usage: GATE=none|all|frac|frac2|sqrt|cls|clssqrt|vox|voxshare \
       .venv/bin/python benchmarks/correction_gate.py benchmarks/multiview.py --method deepmvs --model CK

``seen`` = 1 where at least one neighbour sees the pixel's point at that plane. Gates g (logits =
classical logits + g x correction): none 1; all = 1 only where every plane is seen; frac = the share
of planes seen (frac2 its square, sqrt its square root); cls = the classical posterior's mass on the
seen planes (clssqrt its square root); vox = seen per plane; voxshare = the visible share per plane.
Results: docs/experiments.md "A gate on the correction where the neighbours do not see".
"""

import os
import runpy
import sys

import torch

from deepmvs_cli.learning.residual import CLASSICAL
from deepmvs_cli.mvs.matchers import learned

MODE = os.environ.get("GATE", "none")


@torch.no_grad()
def grid_logits(self, sweep):
    dev = self.device or sweep.ref_image.device
    self.net.to(dev)
    scores, vis = self.net.sweep_evidence(sweep)
    extra = vis.to(dev)[None]  # (1, E, D, h, w): the visible share first
    visible = extra[:, 0]
    ref = sweep.ref_image.to(dev)[None]
    sc = scores.to(dev)[None]
    corr = self.net.correction(ref, sc, extra)
    seen = (visible > 0).float()  # (1, D, h, w)
    share = seen.mean(1, keepdim=True)  # of the planes, seen by some neighbour
    posterior = (torch.softmax(sc / CLASSICAL.temperature, dim=1) * seen).sum(1, keepdim=True)
    gates = {
        "all": lambda: seen.amin(1, keepdim=True),
        "frac": lambda: share,
        "frac2": lambda: share**2,
        "sqrt": lambda: share**0.5,
        "cls": lambda: posterior,
        "clssqrt": lambda: posterior**0.5,
        "vox": lambda: seen,
        "voxshare": lambda: visible,
    }
    g = gates[MODE]() if MODE in gates else torch.ones_like(share)
    logits = sc / CLASSICAL.temperature + g * corr
    return logits[0].float().to(sweep.ref_image.device)


learned.ResidualMatcher.grid_logits = grid_logits
sys.argv = sys.argv[1:]
sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[0])))
runpy.run_path(sys.argv[0], run_name="__main__")
