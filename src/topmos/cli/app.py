"""The typer application object shared by every command module, its error boundary and helpers.

Command modules import their pipeline inside the command function: ``topmos --help`` and typos
then answer at once instead of after loading torch and Lightning (seconds).

The error boundary: every command is registered through :class:`TopmosTyper`, which wraps it so
that a user error (:class:`topmos.errors.UserError`: ``ConfigError``, ``DatasetError``,
``CacheError``, checkpoint errors, bad output paths; or a missing / existing / unreadable file)
prints ONE line ``error: <message naming the file>`` on stderr and exits with code 1; anything
else is a bug and shows its traceback. Messages are written with plain ``typer.echo`` (never
through rich, which would wrap a long path over several lines), and status lines use
:func:`console` (a rich console that does not wrap text either). Click's own usage errors (a
missing argument, an option out of range) are one ``error:`` line too (:class:`OneLineErrors`),
not typer's boxed panel that wraps at the terminal width.
"""

from __future__ import annotations

import functools
import sys
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

import typer
import typer.core
import yaml

from topmos.errors import UserError, one_line

#: operating-system errors that are about the user's files, not bugs
USER_OS_ERRORS = (
    FileNotFoundError,
    FileExistsError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
)


def error_message(exc: BaseException | str) -> str:
    """The one-line message of a user error (an OSError of the system: ``file: reason``; an
    error re-raised from a data-loader worker: the worker's own message)."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        where = f"{exc.filename}" + (f" -> {exc.filename2}" if exc.filename2 else "")
        return one_line(f"{where}: {exc.strerror}")
    text = str(exc)
    if text.startswith("Caught ") and "Original Traceback" in text:  # torch's worker wrapper
        last = [ln for ln in text.splitlines() if ln.strip()][-1]
        name, sep, message = last.partition(": ")
        text = message if sep and "Error" in name else last
    return one_line(text)


def fail(exc: BaseException | str, code: int = 1) -> NoReturn:
    """Print a one-line error (on stderr) and end the command with exit code ``code``."""
    typer.echo(f"error: {error_message(exc)}", err=True)
    raise typer.Exit(code)


def usage(message: str, code: int = 2) -> NoReturn:
    """A bad option value: one line on stderr, exit code 2 (click's code for usage errors)."""
    fail(message, code)


@contextmanager
def _one_line_warnings() -> Iterator[None]:
    """Warnings (dropped NaN points, unverified files, ...) as one ``warning:`` line each."""
    previous = warnings.showwarning

    def show(message: Any, category: Any, filename: str, lineno: int, *rest: Any) -> None:
        typer.echo(f"warning: {one_line(str(message))}", err=True)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous


def boundary(func: Callable[..., Any]) -> Callable[..., Any]:
    """Run a command with the error boundary (module docstring)."""

    @functools.wraps(func)
    def run(*args: Any, **kwargs: Any) -> Any:
        with _one_line_warnings():
            try:
                return func(*args, **kwargs)
            except (UserError, *USER_OS_ERRORS) as exc:
                fail(exc)

    return run


class TopmosTyper(typer.Typer):
    """A ``typer.Typer`` whose commands all run inside :func:`boundary`."""

    def command(self, *args: Any, **kwargs: Any) -> Callable[[Callable[..., Any]], Any]:
        register = super().command(*args, **kwargs)

        def decorate(func: Callable[..., Any]) -> Any:
            register(boundary(func))
            return func

        return decorate


class OneLineErrors(typer.core.TyperGroup):
    """The root command group: a usage error of click (missing argument, bad option value) is
    printed as ``error: <message> (see 'topmos CMD --help')``, one line on stderr, exit code 2;
    help pages keep typer's rich layout."""

    def main(  # type: ignore[override]
        self,
        args: Any = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except typer.TyperException as exc:  # click's exceptions (typer's copy of click)
            code = getattr(exc, "exit_code", 1)
            if type(exc).__name__ == "NoArgsIsHelpError":  # (typer printed the help page)
                if not (typer.core.HAS_RICH and self.rich_markup_mode is not None):
                    exc.show()  # type: ignore[attr-defined]
                sys.exit(code)
            ctx = getattr(exc, "ctx", None)
            hint = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
            typer.echo(f"error: {one_line(exc.format_message())}{hint}", err=True)  # type: ignore[attr-defined]
            sys.exit(code)
        except typer.Abort:
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        # not standalone, typer returns the command's value or the code of its typer.Exit
        sys.exit(code if isinstance(code, int) else 0)


app = TopmosTyper(
    name="topmos",
    cls=OneLineErrors,
    help=(
        "TOP: temporal overlapping prediction for LiDAR moving object segmentation.\n\n"
        "simulate -> preprocess -> pretrain -> finetune -> evaluate; `topmos demo` runs all of it."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,
)


def _print_version(value: bool) -> None:
    if value:
        from topmos import __version__

        typer.echo(f"topmos {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False,
        "--version",
        callback=_print_version,
        is_eager=True,
        help="Print the topmos version and exit.",
    ),
) -> None:
    """TOP: temporal overlapping prediction for LiDAR moving object segmentation."""


def console(width: int | None = None) -> Any:
    """The rich console of a command's status output: text is never wrapped (``soft_wrap``), so
    a line with a long path stays one line; tables still fit the terminal (or ``width``)."""
    from rich.console import Console

    return Console(soft_wrap=True, width=width)


def reader_options(pairs: list[str] | None) -> dict[str, object]:
    """``--option KEY=VALUE`` pairs for a dataset reader; values are parsed as YAML."""
    out: dict[str, object] = {}
    for item in pairs or []:
        if "=" not in item:
            usage(f"--option {item!r}: expected KEY=VALUE (e.g. version=v1.0-mini)")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = yaml.safe_load(v)
        except yaml.YAMLError as exc:
            usage(f"--option {item!r}: the value is not valid YAML ({one_line(exc)})")
    return out


def config_message(exc: Exception) -> str:
    """One line from a pydantic validation error (``field: message; ...``) or any error."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        parts = []
        for e in errors():
            loc = ".".join(str(p) for p in e.get("loc", ()))
            msg = str(e.get("msg", "")).removeprefix("Value error, ")
            parts.append(f"{loc}: {msg}" if loc else msg)
        return "; ".join(parts)
    return one_line(str(exc))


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
        usage(f"{name} and its old spelling {old_name} disagree; give {name}")
    return old


def device_of(accelerator: str) -> str:
    """``--accelerator cpu|gpu|auto`` (the training commands' word) as a torch device string for
    inference (``gpu`` -> ``cuda``; ``cuda``/``cuda:N`` from the old ``--device`` pass through)."""
    if accelerator == "gpu":
        return "cuda"
    if accelerator in ("cpu", "auto") or accelerator.startswith("cuda"):
        return accelerator
    usage(f"--accelerator: unknown accelerator {accelerator!r}; use cpu, gpu or auto")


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
