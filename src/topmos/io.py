"""The two small I/O helpers every layer uses: atomic file writes and progress reporting.

* :func:`atomic_write` / :func:`atomic_path`: a file appears complete or not at all. The data go
  to a hidden temporary file in the same folder (``.<name>.tmp<pid>``, so no ``*.label`` /
  ``*.top`` glob ever sees it), which is then renamed over the target (``os.replace`` is atomic
  on one file system). A failed write leaves the old file and removes the temporary one.
* :class:`Progress`: one rich progress bar (description, bar, done / total, elapsed, ETA), a
  ``(done, total)`` callback instead, or nothing; the same three choices everywhere.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

#: what a ``progress`` argument may be: True (a rich bar), False (nothing), or a callback
ProgressArg = bool | Callable[[int, int], None]


def temp_path(path: str | Path) -> Path:
    """The temporary file :func:`atomic_path` writes before renaming it to ``path``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def remove_stale_temps(path: str | Path) -> None:
    """Delete temporary files of ``path`` left by a killed process (any pid)."""
    path = Path(path)
    for stale in path.parent.glob(f".{path.name}.tmp*"):
        stale.unlink(missing_ok=True)


@contextmanager
def atomic_path(path: str | Path, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path`` atomically.

    For writers that want a file name (``trainer.save_checkpoint``); see :func:`atomic_write`.
    ``fsync``: flush the data to the disk before the rename (caches that must survive a crash).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"{path}: the writer produced no file")
        if fsync:
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write(
    path: str | Path, data: bytes | str | Callable[[BinaryIO], Any], fsync: bool = False
) -> Path:
    """Write ``data`` to ``path`` atomically and return ``path``.

    data: bytes, text (written as UTF-8), or a function that writes into the open binary file
    (``lambda f: np.savez_compressed(f, **arrays)``, ``lambda f: fig.savefig(f, format="png")``,
    ``lambda f: torch.save(obj, f)``). Missing parent folders are created.
    """
    path = Path(path)
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "wb") as f:
        if callable(data):
            data(f)
        else:
            f.write(data.encode() if isinstance(data, str) else data)
    return path


class Progress:
    """Progress of one job of ``total`` steps: a rich bar, a callback, or nothing.

    >>> with Progress("preprocess", total=10) as bar:  # doctest: +SKIP
    ...     bar.advance(2)
    ...     bar.update(description="writing")

    progress: True for a rich bar (description, bar, done / total, elapsed, ETA; none when
    ``total`` is 0), False for none, or a callback ``(done, total)`` called after every change. transient: the bar disappears when
    the job ends. console: the rich console to draw on (default: a new one on stdout).
    """

    def __init__(
        self,
        description: str,
        total: int,
        progress: ProgressArg = True,
        console: Any = None,
        transient: bool = False,
    ):
        self.description, self.total, self.done = description, int(total), 0
        self._callback = progress if callable(progress) else None
        self._enabled = progress is True and self.total > 0
        self._console, self._transient = console, transient
        self._bar: Any = None
        self._task: Any = None

    def __enter__(self) -> Progress:
        if self._enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._bar = RichProgress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=self._console,
                transient=self._transient,
            )
            self._bar.start()
            self._task = self._bar.add_task(self.description, total=self.total)
        return self

    def advance(self, n: int = 1) -> None:
        """``n`` more steps are done."""
        self.update(completed=self.done + n)

    def update(self, completed: int | None = None, description: str | None = None) -> None:
        """Set the steps done so far and/or the description."""
        if completed is not None:
            self.done = int(completed)
        if description is not None:
            self.description = description
        if self._bar is not None:
            self._bar.update(self._task, completed=self.done, description=self.description)
        if self._callback is not None:
            self._callback(self.done, self.total)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
