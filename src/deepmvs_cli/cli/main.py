"""The ``deepmvs`` command group: global options, and every command registered once, here.

Command modules (:mod:`.stages`, :mod:`.exports`, :mod:`.training`, :mod:`.evaluation`,
:mod:`.view`) define plain click commands; this module adds them to the group. Nothing imports
this module back (no import circle), and no command module imports torch at import time
(``deepmvs --help`` stays fast).
"""

from __future__ import annotations

from pathlib import Path

import click

from .. import __version__
from ..core import console
from . import evaluation, exports, stages, training, view
from .base import CONFIG_NAME, DeepMVSGroup, on_sigterm


@click.group(
    cls=DeepMVSGroup, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100}
)
@click.version_option(__version__, prog_name="deepmvs")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on stderr.")
@click.option("-v", "--verbose", is_flag=True, help="More detail on stderr.")
@click.option(
    "--config",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    default=None,
    help=f"TOML file of option defaults per command (over WS/{CONFIG_NAME}; flags override both).",
)
@click.pass_context
def cli(ctx: click.Context, quiet: bool, verbose: bool, config: Path | None) -> None:
    """DeepMVS multi-view stereo: photos -> SfM -> disparity maps -> fused point cloud.

    \b
    Typical use:
      deepmvs sfm photos/ -w ws
      deepmvs select -w ws
      deepmvs depth --all -w ws          (or --ref 12, --ref IMG_0012.jpg)
      deepmvs fuse -w ws -o cloud.ply
    or all at once:  deepmvs run photos/ -w ws -o cloud.ply
    """
    console.set_verbosity(0 if quiet else 2 if verbose else 1)
    ctx.obj = {"config": config}


_MODULES = (stages, exports, training, evaluation, view)
for _command in [c for m in _MODULES for c in m.COMMANDS]:
    cli.add_command(_command)


class _KeepSigterm:
    """Import hook: importing pycolmap installs glog's failure handler for SIGTERM (a ~35-line C++
    stack dump, no clean-up); this re-installs deepmvs's own handler once pycolmap has loaded."""

    def find_spec(self, name: str, path: object = None, target: object = None) -> object:
        if name != "pycolmap":
            return None
        import importlib.util
        import signal
        import sys

        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        run = loader.exec_module

        def exec_module(module: object) -> None:
            run(module)
            signal.signal(signal.SIGTERM, on_sigterm)

        loader.exec_module = exec_module
        return spec


def main() -> None:
    import signal
    import sys

    signal.signal(signal.SIGTERM, on_sigterm)
    if "pycolmap" not in sys.modules:
        sys.meta_path.insert(0, _KeepSigterm())
    cli(prog_name="deepmvs")


if __name__ == "__main__":
    main()
