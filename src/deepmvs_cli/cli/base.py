"""The click plumbing of ``deepmvs``: errors to exit codes, config-file defaults, output helpers.

Data (paths, JSON) goes to stdout; logs and progress go to stderr. Exit codes: 0 ok, 1 a step
failed, 2 usage or bad input, 130 Ctrl-C, 143 SIGTERM. Library errors (:mod:`deepmvs_cli.core.errors`)
become one red line here and nowhere else.
"""

from __future__ import annotations

import errno
import functools
import json
import os
import sys
from pathlib import Path
from typing import Any

import click
from rich.markup import escape

from ..core import console
from ..core.errors import DeepMVSError, InputError
from ..core.workspace import DEFAULT_WORKSPACE, Workspace

CONFIG_NAME = "deepmvs.toml"


class DeepMVSGroup(click.Group):
    """Maps :class:`DeepMVSError` to a one-line message and its exit code."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except DeepMVSError as exc:
            console.console.print(f"[bold red]error:[/bold red] {escape(str(exc))}")
            ctx.exit(exc.exit_code)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
                raise
            where = exc.filename or "the workspace"
            why = "the disk is full" if exc.errno != errno.EROFS else "the file system is read-only"
            console.console.print(
                f"[bold red]error:[/bold red] {escape(f'cannot write {where}: {why}')} "
                "(finished files are complete; free space or choose another -w, then rerun)"
            )
            ctx.exit(1)
        except Terminated:
            console.console.print(
                "[bold red]terminated[/bold red] (SIGTERM; finished files are complete; rerun to resume)"
            )
            ctx.exit(143)
        except KeyboardInterrupt:
            console.console.print(
                "[bold red]interrupted[/bold red] (finished files are complete; rerun to resume)"
            )
            ctx.exit(130)


class Terminated(KeyboardInterrupt):
    """SIGTERM, unwound like Ctrl-C (temporary files removed, nothing half-written), exit code 143."""


def _find_workspace(args: list[str]) -> Path:
    """The workspace a command line names (before click parses it), for ``WS/deepmvs.toml``."""
    for i, a in enumerate(args):
        if a in ("-w", "--workspace") and i + 1 < len(args):
            return Path(args[i + 1])
        if a.startswith("--workspace="):
            return Path(a.split("=", 1)[1])
        if a.startswith("-w") and len(a) > 2:
            return Path(a[2:])
    return Path(os.environ.get("DEEPMVS_WORKSPACE", DEFAULT_WORKSPACE))


def _load_toml(path: Path) -> dict[str, Any]:
    import tomllib

    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(f"config file {path} is not UTF-8 text ({exc.reason}); save it as UTF-8") from exc
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"cannot read config file {path}: {exc}") from exc


class DeepMVSCommand(click.Command):
    """A command whose defaults come from config files: ``--config FILE`` (global option) over
    ``WS/deepmvs.toml``; flags override both. Tables are command names, keys are option names
    (``[depth] neighbors = 8``; dashes or underscores). Unknown keys are errors."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        if not any(a in ("-h", "--help") for a in args):
            merged: dict[str, Any] = {}
            ws_root = _find_workspace(args)
            sources = [ws_root / CONFIG_NAME]
            cfg = (ctx.find_root().obj or {}).get("config")
            if cfg is not None:
                sources.append(cfg)
            for i, src in enumerate(sources):
                if src.is_file():
                    section = self._section(src, _load_toml(src))
                    if i == 0:  # the workspace's own config may not point outside the workspace
                        section = self._inside_workspace(src, ws_root, section)
                    merged.update(section)
            if merged:
                ctx.default_map = {**(ctx.default_map or {}), **merged}
                ctx.meta["deepmvs.config"] = merged
        return super().parse_args(ctx, args)

    def _inside_workspace(self, src: Path, ws_root: Path, section: dict[str, Any]) -> dict[str, Any]:
        """Path options of ``WS/deepmvs.toml``: relative values are taken inside the workspace, and a
        value that resolves outside it is refused (a workspace someone else made must not write over
        the user's files); paths outside are for the command line or ``--config FILE``."""
        paths = {
            p.name for p in self.params if isinstance(p, click.Option) and isinstance(p.type, click.Path)
        }
        out = dict(section)
        for name, value in section.items():
            if name not in paths or not isinstance(value, str):
                continue
            p = Path(value).expanduser()
            p = p if p.is_absolute() else ws_root / p
            if not Workspace(ws_root).contains(p):
                raise InputError(
                    f"{src}: [{self.name}] {name} = {value!r} points outside the workspace {ws_root}; a "
                    "workspace's deepmvs.toml may only name paths inside it (give the path on the command "
                    "line instead)"
                )
            out[name] = str(p)
        return out

    def _section(self, src: Path, doc: dict[str, Any]) -> dict[str, Any]:
        known = set(getattr(click.get_current_context().find_root().command, "commands", {}) or ())
        unknown = sorted(k for k in doc if known and k not in known)
        if unknown:
            raise InputError(
                f"{src}: unknown table [{unknown[0]}]; tables are command names ({', '.join(sorted(known))})"
            )
        table = doc.get(self.name or "", {})
        if not isinstance(table, dict):
            raise InputError(f"{src}: [{self.name}] must be a table of option = value")
        names: dict[str, tuple[str, bool]] = {}  # key -> (parameter, key names the --no-... flag)
        for p in self.params:
            if isinstance(p, click.Option) and p.name:
                names[p.name] = (p.name, False)
                for o in p.opts:
                    names[o.lstrip("-").replace("-", "_")] = (p.name, False)
                for o in p.secondary_opts:
                    names[o.lstrip("-").replace("-", "_")] = (p.name, True)
        out = {}
        for key, value in table.items():
            name, negated = names.get(key.replace("-", "_"), (None, False))
            if name is None:
                raise InputError(
                    f"{src}: [{self.name}] has no option {key!r}; see `deepmvs {self.name} --help`"
                )
            param = next(p for p in self.params if p.name == name)
            if isinstance(param.type, click.types.IntParamType) and not (
                isinstance(value, int) and not isinstance(value, bool)
            ):
                raise InputError(f"{src}: [{self.name}] {key} = {value!r} must be a whole number")
            if isinstance(param.type, click.types.FloatParamType) and (
                isinstance(value, bool) or not isinstance(value, (int, float))
            ):
                raise InputError(f"{src}: [{self.name}] {key} = {value!r} must be a number")
            if (
                negated
                or getattr(param, "is_flag", False)
                or isinstance(param.type, click.types.BoolParamType)
            ) and (not isinstance(value, bool)):
                raise InputError(f"{src}: [{self.name}] {key} = {value!r} must be true or false")
            if negated:
                value = not value
            out[name] = value
        return out


DeepMVSGroup.command_class = DeepMVSCommand

#: ``@command("name")``: a click command whose defaults also come from the config files.
command = functools.partial(click.command, cls=DeepMVSCommand)


def emit(as_json: bool, payload: dict[str, Any], lines: list[str]) -> None:
    """The command's data on stdout: ``payload`` as JSON with ``--json``, else ``lines``."""
    if as_json:
        click.echo(json.dumps(payload, indent=2, default=str))
    else:
        for line in lines:
            click.echo(line)


def read_refs(refs: tuple[str, ...]) -> list[str]:
    """``--ref`` values; ``-`` reads whitespace-separated ids/names from stdin."""
    out: list[str] = []
    for r in refs:
        if r == "-":
            out.extend(tok for line in sys.stdin for tok in line.split())
        else:
            out.append(r)
    return out


def on_sigterm(signum: int, frame: Any) -> None:
    raise Terminated()
