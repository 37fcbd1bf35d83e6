"""`topmos demo`: the whole method end to end on a small synthetic world
(:mod:`topmos.pipelines.demo`)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import typer

from topmos.cli.app import app, console


@app.command("demo")
def demo(
    out: Path = typer.Option(Path("topmos-demo"), "--out", help="folder for everything it makes"),
    quick: bool = typer.Option(
        False, "--quick", help="a shrunken run (about a minute) that only checks the pipeline"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the world, the subset and the training"),
) -> None:
    """Simulate -> preprocess -> pre-train TOP -> fine-tune (TOP vs scratch) -> evaluate.

    About 4.5 minutes on 2 idle CPU cores (4.4 measured on an Intel Xeon VM; a loaded machine
    takes several times longer: docs/benchmarks.md); prints the side-by-side table of
    the paper's metrics plus the path of a picture. A smoke test, not the paper's numbers.
    """
    from topmos.pipelines.demo import QUICK, DemoSettings, run_demo

    settings = replace(QUICK if quick else DemoSettings(), seed=seed)
    # a log file or pipe gets a console wide enough for the 5-column table
    run_demo(out, settings, console=console() if sys.stdout.isatty() else console(width=120))
