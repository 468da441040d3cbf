"""Command-line options: derived from the settings dataclasses, plus the few shared by every command.

Each stage option is declared once, as a field of its settings dataclass (:mod:`deepmvs_cli.core.settings`,
with its flags, range and help in :class:`~deepmvs_cli.core.settings.CliSpec`). :func:`settings_options`
turns those fields into click options and :func:`to_settings` turns the parsed values back into the
dataclass; commands never map option names by hand.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import click

from ..core.settings import CliSpec, cli_fields
from ..core.workspace import DEFAULT_WORKSPACE

T = TypeVar("T")


def _click_type(default: Any, spec: CliSpec) -> Any:
    kind = spec.type or (
        "bool"
        if isinstance(default, bool)
        else "int"
        if isinstance(default, int)
        else "float"
        if isinstance(default, float)
        else "str"
    )
    bounds = {"min": spec.min, "max": spec.max, "min_open": spec.min_open, "max_open": spec.max_open}
    if kind == "int":
        return click.IntRange(**bounds) if spec.min is not None or spec.max is not None else int
    if kind == "float":
        return click.FloatRange(**bounds) if spec.min is not None or spec.max is not None else float
    if kind in ("path", "file", "dir"):
        return click.Path(
            exists=spec.exists, file_okay=kind != "dir", dir_okay=kind != "file", path_type=Path
        )
    if spec.choices:
        return click.Choice(list(spec.choices))
    return None if kind == "bool" else str


def _option(name: str, default: Any, spec: CliSpec, override: bool) -> Callable:
    decls = [*spec.decls, name]
    kw: dict[str, Any] = {"help": spec.help}
    if isinstance(default, bool) and spec.type is None:
        if "/" not in spec.decls[0]:
            kw["is_flag"] = True
        kw["default"] = None if override else default
        kw["show_default"] = not override and "/" in spec.decls[0]
        return click.option(*decls, **kw)
    kw["type"] = _click_type(default, spec)
    kw["default"] = None if override else default
    kw["show_default"] = not override and default is not None
    return click.option(*decls, **kw)


def settings_options(
    cls: type,
    group: str | None = "",
    only: Iterable[str] | None = None,
    exclude: Iterable[str] = (),
    override: bool = False,
) -> Callable[[Callable], Callable]:
    """Decorator adding the command-line fields of the settings dataclass ``cls``.

    ``group`` picks the fields of one group (``""``: the ungrouped ones, ``None``: all); ``only``
    names fields explicitly (any group); ``override=True`` gives every option the default ``None``
    (for commands that override a saved configuration, like ``train``).
    """
    wanted = set(only) if only is not None else None
    skip = set(exclude)
    chosen = [
        (name, default, spec)
        for name, default, spec in cli_fields(cls, None if wanted is not None else group)
        if (wanted is None or name in wanted) and name not in skip
    ]
    missing = sorted((wanted or set()) - {n for n, _, _ in chosen})
    if missing:
        raise ValueError(f"{cls.__name__} has no command-line fields {missing}")

    def deco(f: Callable) -> Callable:
        for name, default, spec in reversed(chosen):
            f = _option(name, default, spec, override)(f)
        return f

    return deco


def to_settings(cls: type[T], kw: dict[str, Any], **extra: Any) -> T:
    """The ``cls`` instance of the parsed options in ``kw`` (fields absent from ``kw`` keep their
    defaults; ``extra`` sets non-option fields such as ``overwrite``)."""
    values: dict[str, Any] = {}
    for name, _default, spec in cli_fields(cls, None):
        if name in kw:
            v = kw[name]
            values[name] = None if spec.zero_is_none and v == 0 else v
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**values, **{k: v for k, v in extra.items() if k in names})


def overrides(cls: type, kw: dict[str, Any]) -> dict[str, Any]:
    """The options of ``cls`` the user gave (``override=True`` options that are not ``None``; paths as
    strings, as a saved configuration holds them)."""
    return {
        name: str(kw[name]) if isinstance(kw[name], Path) else kw[name]
        for name, _d, _s in cli_fields(cls, None)
        if kw.get(name) is not None
    }


def workspace_option(f: Callable) -> Callable:
    return click.option(
        "-w",
        "--workspace",
        type=click.Path(file_okay=False, path_type=Path),
        default=DEFAULT_WORKSPACE,
        show_default=True,
        envvar="DEEPMVS_WORKSPACE",
        show_envvar=True,
        help="Workspace folder (COLMAP-compatible layout).",
    )(f)


def overwrite_option(f: Callable) -> Callable:
    return click.option("--overwrite", is_flag=True, help="Redo outputs that already exist.")(f)


def json_option(f: Callable) -> Callable:
    return click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")(f)


def ref_options(f: Callable) -> Callable:
    f = click.option("--all", "all_views", is_flag=True, help="Every registered image.")(f)
    return click.option(
        "--ref",
        "refs",
        multiple=True,
        help="Reference image id or name; repeatable; '-' reads ids/names from stdin.",
    )(f)


def cloud_output_option(f: Callable) -> Callable:
    return click.option(
        "-o",
        "--output",
        type=click.Path(dir_okay=False, path_type=Path),
        default=None,
        help="Output PLY of the fused cloud (default WS/fused.ply).",
    )(f)
