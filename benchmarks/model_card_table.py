"""Print the training summary and validation curve of a `deepmvs train` run (for docs/model-card.md).

Usage: .venv/bin/python benchmarks/model_card_table.py runs/lite
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    run = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/lite")
    cfg = json.loads((run / "config.json").read_text())
    rows = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_loss" in r]
    last = train[-1]
    print(
        f"preset {cfg['name']}, model {cfg['model']}, steps {last['step']}, batch {cfg['batch_size']}, "
        f"patch {cfg['patch']}, lr {cfg['lr']} ({cfg['schedule']}), wall {last['time_s'] / 60:.1f} min"
    )
    print("\n| step | train loss (last 10) | val loss | val acc | val geo | val abs_rel | val a1 |")
    print("|---|---|---|---|---|---|---|")
    for v in val:
        near = [r["loss"] for r in train if v["step"] - 100 < r["step"] <= v["step"]]
        tl = sum(near) / len(near) if near else float("nan")
        print(
            f"| {v['step']} | {tl:.3f} | {v['val_loss']:.3f} | {v['val_acc']:.3f} | {v['val_geo']:.4f} | "
            f"{v['val_abs_rel']:.3f} | {v['val_a1']:.3f} |"
        )


if __name__ == "__main__":
    main()
