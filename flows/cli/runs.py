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


def _layouts_said(split: str, per_task: int, fixed: int = 24) -> str:
    """Which evaluation layouts a table counts: the development split starts with SimplerEnv's 24 fixed layouts
    per task, whose difficulty differs from the random ones the policies are trained and tested on."""
    if split == "test":
        return f"{per_task} random test layouts per task"
    if per_task <= fixed:
        return f"the {fixed} fixed layouts per task" if per_task == fixed else f"{per_task} fixed layouts per task"
    return f"{fixed} fixed + {per_task - fixed} random layouts per task"


def _print_round(report: str) -> None:
    summary, table = _round_rows(Path(report))
    layouts = _layouts_said(summary.get("split", "dev"), summary["eval_episodes_per_task"])
    out = Table(title=f"round {summary['round']}: success % at the final step, 95% CI ({layouts})")
    out.add_column("task")
    for label in table:
        out.add_column(label)
    for task in next(iter(table.values())):
        out.add_row(task, *(_percent(table[label][task]) for label in table))
    _show(out)
    # what a reader should compare: each condition against the base on the same layouts and seeds (a cell's own
    # interval is about +-10 points at 24 layouts per task, wider than most differences between cells)
    paired = [f"{name} {d['overall']['mean'] * 100:+.1f} [{d['overall']['ci95_low'] * 100:+.1f}, "
              f"{d['overall']['ci95_high'] * 100:+.1f}]"
              for name, d in summary.get("differences", {}).items() if d.get("overall")]  # fmt: skip
    if paired:
        console.print("  paired on the same layouts and seeds, points, 95% CI: " + "; ".join(paired), highlight=False)
    console.print(f"  report      {report}", highlight=False)
    dataset = summary["dataset"]
    console.print(f"  D_auto      {dataset['auto']}", highlight=False)
    if dataset.get("with_images"):  # the copy a camera policy (ACT, diffusion, a VLA) trains on, card beside it
        console.print(f"  with camera {dataset['with_images']}", highlight=False)
    if dataset.get("dataset") not in (None, dataset.get("auto"), dataset.get("with_images"), "none"):
        console.print(f"  trained on  {dataset['dataset']} (D_auto mixed with pretraining episodes)", highlight=False)
    if summary.get("validation"):
        from veritas_core.analysis.results import validation_line  # lazily, as the CLI's other library imports

        console.print(f"  {validation_line(summary['validation'])}", highlight=False)
    console.print(f"  checkpoint  {summary['checkpoint_out']}", highlight=False)
    console.print(f"  MCAP logs   {summary['mcap_dir']}", highlight=False)
    console.print(f"  store       {summary['store']} (version {summary['store_version']})", highlight=False)


def flywheel_command(config: Path, set_: list[str] | None, lineage: str | None) -> str:
    """The `veritas flywheel` command a lineage's rounds record (without --until/--add: the lineage's summary adds
    --until K, veritas_core/analysis/lineage_report.py rebuild_command), with --lineage when one was named."""
    import shlex

    return " ".join(["veritas flywheel -c", shlex.quote(str(config)), *(f"--set {shlex.quote(o)}" for o in set_ or []),
                     *([f"--lineage {shlex.quote(lineage)}"] if lineage else [])])  # fmt: skip


def _run_flywheel(experiment, command: str = "", **lineage) -> dict:
    api = _prefect_server()
    from flows.flywheel import flywheel as flywheel_flow
    from flows.flywheel import task_runner
    from veritas_core.pipeline.lineage import LineageConflict
    from veritas_core.staging import SharedRootError

    try:
        task_runner(experiment)  # a cluster on a data root whose locks would not hold: refused before the flow
        result = flywheel_flow(experiment.model_dump(mode="json"), command, **lineage)
    except (LineageConflict, SharedRootError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    result["prefect_api"] = api
    return result


LineageOption = Annotated[str | None, typer.Option("--lineage", help="the lineage to continue (default: "
                                                   "flywheel.lineage, else the config's name)")]  # fmt: skip


UntilOption = Annotated[int | None, typer.Option(min=1, help="run until the lineage has this many rounds "
                                                "(default: flywheel.rounds)")]  # fmt: skip
AllowChangeOption = Annotated[bool, typer.Option(help="continue a lineage built with another config (the new one is "
                                                 "recorded on each round it runs)")]  # fmt: skip


@app.command()
def flywheel(
    config: ConfigPath,
    set_: SetOption = None,
    until: UntilOption = None,
    add: Annotated[int | None, typer.Option(min=1, help="add this many rounds to the lineage")] = None,
    lineage: LineageOption = None,
    allow_config_change: AllowChangeOption = False,
    json_out: JsonFlag = False,
) -> None:
    """The flywheel as Prefect flows (Algorithm 1): steered rollouts -> success filter -> LeRobot dataset -> BC
    fine-tune -> evaluation -> report, every step cached across runs. Each run continues the config's lineage:
    finished rounds are kept, new rounds fine-tune the last one's checkpoint (`veritas rounds` shows them)."""
    if until is not None and add is not None:
        typer.echo("error: --until and --add both say how far to go: give one", err=True)
        raise typer.Exit(2)
    experiment = _load_or_exit(config, set_)
    command = flywheel_command(config, set_, lineage)
    result = _run_flywheel(experiment, command, until=until, add=add, lineage=lineage,
                           allow_config_change=allow_config_change)  # fmt: skip
    if json_out:
        _print_json(result)
        return
    for r in result["rounds"]:
        if r["round"] in result["added"] or r is result["rounds"][-1]:
            _print_round(r["report"])
    if result["kept"]:
        console.print(f"rounds {result['kept']} finished under other code or config: kept as recorded", highlight=False)
    console.print(f"lineage {result['lineage']}: {len(result['rounds'])} round(s), {len(result['added'])} added by "
                  f"this run; {result['lineage_report']}", highlight=False)  # fmt: skip
    where = result["prefect_api"] or f"`make ui`, then http://{UI_HOST}:{UI_PORT} (runs are in .veritas/prefect)"
    console.print(f"Prefect UI: {where}", highlight=False)


@app.command("rounds")
def rounds_show(config: ConfigPath, set_: SetOption = None, lineage: LineageOption = None,
                json_out: JsonFlag = False,
                audit: Annotated[bool, typer.Option("--audit", help="first audit the last round's collection by "
                                                    "replay (what the next round would do), so that its collecting "
                                                    "verifier's tau shows now")] = False) -> None:  # fmt: skip
    """The rounds of the config's flywheel lineage, one row each: checkpoint, verified successes kept, D_auto's
    size, unsteered and steered success on the evaluation layouts (95% intervals), the fine-tune's paired gain and
    distillation efficiency, the collecting verifier's Kendall tau, each phase's wall time."""
    from veritas_core.analysis.lineage_report import number, percent, phase_seconds, signed, validation_notes
    from veritas_core.pipeline.lineage import Lineage, LineageBusy, lineage_name, lineage_rows

    experiment = _load_or_exit(config, set_)
    line = Lineage(experiment.data_root, lineage_name(experiment, lineage))
    manifest = line.load()
    if manifest is None:
        typer.echo(f"error: no lineage {line.name!r} in {experiment.data_root} (run `veritas flywheel -c {config}`)",
                   err=True)  # fmt: skip
        raise typer.Exit(1)
    if audit:
        from veritas_core.pipeline.flywheel import audit_last_round

        try:
            found = audit_last_round(experiment, line, workers=experiment.rollout.workers)
        except (ValueError, LineageBusy) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        if not json_out:
            console.print(f"round {found['round']}'s collection: {found['decisions']} audited decisions, Kendall tau "
                          f"{number(found.get('kendall_tau'))}", highlight=False)  # fmt: skip
        from veritas_core.pipeline.lineage import write_lineage_files

        write_lineage_files(line, experiment.evaluate.episodes_per_task)  # the report and summary show it too
        manifest = line.load()
    rows = lineage_rows(manifest)
    if json_out:
        _print_json({"lineage": line.name, "folder": str(line.folder), "rounds": rows})
        return
    out = Table(title=f"lineage {line.name} ({experiment.evaluate.episodes_per_task} evaluation layouts per task)")
    for column in ("round", "checkpoint", "unsteered %", "steered %", "gain", "kept", "D_auto", "effic.", "tau",
                   "verif. effic.", "collect/verif./ft/eval s"):  # fmt: skip
        out.add_column(column)
    for r in rows:
        phases = phase_seconds(r, "/")
        out.add_row(str(r["round"]), r["checkpoint"], percent(r["unsteered"]), percent(r["steered"]),
                    signed(r.get("gain")), f"{r['kept']}/{r['collected']}" if r["round"] else "-",
                    str(r.get("d_auto") or "-") if r["round"] else "-", number(r.get("distillation_efficiency")),
                    number(r.get("verifier_tau")), number(r.get("verifier_efficiency")),
                    phases if r["round"] else "-")  # fmt: skip
    _show(out)
    for note in validation_notes(rows):
        console.print(f"  {note}", highlight=False)
    console.print(f"  report  {line.folder / 'report.md'}", highlight=False)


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


HOST_HELP = "address to bind: 127.0.0.1 (this machine only) or one remote workers and browsers reach, e.g. 0.0.0.0"
API_URL_HELP = "the API address the UI page calls (default: from host and port; set it behind a proxy)"


def ui_api_url(host: str, port: int) -> str:
    """The API address the UI's page calls, as a browser elsewhere reaches it: the host it binds, or for a
    wildcard bind (0.0.0.0, ::) this machine's name. Prefect derives it from PREFECT_API_URL otherwise, which
    here names the default port: a server on another port then serves a page that cannot reach its API."""
    import socket

    reachable = socket.getfqdn() if host in ("0.0.0.0", "::", "") else host
    return f"http://{reachable}:{port}/api"


@app.command()
def ui(
    port: Annotated[int, typer.Option(help="port to serve on")] = UI_PORT,
    host: Annotated[str, typer.Option(help=HOST_HELP)] = UI_HOST,
    api_url: Annotated[str | None, typer.Option(help=API_URL_HELP)] = None,
) -> None:
    """Start the Prefect server and its UI with the project's Prefect home (.veritas/prefect). Workers on other
    machines reach it with PREFECT_API_URL=<the api URL printed>; see docs/flows.md."""
    import os

    prefect = Path(sys.executable).with_name("prefect")
    url = api_url or ui_api_url(host, port)
    env = {**os.environ, "PREFECT_UI_API_URL": url, "PREFECT_SERVER_API_HOST": host,
           "PREFECT_SERVER_API_PORT": str(port)}  # fmt: skip
    typer.echo(f"Prefect UI: {url.removesuffix('/api')} (API {url}; database in {os.environ['PREFECT_HOME']}). "
               "Flows and runs: Runs; round tables and reports: Artifacts. Ctrl-C stops it.")  # fmt: skip
    os.execve(str(prefect), [str(prefect), "server", "start", "--host", host, "--port", str(port)], env)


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
    from veritas_core.pipeline.lineage import lineage_named_by_config

    # The demo shows what this config does: a lineage named by it, so a changed quickstart (a new release) runs
    # its own round instead of refusing to continue one built under the old config; `veritas flywheel` continues.
    name = lineage_named_by_config(experiment, "demo")
    # recorded as the command that builds the same round, so the lineage's summary names one that rebuilds it
    result = _run_flywheel(experiment, flywheel_command(config, set_, name), lineage=name)
    for r in result["rounds"]:
        _print_round(r["report"])
    console.print(f"\nLineage {name}: `veritas rounds -c {config} --lineage {name}` prints it round by round; "
                  f"`veritas flywheel -c {config} --lineage {name} --add 1` adds a round", highlight=False)  # fmt: skip
    where = result["prefect_api"] or f"run `make ui`, then open http://{UI_HOST}:{UI_PORT}"
    console.print(f"\nPrefect UI: {where} (flow runs: flywheel / round-k; tables and reports: Artifacts)",
                  highlight=False)  # fmt: skip
