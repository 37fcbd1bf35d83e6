"""The stage graph of a reproduction: stages keyed by what they compute, folders, done markers.

A :class:`Stage` is one unit of work (simulate a dataset, pre-train one method, fine-tune one
(task, init, fraction, seed), evaluate it, ...): its ``kind`` names the function that runs it
(:data:`topmos.reproduce.stages.STAGE_KINDS`), ``params`` hold everything that decides its result
(resolved configs, sizes, seeds; JSON), and ``deps`` map an input role (``data``, ``init``, ...)
to the stage that provides it. Its **key** is the SHA-256 of its kind, its params and the keys of
its inputs, so a changed setting changes the key of the stage that uses it and, through the input
keys, of every stage downstream, and nothing else. Settings that only change how fast a stage runs
(threads, loader workers, progress bars) are kept out of ``params``.

Folder of a stage: ``OUT/stages/<kind>/<key>/`` with

    spec.json    what to run (kind, params, the input folders); written before it starts
    done.json    written last, atomically: outputs (files relative to the folder, with sizes),
                 info (numbers for the report), wall and CPU seconds, host, versions
    log.txt      everything the stage printed
    .lock        held (flock) while a process runs the stage

A stage is **done** when its ``done.json`` names its key and every output file it lists exists with
the recorded size (:func:`is_done`); otherwise it runs (again), and each kind resumes what it can
from its folder (a pre-training or fine-tuning run continues from its ``last.ckpt``).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import time
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from topmos.io import atomic_write

STAGES_DIR = "stages"
SPEC = "spec.json"
DONE = "done.json"
LOG = "log.txt"
LOCK = ".lock"


@dataclass(frozen=True)
class Stage:
    """One node of the graph (module docstring). ``cost``: estimated seconds on one core of an
    idle machine, or on one GPU (for the plan and the ETA; NaN: no benchmark to estimate it
    from); ``gpus``: devices a cluster job should request; ``units``: the work it does (steps,
    scans), printed by the plan. None of the three enters the key."""

    name: str
    kind: str
    params: dict[str, Any]
    deps: dict[str, str] = field(default_factory=dict)
    cost: float = 1.0
    gpus: int = 0
    units: dict[str, float] = field(default_factory=dict)  # steps, scans, ... (for the plan)


def canonical(obj: Any) -> str:
    """Deterministic JSON text of ``obj`` (sorted keys, no spaces); floats keep repr precision."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)


class Plan:
    """Stages by name, in insertion order; every dependency must be added before its users."""

    def __init__(self, out: str | Path) -> None:
        self.out = Path(out)
        self.stages: dict[str, Stage] = {}
        self._keys: dict[str, str] = {}

    def add(self, stage: Stage) -> Stage:
        """Add ``stage``; adding the same name again must give the same stage (shared stages of
        several experiments), a different one is an error."""
        missing = [d for d in stage.deps.values() if d not in self.stages]
        if missing:
            raise ValueError(f"stage {stage.name}: unknown inputs {missing} (add them first)")
        key = stage_key(stage, {r: self._keys[d] for r, d in stage.deps.items()})
        if stage.name in self.stages:
            if self._keys[stage.name] != key:
                raise ValueError(f"stage {stage.name} added twice with different settings")
            return self.stages[stage.name]
        self.stages[stage.name] = stage
        self._keys[stage.name] = key
        return stage

    def __contains__(self, name: str) -> bool:
        return name in self.stages

    def __iter__(self) -> Iterator[Stage]:
        return iter(self.stages.values())

    def __len__(self) -> int:
        return len(self.stages)

    def key(self, name: str) -> str:
        return self._keys[name]

    def folder(self, name: str) -> Path:
        stage = self.stages[name]
        return self.out / STAGES_DIR / stage.kind / self._keys[name]

    def dependants(self, names: Iterable[str]) -> set[str]:
        """Every stage that depends, directly or not, on one of ``names`` (not those)."""
        found: set[str] = set()
        frontier = set(names)
        while frontier:
            nxt = {s.name for s in self if set(s.deps.values()) & frontier} - found
            found |= nxt
            frontier = nxt
        return found

    def subset(self, names: Iterable[str]) -> Plan:
        """The plan of ``names`` and everything they depend on."""
        want: set[str] = set()
        stack = list(names)
        while stack:
            n = stack.pop()
            if n not in want:
                want.add(n)
                stack.extend(self.stages[n].deps.values())
        sub = Plan(self.out)
        for s in self:
            if s.name in want:
                sub.add(s)
        return sub

    def spec(self, name: str) -> dict[str, Any]:
        """What a worker needs to run the stage (written to ``spec.json``)."""
        s = self.stages[name]
        return {
            "name": s.name,
            "kind": s.kind,
            "key": self._keys[name],
            "params": s.params,
            "inputs": {r: str(self.folder(d)) for r, d in s.deps.items()},
            "input_keys": {r: self._keys[d] for r, d in s.deps.items()},
        }

    def to_json(self) -> dict[str, Any]:
        return {
            s.name: {
                "kind": s.kind,
                "key": self._keys[s.name],
                "folder": str(self.folder(s.name).relative_to(self.out)),
                "deps": s.deps,
                "cost_s": s.cost,
            }
            for s in self
        }


def stage_key(stage: Stage, input_keys: Mapping[str, str]) -> str:
    """SHA-256 (hex, 20 characters) of the stage's kind, params and its inputs' keys by role."""
    text = canonical({"kind": stage.kind, "params": stage.params, "inputs": dict(input_keys)})
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON object in ``path``, or None when it is missing or unreadable."""
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def is_done(folder: Path, key: str) -> bool:
    """The stage in ``folder`` finished with this key and its outputs are all there, unchanged in
    size."""
    done = read_json(Path(folder) / DONE)
    if done is None or done.get("key") != key:
        return False
    for rel, size in (done.get("files") or {}).items():
        p = Path(folder) / rel
        try:
            if p.stat().st_size != size:
                return False
        except OSError:
            return False
    return True


def done_record(folder: Path) -> dict[str, Any]:
    """The ``done.json`` of a finished stage (KeyError-like ValueError when it has none)."""
    done = read_json(Path(folder) / DONE)
    if done is None:
        raise ValueError(f"{folder}: the stage has not finished (no readable {DONE})")
    return done


def files_of(folder: Path, outputs: Mapping[str, Any]) -> dict[str, int]:
    """Sizes of the output files a stage lists (a folder output lists every file under it)."""
    sizes: dict[str, int] = {}
    for rel in _paths(outputs):
        p = Path(folder) / rel
        if p.is_dir():
            for f in sorted(p.rglob("*")):
                if f.is_file() and not f.name.startswith("."):
                    sizes[str(f.relative_to(folder))] = f.stat().st_size
        elif p.is_file():
            sizes[str(rel)] = p.stat().st_size
        else:
            raise FileNotFoundError(f"{p}: the stage lists this output but did not write it")
    return sizes


def _paths(outputs: Any) -> Iterator[str]:
    if isinstance(outputs, str):
        yield outputs
    elif isinstance(outputs, Mapping):
        for v in outputs.values():
            yield from _paths(v)
    elif isinstance(outputs, list | tuple):
        for v in outputs:
            yield from _paths(v)


def write_done(
    folder: Path,
    spec: Mapping[str, Any],
    outputs: Mapping[str, Any],
    info: Mapping[str, Any],
    wall_s: float,
    cpu_s: float,
    started: float,
) -> dict[str, Any]:
    """Write ``done.json`` (atomically, last) and return it."""
    record = {
        "name": spec["name"],
        "kind": spec["kind"],
        "key": spec["key"],
        "input_keys": spec.get("input_keys", {}),
        "outputs": dict(outputs),
        "files": files_of(folder, outputs),
        "info": dict(info),
        "wall_s": wall_s,
        "cpu_s": cpu_s,
        "started": started,
        "finished": time.time(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }
    atomic_write(Path(folder) / DONE, json.dumps(record, indent=1, allow_nan=False, default=str))
    return record


class StageBusy(RuntimeError):
    """Another process holds the stage's lock."""


@contextmanager
def stage_lock(folder: Path) -> Iterator[None]:
    """Hold the stage's ``.lock`` (flock, released when the process dies); StageBusy if another
    process holds it."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            raise StageBusy(f"{folder}: another process is running this stage") from exc
        yield
    finally:
        os.close(fd)


def is_locked(folder: Path) -> bool:
    """Whether a process holds the stage's lock right now."""
    path = Path(folder) / LOCK
    if not path.exists():
        return False
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False
