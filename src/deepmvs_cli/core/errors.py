"""The project's one error family.

Library code raises these with an actionable message (what went wrong, which file, how to fix it);
only :mod:`deepmvs_cli.cli` turns them into a red line on stderr and an exit code.

Exit codes: 0 ok, 1 a step failed (:class:`PipelineError`), 2 usage or bad input
(:class:`InputError`, :class:`WorkspaceError`).
"""

from __future__ import annotations


class DeepMVSError(Exception):
    """Base class of every error deepmvs raises on purpose."""

    exit_code: int = 1


class InputError(DeepMVSError):
    """The user's input is unusable (missing folder, unreadable image, bad option value)."""

    exit_code = 2


class WorkspaceError(DeepMVSError):
    """The workspace is missing, or lacks the output of an earlier step."""

    exit_code = 2


class PipelineError(DeepMVSError):
    """A step ran but could not produce a result (SfM registered too few images, nothing fused)."""

    exit_code = 1
