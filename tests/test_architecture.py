"""The module graph: no import circle, subpackages import only downwards (``LAYERS``), learning only from
the learned matcher and the CLI, nothing imports the CLI, ``--help`` imports no torch."""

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


# The subpackages from the bottom up: a module may import its own subpackage and those before it.
# (``deepmvs_cli`` itself holds only ``__version__``; ``pipeline`` is ``deepmvs run`` / ``demo``.)
LAYERS = ("core", "io", "sfm", "mvs", "fusion", "evaluation", "learning", "pipeline", "cli")
# learning (the networks, training) sits above evaluation (training validates with its metrics and
# synthetic scenes); below it, only the learned matcher reaches up to it, for its network.
LEARNING_USERS = ("deepmvs_cli.mvs.matchers.learned", "deepmvs_cli.cli")


def _layer(mod: str) -> int | None:
    parts = mod.split(".")
    if len(parts) < 2 or parts[1] == "__main__":
        return None  # the package root and ``python -m deepmvs_cli``
    return LAYERS.index(parts[1])


def test_every_module_is_in_a_layer():
    for mod in _graph(top_level_only=False):
        parts = mod.split(".")
        assert len(parts) < 2 or parts[1] in (*LAYERS, "__main__"), mod


def test_subpackages_import_only_downwards():
    upward = []
    for mod, deps in _graph(top_level_only=False).items():
        here = _layer(mod)
        for dep in deps:
            there = _layer(dep)
            if here is None or there is None or there <= here:
                continue
            if dep.startswith("deepmvs_cli.learning.") and mod.startswith(LEARNING_USERS):
                continue
            upward.append(f"{mod} -> {dep}")
    assert upward == []


def test_learning_is_imported_only_by_the_learned_matcher_and_the_cli():
    for mod, deps in _graph(top_level_only=False).items():
        if mod.startswith(("deepmvs_cli.learning", *LEARNING_USERS)):
            continue
        assert not any(d.startswith("deepmvs_cli.learning") for d in deps), mod


def test_at_most_eight_modules_beside_the_subpackages_and_none_over_700_lines():
    assert len(list(PKG.glob("*.py"))) <= 8
    long = {
        str(p.relative_to(PKG)): n for p in PKG.rglob("*.py") if (n := len(p.read_text().splitlines())) > 700
    }
    assert long == {}
