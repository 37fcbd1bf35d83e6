"""Code fingerprints of the stage kinds: which topmos source a stage runs, hashed into its key.

Rule (static, from the source text, no import executed): the code of a stage kind is

* the stage function in :mod:`topmos.reproduce.stages` (``STAGE_KINDS[kind]``) and every
  module-level function or class of that file it refers to, transitively (their source text);
* every topmos module those definitions import (inside the function too: the stages import
  their pipelines lazily), and every topmos module those import, transitively
  (``import topmos.a.b`` and ``from topmos.a import b`` reach the module ``topmos.a.b``;
  ``from topmos.a import Name`` reaches the package ``topmos.a``, i.e. its ``__init__.py``; a
  package's ``__init__`` is not added just because a submodule of it is imported);
* the YAML profiles under ``topmos/config`` are not hashed: their resolved values are in every
  stage's settings already.

The fingerprint is the SHA-256 of the sorted ``(module name, source bytes)`` pairs and the
definitions' source, so a change to any file a stage kind reaches changes that kind's fingerprint
and, through the stage keys (:func:`topmos.reproduce.dag.stage_key`), the keys of its stages and
of every stage downstream. Third-party packages (torch, numpy, ...) are not in it; the report
names their versions.
"""

from __future__ import annotations

import ast
import hashlib
import re
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path

import topmos

PACKAGE_ROOT = Path(topmos.__file__).resolve().parent
STAGES_MODULE = "topmos.reproduce.stages"


def module_files(root: Path) -> dict[str, Path]:
    """Module name -> file of every ``.py`` file under the package folder ``root``
    (``topmos/``); a package is named by its folder and maps to its ``__init__.py``."""
    out: dict[str, Path] = {}
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _imports(tree: ast.AST, module: str, is_package: bool, known: set[str]) -> set[str]:
    """The topmos modules an AST imports (anywhere in it)."""
    found: set[str] = set()
    base = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name in known:
                    found.add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = base.split(".")
                head = parts[: len(parts) - (node.level - 1)]
                src = ".".join([*head, *([node.module] if node.module else [])])
            else:
                src = node.module or ""
            for a in node.names:
                sub = f"{src}.{a.name}"
                if sub in known:
                    found.add(sub)
                elif src in known:
                    found.add(src)
    return found


_FROM = re.compile(r"^[ \t]*from[ \t]+([.\w]+)[ \t]+import[ \t]+(\([^)]*\)|[^\n]*)", re.M)
_IMPORT = re.compile(r"^[ \t]*import[ \t]+([^\n]*)", re.M)


def _imports_text(src: str, module: str, is_package: bool, known: set[str]) -> set[str]:
    """The topmos modules a source text imports, read from its import lines (anywhere, inside
    functions too). A line that only looks like an import (in a docstring) can add a module,
    never drop one: the rule errs on the coarse side."""
    found: set[str] = set()
    base = module if is_package else module.rpartition(".")[0]
    for m in _IMPORT.finditer(src):
        for part in m.group(1).split("#")[0].split(","):
            name = part.strip().split(" ")[0]
            if name in known:
                found.add(name)
    for m in _FROM.finditer(src):
        src_mod, names = m.group(1), m.group(2)
        if src_mod.startswith("."):
            level = len(src_mod) - len(src_mod.lstrip("."))
            parts = base.split(".")
            head = parts[: len(parts) - (level - 1)]
            rest = src_mod.lstrip(".")
            src_mod = ".".join([*head, *([rest] if rest else [])])
        names = re.sub(r"#[^\n]*", "", names).strip("()")
        for part in names.split(","):
            name = part.strip().split(" ")[0]
            if not name:
                continue
            sub = f"{src_mod}.{name}"
            if sub in known:
                found.add(sub)
            elif src_mod in known:
                found.add(src_mod)
    return found


@lru_cache(maxsize=8)
def _graph(root: Path, stamp: tuple[tuple[str, int, int], ...]) -> dict[str, tuple[bytes, set]]:
    """Module -> (source bytes, imported topmos modules); ``stamp`` invalidates the cache."""
    files = module_files(root)
    known = set(files)
    out: dict[str, tuple[bytes, set]] = {}
    for name, f in files.items():
        src = f.read_bytes()
        text = src.decode("utf-8", errors="replace")
        out[name] = (src, _imports_text(text, name, f.name == "__init__.py", known))
    return out


def _stamp(root: Path) -> tuple[tuple[str, int, int], ...]:
    return tuple(
        (str(f), f.stat().st_mtime_ns, f.stat().st_size) for f in sorted(root.rglob("*.py"))
    )


def closure(
    roots: Iterable[str],
    root: Path = PACKAGE_ROOT,
    stamp: tuple[tuple[str, int, int], ...] | None = None,
) -> set[str]:
    """Every topmos module reached from ``roots`` by imports (themselves included)."""
    graph = _graph(root, stamp or _stamp(root))
    seen: set[str] = set()
    stack = [r for r in roots if r in graph]
    while stack:
        m = stack.pop()
        if m in seen:
            continue
        seen.add(m)
        stack.extend(graph[m][1] - seen)
    return seen


@lru_cache(maxsize=8)
def _stages_index(
    root: Path, stamp: tuple[tuple[str, int, int], ...]
) -> dict[str, tuple[str, set[str], set[str]]]:
    """Module-level name of the stages module -> (its source text, the module-level names it
    refers to, the topmos modules it imports or uses through the module's own imports)."""
    graph = _graph(root, stamp)
    src = graph[STAGES_MODULE][0].decode()
    lines = src.splitlines(keepends=True)
    tree = ast.parse(src)
    known = set(graph)
    nodes: dict[str, ast.AST] = {}
    top_imports: dict[str, set[str]] = {}  # imported name -> modules
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.ClassDef | ast.AsyncFunctionDef):
            nodes[node.name] = node
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                if isinstance(t, ast.Name):
                    nodes[t.id] = node
        elif isinstance(node, ast.Import | ast.ImportFrom):
            mods = _imports(node, STAGES_MODULE, False, known)
            for a in node.names:
                top_imports[(a.asname or a.name).split(".")[0]] = mods
    out: dict[str, tuple[str, set[str], set[str]]] = {}
    for name, node in nodes.items():
        text = "".join(lines[node.lineno - 1 : node.end_lineno])  # type: ignore[attr-defined]
        refs: set[str] = set()
        mods = _imports(node, STAGES_MODULE, False, known)
        for sub in ast.walk(node):
            if isinstance(sub, ast.Name):
                if sub.id in nodes and sub.id != name:
                    refs.add(sub.id)
                mods |= top_imports.get(sub.id, set())
        out[name] = (text, refs, mods)
    return out


def _stage_definitions(
    root: Path, function: str, stamp: tuple[tuple[str, int, int], ...] | None = None
) -> tuple[list[str], set[str]]:
    """Source of ``function`` in the stages module and of the module-level definitions it
    refers to (transitively), and the topmos modules they import (module docstring)."""
    index = _stages_index(root, stamp or _stamp(root))
    if function not in index:
        raise ValueError(f"{STAGES_MODULE}: no module-level definition {function!r}")
    sources, modules, seen, stack = [], set(), set(), [function]
    while stack:
        name = stack.pop()
        if name in seen:
            continue
        seen.add(name)
        text, refs, mods = index[name]
        sources.append(text)
        modules |= mods
        stack.extend(refs - seen)
    return sorted(sources), modules


def kind_fingerprint(
    kind: str,
    function: str,
    root: Path = PACKAGE_ROOT,
    stamp: tuple[tuple[str, int, int], ...] | None = None,
) -> str:
    """The fingerprint (hex, 16 characters) of a stage kind run by ``function`` of the stages
    module (module docstring)."""
    stamp = stamp or _stamp(root)
    graph = _graph(root, stamp)
    sources, roots = _stage_definitions(root, function, stamp)
    reached = closure(roots, root, stamp)
    h = hashlib.sha256(f"kind:{kind}\n".encode())
    for s in sources:
        h.update(b"def\0" + s.encode() + b"\0")
    # the stages module itself only when another module imports it (then all of it counts)
    for m in sorted(reached):
        h.update(b"module\0" + m.encode() + b"\0" + graph[m][0])
    return h.hexdigest()[:16]


def kind_modules(function: str, root: Path = PACKAGE_ROOT) -> list[str]:
    """The topmos modules a stage function reaches (for the docs and the tests)."""
    _, roots = _stage_definitions(root, function)
    return sorted(closure(roots, root))


def code_fingerprints(root: Path = PACKAGE_ROOT) -> dict[str, str]:
    """Stage kind -> fingerprint, for every kind of :data:`~topmos.reproduce.stages.STAGE_KINDS`
    (the stage functions are looked up by name in the source under ``root``)."""
    from topmos.reproduce.stages import STAGE_KINDS

    stamp = _stamp(root)
    return {k: kind_fingerprint(k, fn.__name__, root, stamp) for k, fn in STAGE_KINDS.items()}
