"""The store of a reproduction: what its finished stages leave that is small and still needed,
kept in a folder that can be committed, so that a run resumed on a fresh machine (a new session,
an empty ``--out``) skips every finished stage.

Layout: ``STORE/<kind>/<key>/`` (the stage folders' own layout) with the stage's ``done.json``
and the files :func:`kept_files` keeps:

* ``simulate``, ``external``, ``preprocess``: the record only; the data are regenerated from
  their settings when a stage still to run reads them (identified by their key, so the
  regenerated data do not make the finished dependants stale);
* ``pretrain``: the loss logs (``run/csv``; the curve is in the record too), not the
  checkpoints: the encoder export is what the fine-tuning reads;
* ``export``: the encoder weights (``encoder.pt``);
* ``finetune``: the selection (``selection.json``, the validation history) and the few-shot split
  (``fewshot.json``), plus the checkpoints a consumer of the plan declared it reads
  (:meth:`~topmos.reproduce.dag.Plan.need`: the qualitative panel's IoU_w/o checkpoints); the
  other checkpoints go once the run is evaluated;
* ``evaluate``, ``cdf``, ``qualitative``, ``report``: every file (metrics, per-scan counts for the
  bootstrap, the size census, the pictures, the report).

A stage is saved to the store as it finishes (and when a run finds a stage done that the store
lacks). Restoring copies the kept files back into ``OUT/stages/<kind>/<key>/`` and lists what was
left out in ``.pruned.json``; such a stage counts as done for every dependant that is done or
reads only kept outputs, and runs again (in the same folder, under the same key) otherwise.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from topmos.io import atomic_write
from topmos.reproduce.dag import DONE, PRUNED, Plan, _paths, read_json

#: kinds whose record alone is kept
RECORD_ONLY = frozenset({"simulate", "external", "preprocess"})


def kept_files(record: dict[str, Any], extra_outputs: set[str] = frozenset()) -> list[str]:
    """The files of a finished stage's record the store keeps (module docstring)."""
    kind = record.get("kind")
    files = list((record.get("files") or {}).keys())
    if kind in RECORD_ONLY:
        return []
    if kind == "pretrain":
        return [f for f in files if f.startswith("run/csv/")]
    if kind == "finetune":
        outputs = record.get("outputs", {})
        names = {"selection", "fewshot", *extra_outputs}
        want = {p for n in names if n in outputs for p in _paths(outputs[n])}
        return [f for f in files if f in want]
    return files


class Store:
    """A store folder (module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def folder(self, kind: str, key: str) -> Path:
        return self.root / kind / key

    def extra_outputs(self, plan: Plan, name: str) -> set[str]:
        """The outputs of ``name`` its consumers in ``plan`` declared they read."""
        out: set[str] = set()
        for (consumer, dep), names in plan.needs.items():
            if dep == name and consumer in plan:
                out |= names
        return out

    def has(self, plan: Plan, name: str) -> bool:
        rec = read_json(self.folder(plan.stages[name].kind, plan.key(name)) / DONE)
        return rec is not None and rec.get("key") == plan.key(name)

    def save(self, plan: Plan, name: str) -> Path | None:
        """Copy the finished stage ``name`` (its record and kept files) into the store; None when
        the stage has no record."""
        src = plan.folder(name)
        rec = read_json(src / DONE)
        if rec is None or rec.get("key") != plan.key(name):
            return None
        dst = self.folder(rec["kind"], rec["key"])
        old = read_json(dst / DONE)
        keep = kept_files(rec, self.extra_outputs(plan, name))
        if old is not None and old.get("run_id") == rec.get("run_id"):
            if all((dst / f).is_file() for f in keep):
                return dst  # already there
        if dst.exists():
            shutil.rmtree(dst)
        dst.mkdir(parents=True)
        for rel in keep:
            if (src / rel).is_file():
                (dst / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / rel, dst / rel)
        atomic_write(dst / DONE, json.dumps(rec, indent=1))
        return dst

    def restore(self, plan: Plan, name: str) -> bool:
        """Copy the stored stage ``name`` into its folder of ``plan`` (its done record last),
        listing the files the store does not hold in ``.pruned.json``; False when the store has
        no record under the stage's key."""
        kind, key = plan.stages[name].kind, plan.key(name)
        src = self.folder(kind, key)
        rec = read_json(src / DONE)
        if rec is None or rec.get("key") != key:
            return False
        dst = plan.folder(name)
        dst.mkdir(parents=True, exist_ok=True)
        (dst / DONE).unlink(missing_ok=True)
        pruned = []
        for rel, size in (rec.get("files") or {}).items():
            f = src / rel
            if f.is_file() and f.stat().st_size == size:
                (dst / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, dst / rel)
            elif not ((dst / rel).is_file() and (dst / rel).stat().st_size == size):
                pruned.append(rel)
        atomic_write(dst / PRUNED, json.dumps({"files": sorted(pruned)}, indent=1))
        atomic_write(dst / DONE, json.dumps(rec, indent=1))
        return True

    def records(self) -> Iterator[dict[str, Any]]:
        """Every done record in the store."""
        if not self.root.is_dir():
            return
        for f in sorted(self.root.glob(f"*/*/{DONE}")):
            rec = read_json(f)
            if rec is not None:
                yield rec


def previous_records(out: Path, store: Store | None) -> dict[str, list[dict[str, Any]]]:
    """Stage name -> the done records found under ``OUT/stages`` and in the store (for a
    deliberate resume across a code change, :class:`~topmos.reproduce.dag.Plan`)."""
    found: dict[str, list[dict[str, Any]]] = {}
    for f in sorted((Path(out) / "stages").glob(f"*/*/{DONE}")):
        rec = read_json(f)
        if rec is not None and "name" in rec:
            found.setdefault(rec["name"], []).append(rec)
    if store is not None:
        for rec in store.records():
            if "name" in rec:
                found.setdefault(rec["name"], []).append(rec)
    return found
