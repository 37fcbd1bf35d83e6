"""Pre-training methods, one module each, behind :class:`topmos.pretext.base.PretextTask`."""

from __future__ import annotations

import importlib

#: built-in methods: name -> module (imported on first lookup; each registers itself)
BUILTIN = {
    "top": "topmos.pretext.top",
    "also": "topmos.pretext.also",
    "occ4d": "topmos.pretext.occ4d",
    "uno": "topmos.pretext.uno",
}


def load_builtin() -> None:
    """Import every built-in method module (each registers itself with ``register_pretext``)."""
    for module in BUILTIN.values():
        importlib.import_module(module)
