"""What every `veritas` command shares: the Typer apps, the console, the option types and the output helpers.

The project environment (project-local homes, MUJOCO_GL, offline hub) is applied before anything heavy is imported;
commands import what they need inside their body so that `veritas --help` stays fast.
"""

from __future__ import annotations

import contextlib
import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(
    name="veritas",
    help="VERITAS flywheel: steer a generative policy with a verifier, keep verified successes, fine-tune, repeat.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
config_app = typer.Typer(help="Inspect and validate experiment configs.", no_args_is_help=True)
bench_app = typer.Typer(help="Benchmarks: speed and memory, medians over repeats.", no_args_is_help=True)
app.add_typer(config_app, name="config")
sim_app = typer.Typer(help="The embedded MuJoCo tabletop suite: expert check, contact sheets.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")
app.add_typer(sim_app, name="sim")

console = Console(soft_wrap=True)

JsonFlag = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")]
ConfigPath = Annotated[Path, typer.Option("--config", "-c", help="Experiment YAML file (see configs/).")]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config key, e.g. --set steer.n=8 (repeatable)."),
]

STATUS_STYLE = {"ok": "[green]ok[/green]", "warn": "[yellow]warn[/yellow]", "fail": "[red]FAIL[/red]"}


def _print_table(title: str, columns: tuple[str, ...], rows: list[tuple[str, ...]]) -> None:
    table = Table(title=title)
    for column in columns:
        table.add_column(column)
    for row in rows:
        table.add_row(*row)
    _show(table)


def markdown_table(table: Table) -> str:
    """A rich table as plain Markdown (title line, header, rows): what a log file or a pipe should receive."""
    from rich.text import Text

    def plain(cell) -> str:  # markup such as [green]ok[/green] is for terminals
        return Text.from_markup(cell).plain if isinstance(cell, str) else str(cell)

    columns = table.columns
    header = "| " + " | ".join(plain(c.header) for c in columns) + " |"
    cells = [[plain(cell) for cell in c.cells] for c in columns]
    rows = ["| " + " | ".join(col[i] for col in cells) + " |" for i in range(table.row_count)]
    title = [f"{table.title}", ""] if table.title else []
    return "\n".join([*title, header, "|" + "---|" * len(columns), *rows]) + "\n"


@contextlib.contextmanager
def _progress(quiet: bool = False):
    """The OnProgress a command hands to the library (veritas_core.progress): a rich bar per count (demonstrations,
    lerobot-train steps, episodes) with done/total and time left on a terminal, one line per tenth on stderr
    otherwise, nothing when quiet (--json)."""
    from veritas_core.progress import Milestones

    if quiet:
        yield None
        return
    err = Console(stderr=True)
    if not err.is_terminal:
        yield Milestones(lambda line: typer.echo(f"  {line}", err=True))
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bars: dict[str, int] = {}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=err, transient=False) as shown:  # fmt: skip

        def update(what: str, done: int, total: int) -> None:
            if what not in bars:
                bars[what] = shown.add_task(what, total=total)
            shown.update(bars[what], completed=done, total=total)

        yield update


def _show(table: Table) -> None:
    """Boxes on a terminal (rich wraps them to its width); plain Markdown when output goes to a file or a pipe."""
    if console.is_terminal:
        _show(table)
    else:
        sys.stdout.write(markdown_table(table))


def _timing_cells(s: dict, digits: int) -> tuple[str, str]:
    """(median, q1-q3) in ms of a `benchmarks.stats.summarize_seconds` summary."""
    return f"{s['median_ms']:.{digits}f}", f"{s['q1_ms']:.{digits}f}-{s['q3_ms']:.{digits}f}"


def _print_json(payload: object) -> None:
    sys.stdout.write(json.dumps(payload, indent=2, default=str) + "\n")


def _load_or_exit(config: Path, overrides: list[str] | None):
    from veritas_core.config import ConfigError, config_warnings, load_config

    try:
        experiment = load_config(config, overrides or [])
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    for warning in config_warnings(experiment):
        typer.echo(f"warning: {config}: {warning}", err=True)
    return experiment


UI_HOST, UI_PORT = "127.0.0.1", 4200


def _prefect_server() -> str | None:
    """The Prefect API to report to: PREFECT_API_URL if set, else the project's server when it is up (`make ui`)
    so that runs appear in its UI; None means Prefect's temporary per-process server (same database, so the runs
    still show in the UI started later). Must run before prefect is imported: it reads the URL at import."""
    import os
    import urllib.request

    if os.environ.get("PREFECT_API_URL"):
        return os.environ["PREFECT_API_URL"]
    url = f"http://{UI_HOST}:{UI_PORT}/api"
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=1) as reply:
            if reply.status == 200:
                os.environ["PREFECT_API_URL"] = url
                return url
    except OSError:
        pass
    return None
