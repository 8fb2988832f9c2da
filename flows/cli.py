"""The `veritas` command line.

The project environment (project-local homes, MUJOCO_GL, offline hub) is applied before anything heavy is imported;
commands import what they need inside their body so that `veritas --help` stays fast.
"""

from __future__ import annotations

from veritas_core.runtime_env import apply_project_env

apply_project_env()

import json  # noqa: E402 - the environment above must be in place before any further import
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated  # noqa: E402

import typer  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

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
app.add_typer(bench_app, name="bench")

console = Console()

JsonFlag = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON instead of a table.")]
ConfigPath = Annotated[Path, typer.Option("--config", "-c", help="Experiment YAML file (see configs/).")]
SetOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a config key, e.g. --set steer.n=8 (repeatable)."),
]

STATUS_STYLE = {"ok": "[green]ok[/green]", "warn": "[yellow]warn[/yellow]", "fail": "[red]FAIL[/red]"}


def _print_json(payload: object) -> None:
    sys.stdout.write(json.dumps(payload, indent=2, default=str) + "\n")


def _load_or_exit(config: Path, overrides: list[str] | None):
    from veritas_core.config import ConfigError, load_config

    try:
        return load_config(config, overrides or [])
    except ConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


@app.command()
def doctor(json_out: JsonFlag = False) -> None:
    """Check the environment: Python, torch threads, MuJoCo rendering, LeRobot, Prefect home, disk."""
    from veritas_core.doctor import run_checks

    checks = run_checks()
    failed = [c for c in checks if c.status == "fail"]
    if json_out:
        _print_json({"ok": not failed, "checks": [c.to_dict() for c in checks]})
    else:
        table = Table(title="veritas doctor")
        for column in ("check", "status", "detail", "how to fix"):
            table.add_column(column, overflow="fold")
        for c in checks:
            table.add_row(c.name, STATUS_STYLE[c.status], c.detail, c.fix)
        console.print(table)
    if failed:
        raise typer.Exit(1)


@config_app.command("show")
def config_show(config: ConfigPath, set_: SetOption = None, json_out: JsonFlag = False) -> None:
    """Validate a config, apply overrides, and print the resolved experiment with its content hash."""
    import yaml

    from veritas_core.config import config_hash

    experiment = _load_or_exit(config, set_)
    resolved = experiment.model_dump(mode="json")
    if json_out:
        _print_json({"config_hash": config_hash(experiment), "config": resolved})
    else:
        typer.echo(f"# {config} (config hash {config_hash(experiment)})")
        typer.echo(yaml.safe_dump(resolved, sort_keys=False, width=1000).rstrip())


@bench_app.command("render")
def bench_render(
    size: Annotated[int, typer.Option(help="square frame side, pixels")] = 128,
    frames: Annotated[int, typer.Option(help="frames per round and condition")] = 50,
    rounds: Annotated[int, typer.Option(help="alternating rounds of the two conditions")] = 3,
    json_out: JsonFlag = False,
) -> None:
    """Offscreen MuJoCo frame time without and with shadows, measured side by side."""
    from benchmarks import render

    result = render.run(size=size, frames=frames, rounds=rounds)
    if json_out:
        _print_json(result)
        return
    table = Table(title=f"MuJoCo offscreen render, {size}x{size}, MUJOCO_GL={result['backend']}")
    for column in ("condition", "median ms", "q1-q3 ms", "frames"):
        table.add_column(column)
    for name in ("no_shadows", "shadows"):
        s = result[name]
        table.add_row(name, f"{s['median_ms']:.2f}", f"{s['q1_ms']:.2f}-{s['q3_ms']:.2f}", str(s["n"]))
    console.print(table)
    console.print(f"shadows cost {result['shadow_cost_ratio']:.1f}x per frame")


@app.command()
def demo(config: ConfigPath = Path("configs/quickstart.yaml"), set_: SetOption = None) -> None:
    """Run the main job on the embedded default, as far as it is built today (and say what is not)."""
    from veritas_core.config import config_hash
    from veritas_core.doctor import run_checks

    experiment = _load_or_exit(config, set_)
    console.print(f"[bold]veritas demo[/bold]: {config} validated, config hash {config_hash(experiment)}")
    checks = run_checks()
    for c in checks:
        console.print(f"  {STATUS_STYLE[c.status]:<22} {c.name}: {c.detail}", highlight=False)
    if any(c.status == "fail" for c in checks):
        raise typer.Exit(1)
    console.print(
        "\n[yellow]Not built yet:[/yellow] the MuJoCo task suite, the generator, trace planning, verifiers, "
        "steered rollouts, LeRobot export, fine-tuning and the Prefect flywheel flow.\n"
        "Nothing was rolled out or trained: this demo ran only the environment checks and config validation."
    )


if __name__ == "__main__":
    app()
