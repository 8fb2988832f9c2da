"""`veritas flywheel`, `schedule`, `ui`, `demo`: the flywheel as Prefect runs, and the front door."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from flows.cli.common import (
    STATUS_STYLE,
    UI_HOST,
    UI_PORT,
    ConfigPath,
    JsonFlag,
    SetOption,
    _load_or_exit,
    _prefect_server,
    _print_json,
    _show,
    app,
    console,
)


def _round_rows(report: Path) -> tuple[dict, dict]:
    summary = json.loads((Path(report).parent / "summary.json").read_text())
    return summary, summary["eval"]


def _percent(rate: dict) -> str:
    """'28 [22, 35]': a rate and its 95% interval in percent, narrow enough for four conditions in 80 columns."""
    return f"{rate['rate'] * 100:.0f} [{rate['ci95_low'] * 100:.0f}, {rate['ci95_high'] * 100:.0f}]"


def _print_round(report: str) -> None:
    summary, table = _round_rows(Path(report))
    per_task = summary["eval_episodes_per_task"]
    out = Table(title=f"round {summary['round']}: success % at the final step, 95% CI ({per_task} per task)")
    out.add_column("task")
    for label in table:
        out.add_column(label)
    for task in next(iter(table.values())):
        out.add_row(task, *(_percent(table[label][task]) for label in table))
    _show(out)
    console.print(f"  report      {report}", highlight=False)
    console.print(f"  D_auto      {summary['dataset']['auto']}", highlight=False)
    console.print(f"  checkpoint  {summary['checkpoint_out']}", highlight=False)
    console.print(f"  MCAP logs   {summary['mcap_dir']}", highlight=False)
    console.print(f"  store       {summary['store']} (version {summary['store_version']})", highlight=False)


def _run_flywheel(experiment, command: str = "") -> dict:
    api = _prefect_server()
    from flows.flywheel import flywheel as flywheel_flow

    result = flywheel_flow(experiment.model_dump(mode="json"), command)
    result["prefect_api"] = api
    return result


@app.command()
def flywheel(config: ConfigPath, set_: SetOption = None, json_out: JsonFlag = False) -> None:
    """The flywheel as Prefect flows (Algorithm 1, flywheel.rounds rounds): steered rollouts -> success filter ->
    LeRobot dataset -> BC fine-tune -> evaluation -> report, every step cached across runs."""
    import shlex

    experiment = _load_or_exit(config, set_)
    command = " ".join(
        ["veritas flywheel -c", shlex.quote(str(config)), *(f"--set {shlex.quote(o)}" for o in set_ or [])]
    )
    result = _run_flywheel(experiment, command)
    if json_out:
        _print_json(result)
        return
    for r in result["rounds"]:
        _print_round(r["report"])
    where = result["prefect_api"] or f"`make ui`, then http://{UI_HOST}:{UI_PORT} (runs are in .veritas/prefect)"
    console.print(f"Prefect UI: {where}", highlight=False)


@app.command()
def schedule(
    config: ConfigPath,
    cron: Annotated[str, typer.Option(help='cron schedule, e.g. "0 2 * * *" (every night at 02:00)')],
    set_: SetOption = None,
    name: Annotated[str | None, typer.Option(help="deployment name (default: <config name>-flywheel)")] = None,
) -> None:
    """Serve a deployment of the flywheel on a cron schedule (needs a Prefect server: `make ui`, or
    PREFECT_API_URL). Runs until stopped; each scheduled run is cached like any other."""
    experiment = _load_or_exit(config, set_)
    from prefect.client.schemas.schedules import CronSchedule

    try:
        CronSchedule(cron=cron)
    except ValueError as exc:
        typer.echo(f"error: --cron {cron!r} is not a valid cron expression: {exc}", err=True)
        raise typer.Exit(2) from None
    if _prefect_server() is None:
        typer.echo(f"error: scheduling needs a running Prefect server; start one with `make ui` "
                   f"(http://{UI_HOST}:{UI_PORT}) or set PREFECT_API_URL", err=True)  # fmt: skip
        raise typer.Exit(1)
    from prefect import serve

    from flows.flywheel import flywheel_deployment

    deployment = flywheel_deployment(experiment, cron, name)
    typer.echo(f"serving deployment flywheel/{deployment.name} on {cron!r}; Ctrl-C stops it")
    serve(deployment)


@app.command()
def ui(port: Annotated[int, typer.Option(help="port on 127.0.0.1")] = UI_PORT) -> None:
    """Start the Prefect server and its UI on 127.0.0.1 with the project's Prefect home (.veritas/prefect)."""
    import os

    prefect = Path(sys.executable).with_name("prefect")
    typer.echo(f"Prefect UI: http://{UI_HOST}:{port} (database in {os.environ['PREFECT_HOME']}). Flows and "
               f"runs: Runs; round tables and reports: Artifacts. Ctrl-C stops it.")  # fmt: skip
    os.execv(str(prefect), [str(prefect), "server", "start", "--host", UI_HOST, "--port", str(port)])


@app.command()
def demo(config: ConfigPath = Path("configs/quickstart.yaml"), set_: SetOption = None) -> None:
    """The main job on the embedded default: check the machine, show the suite, run the flywheel (pretraining
    the base policy on first use), and say where the report, dataset, MCAP logs and UI are."""
    from veritas_core.config import config_hash
    from veritas_core.doctor import run_checks
    from veritas_core.envs.contact_sheet import contact_sheet

    experiment = _load_or_exit(config, set_)
    console.print(f"[bold]veritas demo[/bold]: {config} validated, config hash {config_hash(experiment)}")
    checks = run_checks()
    for c in checks:
        console.print(f"  {STATUS_STYLE[c.status]:<22} {c.name}: {c.detail}", highlight=False)
    if any(c.status == "fail" for c in checks):
        raise typer.Exit(1)
    console.print("\nThe embedded MuJoCo suite, one scripted-expert episode per task (fixed configuration 0):")
    folder = experiment.data_root / "contact_sheets"
    for task in experiment.sim.tasks:
        sheet = contact_sheet(task, folder / f"{task}.png", image_size=experiment.sim.image_size)
        verdict = "success" if sheet["success"] else "FAILED"
        console.print(f"  {task}: expert {verdict} in {sheet['length']} steps -> {sheet['path']}", highlight=False)
    console.print(
        f"\nThe flywheel ({experiment.flywheel.rounds} round(s); the base policy comes from checkpoints/ when the "
        "shipped one is current, else it is pretrained on first use (about 15 min here); planner: offline, a "
        "stand-in for the VLM):"
    )
    result = _run_flywheel(experiment)
    for r in result["rounds"]:
        _print_round(r["report"])
    where = result["prefect_api"] or f"run `make ui`, then open http://{UI_HOST}:{UI_PORT}"
    console.print(f"\nPrefect UI: {where} (flow runs: flywheel / round-k; tables and reports: Artifacts)",
                  highlight=False)  # fmt: skip
