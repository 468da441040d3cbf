"""``deepmvs train``: training the DeepMVS network (settings resolved by :mod:`..train_config`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from ..core.errors import InputError
from ..learning.train_config import TrainConfig, parse_sets, resolve_config
from .base import command
from .options import overrides, settings_options


def _print_presets() -> None:
    from rich.console import Console
    from rich.table import Table

    from ..learning.train_config import TRAIN_PRESETS, TrainConfig

    names = list(TRAIN_PRESETS)
    t = Table(title="deepmvs train presets (--preset NAME, change any value with --set KEY=VALUE)")
    t.add_column("setting")
    for n in names:
        t.add_column(n)
    dicts = {n: TRAIN_PRESETS[n].to_dict() for n in names}
    for key in TrainConfig().to_dict():
        t.add_row(key, *[str(dicts[n][key]) for n in names])
    Console(file=sys.stdout, soft_wrap=False, width=160).print(t)


@command("train")
@click.option(
    "-o",
    "--out",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Output folder (checkpoints, logs, weights).",
)
@click.option(
    "--preset", default=None, help="Settings preset: lite, lite2, paper-stage1, paper-stage2 (see --list)."
)
@click.option(
    "--data",
    "data",
    multiple=True,
    help="Training data, repeatable: synth | mvs-synth:DIR | demon:DIR | colmap:WORKSPACE:GT_DIR.",
)
@click.option(
    "--init",
    "init",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Initialise from these weights where names match (stage 2 from stage 1).",
)
@click.option(
    "--resume", is_flag=True, help="Continue from the latest checkpoint in OUT (fresh start if none)."
)
@click.option(
    "--resume-from",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help="Continue from this checkpoint file.",
)
@click.option(
    "--export",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Where the final weights go (default OUT/final.pt).",
)
@settings_options(TrainConfig, override=True)
@click.option(
    "--set",
    "sets",
    multiple=True,
    metavar="KEY=VALUE",
    help="Any TrainConfig value, repeatable (e.g. --set patch=96x128 --set max_neighbors=3).",
)
@click.option("--list", "list_presets", is_flag=True, help="Show the presets and every setting, then exit.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def train(
    out: Path | None,
    preset: str | None,
    data: tuple[str, ...],
    init: Path | None,
    resume: bool,
    resume_from: Path | None,
    export: Path | None,
    sets: tuple[str, ...],
    list_presets: bool,
    as_json: bool,
    **kw: Any,
) -> None:
    """Train the DeepMVS network (REFERENCE section 3) with checkpoints, logs and validation.

    \b
    Examples:
      deepmvs train -o runs/lite --preset lite --resume
      deepmvs train -o runs/s1 --preset paper-stage1 --data mvs-synth:/data/GTAV_540 --device cuda
      deepmvs train -o runs/s2 --preset paper-stage2 --init runs/s1/final.pt --device cuda
      deepmvs train -o runs/mine --preset lite --data demon:my_samples --set image_size=192x256
      deepmvs train --list
    """
    if list_presets:
        _print_presets()
        return
    if out is None:
        raise InputError("name the output folder with -o/--out")
    changes = overrides(TrainConfig, kw)
    if data:
        changes["data"] = tuple(data)
    if init is not None:
        changes["init"] = str(init)
    config = resolve_config(out, preset, bool(resume or resume_from), changes, parse_sets(sets))

    from ..learning.train import train as run_train

    res = run_train(config, out, resume=resume_from or resume, export=export)
    payload = dict(vars(res))
    if as_json:
        from ..evaluation.runs import clean

        click.echo(json.dumps(clean(payload), indent=2))
    else:
        click.echo(res.weights)


COMMANDS = [train]
