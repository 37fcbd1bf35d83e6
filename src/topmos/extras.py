"""Optional extras: import an optional heavy dependency or say, in one line, what to install."""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the pip extra to install."""


def require(module: str, extra: str, purpose: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming ``topmos[extra]``.

    purpose: what the dependency is for, e.g. "LiDAR odometry (KISS-ICP)".
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(
            f"{purpose} needs the optional extra: pip install 'topmos[{extra}]' "
            f"(python module {module!r} not importable: {exc})"
        ) from exc


def available(module: str) -> bool:
    """True when ``module`` imports (an installed but broken extra counts as missing)."""
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True
