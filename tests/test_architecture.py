"""The module graph: no import circle, nothing imports the CLI, ``--help`` imports no torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "src" / "deepmvs_cli"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, top_level_only: bool) -> set[str]:
    """Project modules imported by ``path`` (module level only, or everywhere)."""
    tree = ast.parse(path.read_text())
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("deepmvs_cli"):
                continue
            for alias in node.names:  # `from . import console` names a module
                cand = f"{mod}.{alias.name}"
                out.add(cand if (PKG.parent / (cand.replace(".", "/") + ".py")).is_file() else mod)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("deepmvs_cli"))
    out.discard(name)
    return out


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    return {_module_name(p): _imports(p, top_level_only) for p in PKG.rglob("*.py")}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if m.startswith(n + "."):  # a package importing its own submodules is not a circle
                continue
            if state.get(m) == 1:
                return stack[stack.index(m) :] + [m]
            if state.get(m) is None and (c := visit(m)):
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if state.get(n) is None and (c := visit(n)):
            return c
    return None


def test_no_import_circle_at_module_level():
    assert _cycle(_graph(top_level_only=True)) is None


def test_no_import_circle_even_through_lazy_imports():
    assert _cycle(_graph(top_level_only=False)) is None


def test_cycle_finder_finds_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_nothing_outside_the_cli_imports_the_cli():
    for mod, deps in _graph(top_level_only=False).items():
        if not mod.startswith("deepmvs_cli.cli") and mod != "deepmvs_cli.__main__":
            assert not any(d.startswith("deepmvs_cli.cli") for d in deps), mod


def test_help_imports_neither_torch_nor_numpy():
    code = (
        "import sys\n"
        "from click.testing import CliRunner\n"
        "from deepmvs_cli.cli import cli\n"
        "for args in ([], ['depth'], ['eval'], ['train'], ['fuse']):\n"
        "    assert CliRunner().invoke(cli, [*args, '--help']).exit_code == 0\n"
        "print(sorted(m for m in ('torch', 'numpy', 'cv2', 'open3d', 'pycolmap') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
