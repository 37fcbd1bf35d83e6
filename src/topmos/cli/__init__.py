"""The ``topmos`` command line. Each module below registers its commands on :data:`app`."""

from __future__ import annotations

import typer

from topmos import __version__
from topmos.cli.app import app


@app.command()
def version() -> None:
    """Print the topmos version and the sparse-convolution engines available."""
    import importlib.util

    typer.echo(f"topmos {__version__}")
    typer.echo(f"spconv available: {importlib.util.find_spec('spconv') is not None}")


def main() -> None:
    from topmos.allocator import tune_cpu_allocator

    tune_cpu_allocator()  # TOPMOS_ALLOCATOR=tuned: reuse freed activations (topmos.allocator)
    app()


# Command modules, in pipeline order (import order = order in --help).
# isort: off
from topmos.cli import simulate as _simulate  # noqa: E402,F401
from topmos.cli import data as _data  # noqa: E402,F401
from topmos.cli import overlap as _overlap  # noqa: E402,F401
from topmos.cli import pretrain as _pretrain  # noqa: E402,F401
from topmos.cli import finetune as _finetune  # noqa: E402,F401
from topmos.cli import own as _own  # noqa: E402,F401
from topmos.cli import demo as _demo  # noqa: E402,F401
from topmos.cli import reproduce as _reproduce  # noqa: E402,F401
# isort: on
