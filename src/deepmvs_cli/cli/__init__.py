"""The ``deepmvs`` command line: a thin click layer over the stage functions (see docs/architecture.md).

``main.py`` holds the group and the error-to-exit-code mapping (in ``base.py``), one module per
command group, and ``options.py`` derives every stage option from its settings dataclass.
"""

from .main import cli, main

__all__ = ["cli", "main"]
