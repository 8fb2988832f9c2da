"""`veritas reliability ...`: the kill campaign, the whole-root check, and the reliability page's generated table."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Annotated

import typer

from flows.cli.common import JsonFlag, _print_json, app

reliability_app = typer.Typer(help="Faults on purpose: the kill campaign and whole data-root checks.",
                              no_args_is_help=True)  # fmt: skip
app.add_typer(reliability_app, name="reliability")

REPO = Path(__file__).resolve().parents[2]
KILLS_RESULT = REPO / "results" / "reliability" / "kills.json"
PAGE = REPO / "docs" / "reliability.md"
BEGIN, END = "<!-- kill-campaign:begin (veritas reliability page) -->", "<!-- kill-campaign:end -->"


@reliability_app.command("kills")
def kills(
    count: Annotated[int, typer.Option("--kills", min=1, help="SIGKILLs at seeded random moments")] = 20,
    seed: Annotated[int, typer.Option(help="seed of the kill delays")] = 0,
    config: Annotated[str, typer.Option("-c", "--config", help="the flywheel's config")] = "configs/smoke.yaml",
    workdir: Annotated[Path | None, typer.Option(help="where the two data roots go (default: a temp folder)")] = None,
    max_delay: Annotated[float | None, typer.Option(help="delay cap in seconds (default: from the reference)")] = None,
    out: Annotated[Path | None, typer.Option(help="write the summary here (results/reliability/kills.json)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Kill a two-round flywheel `--kills` times at seeded random moments, resume it each time, then check the
    store, datasets, checkpoints and summaries against an uninterrupted run. Exit 1 on any loss or damage."""
    from flows.campaign import kill_campaign, markdown
    from veritas_core.atomic_io import atomic_write_bytes

    say = (lambda line: typer.echo(line, err=True)) if json_out else typer.echo
    with tempfile.TemporaryDirectory(prefix="veritas-kills-") as tmp:
        summary = kill_campaign(Path(workdir or tmp), kills=count, seed=seed, config=config, max_delay=max_delay,
                                on_event=say)  # fmt: skip
    if out:
        atomic_write_bytes(out, (json.dumps(summary, indent=1) + "\n").encode())
    if json_out:
        _print_json(summary)
    else:
        typer.echo(markdown(summary))
    bad = summary["episodes_lost"] or summary["episodes_duplicated"] or summary["outputs_invalid"]
    raise typer.Exit(1 if bad or summary["episodes_under_unknown_batch"] else 0)


@reliability_app.command("page")
def page(result: Annotated[Path, typer.Option(help="the campaign summary")] = KILLS_RESULT) -> None:
    """Rewrite the kill campaign's table in docs/reliability.md from its committed summary."""
    from flows.campaign import markdown
    from veritas_core.atomic_io import atomic_write_bytes

    summary = json.loads(result.read_text())
    text = PAGE.read_text()
    if BEGIN not in text or END not in text:
        typer.echo(f"error: {PAGE} has no kill-campaign markers", err=True)
        raise typer.Exit(1)
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    atomic_write_bytes(PAGE, f"{head}{BEGIN}\n{markdown(summary)}\n{END}{tail}".encode())
    typer.echo(f"wrote {PAGE.relative_to(REPO)}")


@reliability_app.command("check-root")
def check_root(
    root: Annotated[Path | None, typer.Option(help="data root (default: $VERITAS_DATA_ROOT or datasets/)")] = None,
    skip_checkpoints: Annotated[bool, typer.Option(help="do not load every checkpoint")] = False,
    json_out: JsonFlag = False,
) -> None:
    """Check a whole data root: the store, every LeRobot dataset and Parquet footer, every checkpoint, selection
    and report. Exit 1 naming each damaged file."""
    from veritas_core.data.root_check import check_data_root
    from veritas_core.runtime_env import data_root

    report, store = check_data_root(root or data_root(), checkpoints=not skip_checkpoints)
    if json_out:
        _print_json({"ok": report.ok and store["ok"], "root": report.to_dict(), "store": store})
    else:
        typer.echo(f"{report.root}: {report.datasets} datasets ({report.parquet_files} Parquet files), "
                   f"{report.checkpoints} checkpoints, {report.json_files} selections and reports, "
                   f"{store['episodes']} episodes in the store")  # fmt: skip
        for f in [*report.findings]:
            typer.echo(f"  {f.severity}: {f.kind}: {f.where}: {f.detail}" + (f" -> {f.fix}" if f.fix else ""))
        for f in store["findings"]:
            typer.echo(f"  {f['severity']}: store {f['kind']}: {f['where']}: {f['detail']}")
        typer.echo("ok" if report.ok and store["ok"] else "DAMAGED")
    raise typer.Exit(0 if report.ok and store["ok"] else 1)


@reliability_app.command("server-restart")
def server_restart(
    after: Annotated[float, typer.Option(help="seconds into the flow before the server stops")] = 30.0,
    down: Annotated[float, typer.Option(help="seconds the server stays down")] = 10.0,
    config: Annotated[str, typer.Option("-c", "--config", help="the flywheel's config")] = "configs/smoke.yaml",
    json_out: JsonFlag = False,
) -> None:
    """Stop the Prefect server a flywheel reports to mid-flow and bring it back on the same port: does the run
    finish with its data whole? Exit 1 if not."""
    from flows.campaign import server_restart_case

    say = (lambda line: typer.echo(line, err=True)) if json_out else typer.echo
    with tempfile.TemporaryDirectory(prefix="veritas-restart-") as tmp:
        outcome = server_restart_case(Path(tmp), config=config, after_s=after, down_s=down, on_event=say)
    if json_out:
        _print_json(outcome)
    else:
        typer.echo(json.dumps({k: v for k, v in outcome.items() if k != "log_tail"}, indent=1))
        if "log_tail" in outcome:
            typer.echo(outcome["log_tail"][-1500:])
    raise typer.Exit(0 if outcome["finished"] and not outcome.get("episodes_lost") else 1)
