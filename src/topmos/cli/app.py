"""The typer application object shared by every command module, and their small helpers.

Command modules import their pipeline inside the command function: ``topmos --help`` and typos
then answer at once instead of after loading torch and Lightning (seconds).
"""

from __future__ import annotations

from typing import Any, NoReturn

import typer
import yaml

app = typer.Typer(
    name="topmos",
    help=(
        "TOP: temporal overlapping prediction for LiDAR moving object segmentation.\n\n"
        "simulate -> preprocess -> pretrain -> finetune -> evaluate; `topmos demo` runs all of it."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)


@app.callback()
def _root() -> None:
    """TOP: temporal overlapping prediction for LiDAR moving object segmentation."""


def fail(exc: Exception | str, code: int = 1) -> NoReturn:
    """Print a one-line error (on stderr) and end the command with exit code ``code``."""
    typer.echo(f"error: {exc}", err=True)
    raise typer.Exit(code)


def reader_options(pairs: list[str] | None) -> dict[str, object]:
    """``--option KEY=VALUE`` pairs for a dataset reader; values are parsed as YAML."""
    out: dict[str, object] = {}
    for item in pairs or []:
        if "=" not in item:
            raise typer.BadParameter(f"{item!r}: expected KEY=VALUE (e.g. version=v1.0-mini)")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def bad_config(exc: Exception, param_hint: str | None = None) -> typer.BadParameter:
    """A usage error (exit code 2) from a config error: the message without pydantic's framing."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        msgs = [str(e.get("msg", "")).removeprefix("Value error, ") for e in errors()]
        return typer.BadParameter("; ".join(msgs), param_hint=param_hint)
    return typer.BadParameter(str(exc), param_hint=param_hint)


def typed(**fields: Any) -> list[tuple[str, Any]]:
    """``(dotted key, value)`` overrides of the options a user gave (``None``: not given); the
    keyword ``a__b`` is the key ``a.b``."""
    return [(k.replace("__", "."), v) for k, v in fields.items() if v is not None]
