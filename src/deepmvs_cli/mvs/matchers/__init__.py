"""The matcher registry: ``get_matcher(name, **options)`` -> a matcher for the plane-sweep slot.

Above both matchers in the import graph (:mod:`.classical`, the ZNCC one, and :mod:`.learned`, the
networks, which reuse the ZNCC primitives of :mod:`.classical`), so no module imports in a circle; the
network code is only imported when asked for.
"""

from __future__ import annotations

from ...core.errors import InputError
from ...core.settings import METHODS
from .classical import ClassicalMatcher, Matcher


def get_matcher(method: str, **options: object) -> Matcher:
    """Look up a matcher by name. Unknown names raise :class:`InputError` listing the known ones."""
    if method == "classical":
        return ClassicalMatcher(**options)  # type: ignore[arg-type]
    if method == "deepmvs":
        from .learned import DeepMVSMatcher, ResidualMatcher

        m = DeepMVSMatcher(**options)  # type: ignore[arg-type]
        return ResidualMatcher(m) if m.config.arch == "residual" else m
    raise InputError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
