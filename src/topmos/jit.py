"""numba JIT compilation on first call, so importing topmos does not import numba (~0.3 s)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any


def lazy_njit(**options: Any) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator: ``numba.njit(**options)(fn)``, built (and numba imported) at the first call.

    With ``cache=True`` the machine code is cached beside the module (numba's cache), so later
    processes skip the compilation too.
    """

    def decorate(fn: Callable[..., Any]) -> Callable[..., Any]:
        compiled: list[Callable[..., Any]] = []

        @functools.wraps(fn)
        def call(*args: Any) -> Any:
            if not compiled:
                import numba

                compiled.append(numba.njit(**options)(fn))
            return compiled[0](*args)

        return call

    return decorate
