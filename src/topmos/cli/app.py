"""The typer application object shared by every command module."""

from __future__ import annotations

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


def reader_options(pairs: list[str] | None) -> dict[str, object]:
    """``--option KEY=VALUE`` pairs for a dataset reader; values are parsed as YAML."""
    out: dict[str, object] = {}
    for item in pairs or []:
        if "=" not in item:
            raise typer.BadParameter(f"{item!r}: expected KEY=VALUE (e.g. version=v1.0-mini)")
        k, v = item.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out
