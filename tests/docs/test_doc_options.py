"""No page names an option that does not exist: every `--option` written after a `topmos
<command>` in README.md and docs/*.md is one of that command's visible options, and every
`--set KEY=VALUE` key is a setting of the configs (or of the simulator's WorldConfig)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import typer
import typer.core

from topmos.cli import app
from topmos.config import build
from topmos.data.simulator import WorldConfig

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: a command written on one line: `topmos CMD [SUB] args...` up to a backtick, comment or `&&`
COMMAND = re.compile(r"(?:^|[`\s(])topmos ([a-z][a-z-]*)((?: [^`#\n&|;)]*)?)")
OPTION = re.compile(r"(?<![\w-])(--[a-z][a-z0-9-]*)")
SET_KEY = re.compile(r"--set[ =]([a-z_][a-z0-9_.]*)=([^\s`),;]*)")
PLACEHOLDERS = {"key", "KEY", "a.b"}


def _commands() -> dict[str, Any]:
    group = typer.main.get_command(app)
    out: dict[str, Any] = {}
    for name, cmd in group.commands.items():  # type: ignore[attr-defined]
        if hasattr(cmd, "commands"):  # a group (typer vendors click: no isinstance)
            for sub, c in cmd.commands.items():
                out[f"{name} {sub}"] = c
        out[name] = cmd
    return out


def _visible(cmd: Any) -> set[str]:
    opts = {"--help"}
    for p in cmd.params:
        if isinstance(p, typer.core.TyperOption) and not p.hidden:
            opts.update(o for o in (*p.opts, *p.secondary_opts) if o.startswith("--"))
    return opts


def _mentions() -> list[tuple[str, int, str, str]]:
    """(page, line, command, option) for every option written after a topmos command."""
    cmds = _commands()
    found = []
    for page in PAGES:
        for n, line in enumerate(page.read_text().splitlines(), 1):
            for m in COMMAND.finditer(line):
                name, rest = m.group(1), m.group(2) or ""
                sub = rest.split()[0] if rest.split() else ""
                if f"{name} {sub}" in cmds:
                    name, rest = f"{name} {sub}", rest.split(sub, 1)[1]
                if name not in cmds:  # prose ("topmos reads ..."), unless options follow
                    if OPTION.search(rest):
                        found.append((page.name, n, name, "<no such command>"))
                    continue
                found += [(page.name, n, name, o) for o in OPTION.findall(rest)]
    return found


def test_documented_options_exist():
    cmds = _commands()
    mentions = _mentions()
    assert len(mentions) > 60  # the pages do show commands (the pattern finds them)
    bad = [
        f"{page}:{n}: topmos {name} {opt}"
        for page, n, name, opt in mentions
        if opt == "<no such command>" or opt not in _visible(cmds[name])
    ]
    assert not bad, "options the CLI does not have:\n" + "\n".join(bad)


def _has_key(tree: Any, key: str) -> bool:
    node = tree
    for part in key.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, dict) and "options" in key.split(".")[:2]:
            return True  # reader options are free-form (data.options.KEY)
        else:
            return False
    return True


def _accepted(key: str, value: str) -> bool:
    """Whether some command's config takes ``--set key=value`` (the simulator's WorldConfig,
    pretrain with any method incl. its pretext section, finetune, preprocess)."""
    from topmos.pretext.registry import pretext_settings

    if value.startswith(("<", "...")) or not value:  # a placeholder value: the key must exist
        trees = [WorldConfig().model_dump(), build("finetune", "paper").model_dump()]
        trees += [
            build("pretrain", "paper").model_dump(),
            build("preprocess", "paper").model_dump(),
        ]
        return any(_has_key(t, key) for t in trees)
    parts = key.split(".")  # `reproduce --set finetune.KEY` / `pretrain.METHOD.KEY`
    if parts[0] == "finetune" and len(parts) > 1:
        key = ".".join(parts[1:])
    elif parts[0] == "pretrain" and len(parts) > 2:
        key = ".".join(parts[2:])
    item = f"{key}={value}"
    try:
        WorldConfig.load(None, [item])
        return True
    except Exception:  # noqa: BLE001 - not a world setting; try the configs
        pass
    for kind, profile, method in [
        ("finetune", "paper", None), ("finetune", "kitti", None), ("preprocess", "paper", None),
        *[("pretrain", "paper", m) for m in ("top", "also", "occ4d", "uno")],
    ]:  # fmt: skip
        try:
            extra = [("method", method)] if method else []
            cfg = build(kind, profile, None, [item, *extra])
            if kind == "pretrain":
                pretext_settings(cfg)
            return True
        except Exception:  # noqa: BLE001 - rejected by this config; try the next
            continue
    return False


def test_documented_set_keys_exist():
    found = []
    for page in PAGES:
        for n, line in enumerate(page.read_text().splitlines(), 1):
            found += [(page.name, n, k, v) for k, v in SET_KEY.findall(line)]
    assert len(found) > 5
    bad = [
        f"{p}:{n}: --set {k}={v}"
        for p, n, k, v in found
        if k not in PLACEHOLDERS and not _accepted(k, v)
    ]
    assert not bad, "--set settings no config takes:\n" + "\n".join(bad)


def test_the_check_would_catch_a_wrong_option():
    """The old README spelling --set data.version=... is no key; show --seq is hidden."""
    cmds = _commands()
    assert "--seq" not in _visible(cmds["show"]) and "--sequence" in _visible(cmds["show"])
    assert not _accepted("data.version", "v1.0-trainval")
    assert _accepted("data.options.version", "v1.0-trainval")
    assert not _accepted("optim.lr_max", "fast")  # a bad value is caught too
