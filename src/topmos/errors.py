"""The base of every error that is the user's to fix: :class:`UserError`.

A :class:`UserError` says, in one line, which file (and line or field, where known) is wrong and
what to do about it. The error types of the layers derive from it (``ConfigError``,
``DatasetError``, ``CacheError``, ``CheckpointError`` with ``InitError`` / ``ExportError``,
:class:`OutputPathError`), so the command line has one boundary (:func:`topmos.cli.app.command`):
a ``UserError`` is printed as ``error: <message>`` with exit code 1, anything else is a bug and
shows its traceback. ``UserError`` is a ``ValueError``, as the layer errors were before it.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input, settings or files: the message names the file and the problem (one line)."""


class OutputPathError(UserError):
    """An output path cannot be used (a folder where a file is expected, a file where a folder
    is expected, a parent that is a file); the message names the path."""


def one_line(text: str) -> str:
    """``text`` with its line breaks folded into ``"; "`` (messages of other libraries)."""
    parts = [p.strip() for p in str(text).splitlines() if p.strip()]
    return "; ".join(parts)
