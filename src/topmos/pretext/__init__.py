"""Pre-training methods, one module each, behind :class:`topmos.pretext.base.PretextTask`."""

from __future__ import annotations

import importlib

#: built-in methods: name -> module (imported lazily so a broken optional method cannot break all)
BUILTIN = {
    "top": "topmos.pretext.top",
    "also": "topmos.pretext.also",
    "occ4d": "topmos.pretext.occ4d",
    "uno": "topmos.pretext.uno",
}


def load_builtin() -> None:
    """Import every built-in method module that exists (each registers itself)."""
    for module in BUILTIN.values():
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:  # a real import error inside the method: surface it
                raise
