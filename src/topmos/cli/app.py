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


def alias(new: Any, old: Any, name: str, old_name: str, default: Any = None) -> Any:
    """The value of option ``name``, or of its hidden old spelling ``old_name`` (kept for one
    release); giving both different values (``new`` not its ``default``) is a usage error."""
    if old is None:
        return new
    if new != default and new != old:
        raise typer.BadParameter(f"{name} and its old spelling {old_name} disagree; give {name}")
    return old


def device_of(accelerator: str) -> str:
    """``--accelerator cpu|gpu|auto`` (the training commands' word) as a torch device string for
    inference (``gpu`` -> ``cuda``; ``cuda``/``cuda:N`` from the old ``--device`` pass through)."""
    if accelerator == "gpu":
        return "cuda"
    if accelerator in ("cpu", "auto") or accelerator.startswith("cuda"):
        return accelerator
    raise typer.BadParameter(
        f"unknown accelerator {accelerator!r}; use cpu, gpu or auto", param_hint="--accelerator"
    )


def data_options(pairs: list[str] | None) -> list[tuple[str, Any]]:
    """``-o KEY=VALUE`` reader options of a training command as ``data.options.KEY`` overrides."""
    return [(f"data.options.{k}", v) for k, v in reader_options(pairs).items()]


def warn_paper_on_cpu(profile: str, accelerator: str) -> None:
    """One warning line when the ``paper`` profile (GPU-sized: the full plan, batch and loader
    workers) is about to train on a CPU, pointing to the CPU profile."""
    if profile != "paper" or accelerator not in ("auto", "cpu"):
        return
    import torch

    if accelerator == "cpu" or not torch.cuda.is_available():
        typer.echo(
            "warning: --profile paper (the default) is the paper's GPU setting: on this CPU it "
            "is very slow; --profile cpu-small runs in minutes",
            err=True,
        )
