"""The typer application object shared by every command module."""

from __future__ import annotations

import typer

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
