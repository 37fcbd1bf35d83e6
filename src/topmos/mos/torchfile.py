"""Torch files that cannot run code, and that know when a byte changed.

Checkpoints and encoder exports are what people exchange, and a ``torch.load`` with
``weights_only=False`` runs whatever the file's pickle asks for. Every file topmos reads with
torch goes through :func:`safe_load`:

* ``torch.load(..., weights_only=True)``: only tensors, containers and plain values (str,
  numbers, bool, None) are rebuilt; a pickle that names any other global (``os.system``, a class)
  is refused with a :class:`CheckpointError` that names the file and the global, before anything
  in it runs. topmos stores its configs as plain dicts, so its own files need no extra allowed
  types (:data:`SAFE_GLOBALS`, types topmos owns, is empty).
* The content checksum: files topmos writes (encoder exports, pre-training and fine-tuning
  checkpoints) carry ``CHECKSUM_KEY: {"sha256": ...}``, the digest of every other value of the
  file (:func:`content_digest`: each tensor's dtype, shape and bytes, each key and plain value),
  added by :func:`stamp` just before saving. :func:`safe_load` recomputes it; a file whose
  content changed (a flipped byte in a tensor or a setting) is a :class:`CheckpointError` naming
  the file. A byte flipped in the zip structure instead makes the file unreadable, the same
  error. Files without a checksum (written by hand, by another tool or by an older topmos) still
  load safely, with an :class:`UnverifiedFileWarning`.

The checksum protects against corruption and accidents (a truncated copy, a bad disk, an edited
file), not against someone who rewrites the file and its checksum: safe loading is what makes a
hostile file harmless.
"""

from __future__ import annotations

import hashlib
import pickle
import re
import warnings
import zipfile
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch

from topmos.errors import UserError, one_line
from topmos.io import atomic_write

#: the key of the content checksum in a torch file topmos writes
CHECKSUM_KEY = "topmos_checksum"
#: extra globals ``weights_only`` loading may build: only types topmos owns (none needed: configs
#: are stored as plain dicts)
SAFE_GLOBALS: list[Any] = []


class CheckpointError(UserError):
    """A checkpoint or encoder file is missing, unsafe, unreadable or corrupt (names the file)."""


class UnverifiedFileWarning(UserWarning):
    """A torch file without topmos' content checksum was loaded (safely, but not verified)."""


def _feed(h: Any, x: Any) -> None:
    """Add one value to the digest ``h``: a type tag, then the value's canonical bytes."""
    if isinstance(x, torch.Tensor):
        t = x.detach().to("cpu").contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)};".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy())
    elif isinstance(x, dict):
        h.update(f"D{len(x)};".encode())
        for k in sorted(x, key=lambda k: (type(k).__name__, repr(k))):
            _feed(h, k)
            _feed(h, x[k])
    elif isinstance(x, list | tuple):
        h.update(f"{'L' if isinstance(x, list) else 'U'}{len(x)};".encode())
        for v in x:
            _feed(h, v)
    elif isinstance(x, set | frozenset):
        _feed(h, sorted(x, key=repr))
    elif isinstance(x, bytes | bytearray):
        h.update(f"B{len(x)};".encode() + bytes(x))
    else:  # str, int, float, bool, None, torch.dtype / device: their repr is exact
        text = repr(x)
        h.update(f"{type(x).__name__}{len(text)};{text}".encode())


def content_digest(obj: Any) -> str:
    """SHA-256 (hex) of a checkpoint-like object's content, without its :data:`CHECKSUM_KEY`.

    Tensors count by dtype, shape and bytes (not their device), mappings by their sorted keys, so
    the digest of a file is the one of the object saved, whatever the machine.
    """
    h = hashlib.sha256()
    if isinstance(obj, dict):
        obj = {k: v for k, v in obj.items() if k != CHECKSUM_KEY}
    _feed(h, obj)
    return h.hexdigest()


def stamp(obj: dict[str, Any]) -> dict[str, Any]:
    """Add (or renew) the content checksum of ``obj`` in place; returns ``obj``."""
    obj[CHECKSUM_KEY] = {"sha256": content_digest(obj), "covers": "every other value"}
    return obj


def save(obj: dict[str, Any], path: str | Path) -> Path:
    """``torch.save`` of ``obj`` with its content checksum, atomically."""
    stamp(obj)
    return atomic_write(path, lambda f: torch.save(obj, f))


def verify(obj: Any, path: str | Path, error: type[CheckpointError] = CheckpointError) -> bool:
    """Check the content checksum of a loaded file: True if it matches, False if the file has
    none; ``error`` (naming ``path``) if it does not match."""
    if not isinstance(obj, dict) or CHECKSUM_KEY not in obj:
        return False
    stored = obj[CHECKSUM_KEY]
    want = stored.get("sha256") if isinstance(stored, dict) else None
    if not isinstance(want, str):
        raise error(f"{path}: malformed content checksum ({CHECKSUM_KEY}); the file is corrupt")
    if content_digest(obj) != want:
        raise error(
            f"{path}: content checksum mismatch: the file changed after topmos wrote it "
            "(corrupt copy or edited); use an intact copy"
        )
    return True


_GLOBAL = re.compile(r"GLOBAL ([\w.]+)|Unsupported global: ([\w.]+)")
_REFUSED = re.compile(r"WeightsUnpickler error: (.*)", re.S)


def _describe_refusal(exc: BaseException) -> str | None:
    """The message for a pickle that asks for a global (code) safe loading refuses; None for a
    file whose pickle is merely broken."""
    m = _GLOBAL.search(str(exc))
    if m is None:
        return None
    name = next(g for g in m.groups() if g)
    return (
        f"refused: its pickle asks for the global {name!r}, which a checkpoint never needs (it "
        "could run code); topmos loads only tensors and plain values (weights_only=True); "
        "nothing in it was run"
    )


def _unpickler_problem(exc: BaseException) -> str:
    m = _REFUSED.search(str(exc))
    text = m.group(1) if m else str(exc)
    return one_line(text.split("Check the documentation")[0])[:160]


def safe_load(
    path: str | Path,
    what: str = "checkpoint",
    error: type[CheckpointError] = CheckpointError,
    check: bool = True,
) -> Any:
    """The object in the torch file ``path``, loaded with ``weights_only=True`` on the CPU, its
    content checksum verified (``check``); ``error`` naming the file when it is missing, a folder,
    empty, unsafe, unreadable or corrupt. ``what`` names the expected file in messages."""
    p = Path(path)
    if p.is_dir():
        raise error(f"{p}: is a folder, expected a {what} file")
    if not p.is_file():
        raise error(f"{p}: no such {what} file")
    if p.stat().st_size == 0:
        raise error(f"{p}: empty file (0 bytes), not a {what}; an interrupted copy?")
    try:
        allowed = torch.serialization.safe_globals(SAFE_GLOBALS) if SAFE_GLOBALS else nullcontext()
        with allowed:
            obj = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        refusal = _describe_refusal(exc)
        if refusal is not None:
            raise error(f"{p}: {refusal}") from None
        raise error(
            f"{p}: not a readable {what}: corrupt or not a torch file ({_unpickler_problem(exc)})"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError, KeyError) as exc:
        raise error(
            f"{p}: not a readable {what}: truncated, corrupt or not a torch file "
            f"({type(exc).__name__}: {one_line(exc)[:160]})"
        ) from None
    except Exception as exc:  # noqa: BLE001 - any other failure of the unpickler: a bad file
        raise error(
            f"{p}: not a readable {what} ({type(exc).__name__}: {one_line(exc)[:160]})"
        ) from None
    if check and not verify(obj, p, error):
        warnings.warn(
            f"{p}: has no topmos content checksum (made by hand, by another tool or by topmos "
            "before checksums): loaded safely, but its integrity is not verified",
            UnverifiedFileWarning,
            stacklevel=2,
        )
    return obj
