"""`topmos demo`: the whole method end to end on a small synthetic world
(:mod:`topmos.pipelines.demo`)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import typer
from rich.console import Console

from topmos.cli.app import app, fail


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("topmos-demo"), "--out", help="folder for everything it makes"),
    quick: bool = typer.Option(
        False, "--quick", help="a shrunken run (about a minute) that only checks the pipeline"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the world, the subset and the training"),
) -> None:
    """Simulate -> preprocess -> pre-train TOP -> fine-tune (TOP vs scratch) -> evaluate.

    Runs on a fresh install in <= 15 minutes on 2 CPU cores and prints the side-by-side table of
    the paper's metrics plus the path of a picture. A smoke test, not the paper's numbers.
    """
    from topmos.pipelines.demo import QUICK, DemoSettings, run_demo

    settings = replace(QUICK if quick else DemoSettings(), seed=seed)
    # a log file or pipe gets a console wide enough for the 5-column table
    console = Console() if sys.stdout.isatty() else Console(width=120)
    try:
        run_demo(out, settings, console=console)
    except (FileExistsError, RuntimeError, ValueError) as exc:
        fail(exc)
