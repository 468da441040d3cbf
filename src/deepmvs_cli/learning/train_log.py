"""The training log: one CSV row per logged step (``LOG_COLUMNS``), appended as the run goes."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from ..core.workspace import atomic_path

LOG_COLUMNS = (
    "step",
    "time_s",
    "lr",
    "loss",
    "acc",
    "within2",
    "grad_norm",
    "step_s",
    "data_s",
    "samples_per_s",
    "val_loss",
    "val_acc",
    "val_geo",
    "val_abs_rel",
    "val_a1",
    "hold_geo",
    "hold_abs_rel",
    "hold_a1",
    "hold_crf_abs_rel",
    "hold_crf_a1",
    "hold_classical_abs_rel",
    "hold_classical_a1",
    "hold_crf_best_scale",
    "hold_crf_best_abs_rel",
    "hold_crf_far",
    "hold_classical_far",
    "hold_crf_gross",
    "hold_classical_gross",
    "hold_crf_unseen",
    "hold_crf_gross_unseen",
    "hold_classical_gross_unseen",
    "hold_crf_dark",
    "hold_crf_dark_abs_rel",
    "hold_classical_dark_abs_rel",
    "hold_crf_dark_gross",
    "hold_classical_dark_gross",
    "hold_wide_crf_abs_rel",
    "hold_wide_classical_abs_rel",
    "hold_wide_crf_gross",
    "hold_wide_classical_gross",
    "hold_wide_crf_unseen",
    "hold_wide_crf_gross_unseen",
    "hold_wide_classical_gross_unseen",
)


# --- logs ------------------------------------------------------------------------------------------
class TrainLog:
    """``log.csv`` (fixed columns) and ``log.jsonl`` in the output folder; on resume, rows after the
    checkpoint's step are dropped so the logs match the restored state."""

    def __init__(self, out: Path, resume_step: int | None) -> None:
        self.csv_path = Path(out) / "log.csv"
        self.jsonl_path = Path(out) / "log.jsonl"
        if resume_step is None:
            for p in (self.csv_path, self.jsonl_path):
                p.unlink(missing_ok=True)
        else:
            self._truncate(resume_step)
        new = not self.csv_path.exists()
        self._csv = open(self.csv_path, "a", newline="")  # noqa: SIM115 - kept open for the run
        self._writer = csv.DictWriter(self._csv, fieldnames=LOG_COLUMNS, extrasaction="ignore")
        if new:
            self._writer.writeheader()
        self._json = open(self.jsonl_path, "a")  # noqa: SIM115

    def _truncate(self, step: int) -> None:
        if self.csv_path.exists():
            with open(self.csv_path, newline="") as f:
                rows = [
                    r for r in csv.DictReader(f) if r.get("step", "").isdigit() and int(r["step"]) <= step
                ]
            with atomic_path(self.csv_path) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=LOG_COLUMNS, extrasaction="ignore")
                w.writeheader()
                w.writerows(rows)
        if self.jsonl_path.exists():
            keep = []
            for line in self.jsonl_path.read_text().splitlines():
                try:
                    if int(json.loads(line)["step"]) <= step:
                        keep.append(line)
                except (ValueError, KeyError, TypeError):
                    continue
            with atomic_path(self.jsonl_path) as tmp:
                tmp.write_text("".join(k + "\n" for k in keep))

    def write(self, row: dict[str, Any]) -> None:
        self._writer.writerow({k: _fmt(row.get(k)) for k in LOG_COLUMNS})
        self._csv.flush()
        self._json.write(json.dumps({k: v for k, v in row.items() if v is not None}) + "\n")
        self._json.flush()

    def close(self) -> None:
        self._csv.close()
        self._json.close()


def _fmt(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return v
