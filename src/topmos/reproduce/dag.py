"""The stage graph of a reproduction: stages keyed by what they compute, folders, done markers.

A :class:`Stage` is one unit of work (simulate a dataset, pre-train one method, fine-tune one
(task, init, fraction, seed), evaluate it, ...): its ``kind`` names the function that runs it
(:data:`topmos.reproduce.stages.STAGE_KINDS`), ``params`` hold everything that decides its result
(resolved configs, sizes, seeds; JSON), and ``deps`` map an input role (``data``, ``init``, ...)
to the stage that provides it. Its **key** is the SHA-256 of its kind, its params, the keys of
its inputs and the fingerprint of the code its kind runs (:mod:`topmos.reproduce.code`), so a
changed setting or a changed source file changes the key of the stage that uses it and, through
the input keys, of every stage downstream, and nothing else. Settings that only change how fast
a stage runs (threads, loader workers, progress bars) are kept out of ``params``. Its **settings
key** is the same hash without the code (a deliberate resume across a code change matches on it,
:class:`Plan`).

Folder of a stage: ``OUT/stages/<kind>/<key>/`` with

    spec.json    what to run (kind, params, the input folders); written before it starts
    done.json    written last, atomically: outputs (files relative to the folder, with sizes),
                 info (numbers for the report), wall and CPU seconds, host, the code
                 fingerprint, a run id, and the identity of each input it read
    log.txt      everything the stage printed
    .lock        held (flock) while a process runs the stage

A stage is **done** when its ``done.json`` names its key, every output file it lists exists with
the recorded size (:func:`is_done`) and each input is still the run it read (:func:`identity`: a
run id, so an input that ran again makes its dependants stale; the data kinds of
:data:`BY_KEY`, regenerated from their settings, are identified by their key); otherwise it runs
(again), and each kind resumes what it can from its folder (a pre-training or fine-tuning run
continues from its ``last.ckpt``). A stage restored from a store without its large files
(:mod:`topmos.reproduce.store`) is done for the dependants that are done or need only what was
kept (:func:`topmos.reproduce.runner.prepare`).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import socket
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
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
#: files of a restored stage that the store did not keep (written by the restore)
PRUNED = ".pruned.json"
#: kinds whose result is a function of their settings (data): identified by their key, so that
#: regenerating them on another machine does not make every dependant stale
BY_KEY = frozenset({"simulate", "external", "preprocess"})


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
    """Stages by name, in insertion order; every dependency must be added before its users.

    ``code``: stage kind -> code fingerprint (:func:`topmos.reproduce.code.code_fingerprints`),
    hashed into the keys; None: keys of settings and inputs only. ``accept_code``: kinds (or
    ``"all"``) whose stages may keep a finished run made with other code: when ``previous(name)``
    (done records found in the folders and the store) holds one with the same settings key and
    the same input keys, the stage takes that run's key and code, recorded in
    :attr:`accepted` (stage name -> the code it ran with); stages downstream then key on it.
    ``needs``: (consumer, input) -> the output names the consumer reads (default: all of them),
    so that an input kept in a store without its other files still serves it."""

    def __init__(
        self,
        out: str | Path,
        code: Mapping[str, str] | None = None,
        accept_code: Iterable[str] = (),
        previous: Callable[[str], list[dict[str, Any]]] | None = None,
    ) -> None:
        self.out = Path(out)
        self.stages: dict[str, Stage] = {}
        self._keys: dict[str, str] = {}
        self._settings: dict[str, str] = {}
        self.code = dict(code) if code is not None else None
        self.codes: dict[str, str | None] = {}
        self.accept_code = set(accept_code)
        self.previous = previous
        self.accepted: dict[str, str | None] = {}
        self.needs: dict[tuple[str, str], set[str]] = {}

    def add(self, stage: Stage) -> Stage:
        """Add ``stage``; adding the same name again must give the same stage (shared stages of
        several experiments), a different one is an error."""
        missing = [d for d in stage.deps.values() if d not in self.stages]
        if missing:
            raise ValueError(f"stage {stage.name}: unknown inputs {missing} (add them first)")
        input_keys = {r: self._keys[d] for r, d in stage.deps.items()}
        settings = stage_key(stage, {r: self._settings[d] for r, d in stage.deps.items()})
        code = None if self.code is None else self.code.get(stage.kind, "unknown")
        key = stage_key(stage, input_keys, code)
        if stage.name in self.stages:
            if self._settings[stage.name] != settings:
                raise ValueError(f"stage {stage.name} added twice with different settings")
            return self.stages[stage.name]
        if self.previous is not None and (
            "all" in self.accept_code or stage.kind in self.accept_code
        ):
            for rec in self.previous(stage.name):
                if (
                    rec.get("key") != key
                    and rec.get("settings_key") == settings
                    and rec.get("input_keys", {}) == input_keys
                ):
                    key, code = rec["key"], rec.get("code")
                    self.accepted[stage.name] = code
                    break
        self.stages[stage.name] = stage
        self._keys[stage.name] = key
        self._settings[stage.name] = settings
        self.codes[stage.name] = code
        return stage

    def need(self, consumer: str, dep: str, outputs: Iterable[str]) -> None:
        """``consumer`` reads only ``outputs`` of its input stage ``dep``."""
        self.needs[(consumer, dep)] = set(outputs)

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
        sub = Plan(self.out, self.code, self.accept_code, self.previous)
        for s in self:
            if s.name in want:
                sub.add(s)
        sub.needs = {k: v for k, v in self.needs.items() if k[0] in want}
        return sub

    def settings_key(self, name: str) -> str:
        return self._settings[name]

    def direct_dependants(self) -> dict[str, list[str]]:
        """Stage -> the stages that read it directly."""
        out: dict[str, list[str]] = {s.name: [] for s in self}
        for s in self:
            for d in s.deps.values():
                out[d].append(s.name)
        return out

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
            "settings_key": self._settings[name],
            "code": self.codes.get(name),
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


def stage_key(stage: Stage, input_keys: Mapping[str, str], code: str | None = None) -> str:
    """SHA-256 (hex, 20 characters) of the stage's kind, params, its inputs' keys by role and,
    when given, the fingerprint of its kind's code."""
    obj: dict[str, Any] = {"kind": stage.kind, "params": stage.params, "inputs": dict(input_keys)}
    if code is not None:
        obj["code"] = code
    return hashlib.sha256(canonical(obj).encode()).hexdigest()[:20]


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON object in ``path``, or None when it is missing or unreadable."""
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def identity(record: Mapping[str, Any]) -> str | None:
    """What identifies a finished run for its dependants: its key for the kinds of
    :data:`BY_KEY`, else its run id (a rerun under the same key gets a new one)."""
    if record.get("kind") in BY_KEY:
        return record.get("key")
    return record.get("run_id")


def missing_files(folder: Path, done: Mapping[str, Any]) -> set[str]:
    """The output files ``done`` lists that are absent from ``folder`` or changed in size."""
    out = set()
    for rel, size in (done.get("files") or {}).items():
        try:
            if (Path(folder) / rel).stat().st_size != size:
                out.add(rel)
        except OSError:
            out.add(rel)
    return out


def pruned_files(folder: Path) -> set[str]:
    """The files a store restore left out of ``folder`` (:data:`PRUNED`)."""
    data = read_json(Path(folder) / PRUNED)
    return set((data or {}).get("files", []))


def inputs_current(done: Mapping[str, Any], inputs: Mapping[str, Path]) -> bool:
    """Every input folder still holds the run ``done`` read (:func:`identity`)."""
    seen = done.get("input_runs")
    if seen is None:
        return not inputs
    for role, folder in inputs.items():
        rec = read_json(Path(folder) / DONE)
        if rec is None or identity(rec) != seen.get(role):
            return False
    return True


def is_done(folder: Path, key: str, inputs: Mapping[str, Path] | None = None) -> bool:
    """The stage in ``folder`` finished with this key, its outputs are all there, unchanged in
    size, and (``inputs``: role -> folder, when given) every input is still the run it read."""
    done = read_json(Path(folder) / DONE)
    if done is None or done.get("key") != key or missing_files(folder, done):
        return False
    return inputs is None or inputs_current(done, inputs)


def has_record(folder: Path, key: str) -> bool:
    """The stage in ``folder`` finished with this key (its files may have been left out by a
    store: enough to read its ``done.json``, e.g. for the report)."""
    done = read_json(Path(folder) / DONE)
    return done is not None and done.get("key") == key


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
    input_runs: Mapping[str, str | None] | None = None,
) -> dict[str, Any]:
    """Write ``done.json`` (atomically, last) and return it."""
    record = {
        "name": spec["name"],
        "kind": spec["kind"],
        "key": spec["key"],
        "settings_key": spec.get("settings_key"),
        "code": spec.get("code"),
        "run_id": uuid.uuid4().hex,
        "input_keys": spec.get("input_keys", {}),
        "input_runs": dict(input_runs or {}),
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
