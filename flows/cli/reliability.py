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
RESULTS = REPO / "results" / "reliability"
KILLS_RESULT = RESULTS / "kills.json"
PAGE = REPO / "docs" / "reliability.md"
BEGIN, END = "<!-- kill-campaign:begin (veritas reliability page) -->", "<!-- kill-campaign:end -->"
SUMMARY_BEGIN, SUMMARY_END = "<!-- fault-summary:begin (veritas reliability page) -->", "<!-- fault-summary:end -->"


def _write_summary(summary: dict, out: Path | None, json_out: bool) -> None:
    from veritas_core.atomic_io import atomic_write_bytes

    if out:
        atomic_write_bytes(out, (json.dumps(summary, indent=1) + "\n").encode())
    if json_out:
        _print_json(summary)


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
    from flows.campaigns.kills import kill_campaign, markdown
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


@reliability_app.command("damage")
def damage(
    root: Annotated[
        Path | None,
        typer.Option(
            help="where the one-round flywheel of --config builds the root that "
            "is damaged and restored case by case (default: a temp folder)"
        ),
    ] = None,
    config: Annotated[str, typer.Option("-c", "--config", help="the root's flywheel")] = "configs/smoke.yaml",
    out: Annotated[Path | None, typer.Option(help="write the summary here (results/reliability/damage.json)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Damage a flywheel's files one case at a time (truncated Parquet in each table, a deleted Delta log entry,
    a truncated MCAP, dataset Parquet, info.json and weights, a full disk during an export and lerobot-train),
    check, repair where safe. Exit 1 if a case goes undetected or a committed episode is lost."""
    import subprocess

    from flows.campaigns.damage import damage_cases
    from flows.campaigns.kills import _command
    from flows.campaigns.page import markdown

    say = (lambda line: typer.echo(line, err=True)) if json_out else typer.echo
    with tempfile.TemporaryDirectory(prefix="veritas-damage-") as tmp:
        root = root or Path(tmp) / "root"
        command = _command(config, root, ("flywheel.rounds=1",))  # builds the root, or finds it built
        say(f"building a data root: one round of {config} in {root}")
        built = subprocess.run(command, cwd=REPO, capture_output=True)
        if built.returncode != 0:
            typer.echo(built.stderr.decode(errors="replace")[-2000:], err=True)
            raise typer.Exit(1)
        summary = damage_cases(root, Path(tmp) / "work", rerun=command, on_event=say)
    _write_summary(summary, out, json_out)
    if not json_out:
        typer.echo(markdown(None, summary, None, None))
    raise typer.Exit(1 if summary["undetected"] or summary["episodes_lost"] else 0)


@reliability_app.command("outages")
def outages(
    config: Annotated[str, typer.Option("-c", "--config", help="the flywheel's config")] = "configs/smoke.yaml",
    outage: Annotated[float, typer.Option(help="seconds the endpoint answers HTTP 500")] = 60.0,
    down: Annotated[float, typer.Option(help="seconds the endpoint's listener is down")] = 20.0,
    server_restart: Annotated[bool, typer.Option(help="also restart the Prefect server mid-flow")] = True,
    out: Annotated[Path | None, typer.Option(help="write the summary here (results/reliability/outages.json)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Two-round flywheels whose VLM endpoint (a local stand-in serving the offline planner's answers) dies and
    comes back, or answers HTTP 500 for a minute, mid-collection, and whose Prefect server restarts mid-flow.
    Exit 1 unless every run finishes with its episodes whole."""
    from flows.campaigns.outages import outage_cases
    from flows.campaigns.page import markdown

    say = (lambda line: typer.echo(line, err=True)) if json_out else typer.echo
    with tempfile.TemporaryDirectory(prefix="veritas-outages-") as tmp:
        summary = outage_cases(Path(tmp), config=config, outage_s=outage, down_s=down, server_restart=server_restart,
                               on_event=say)  # fmt: skip
    _write_summary(summary, out, json_out)
    if not json_out:
        typer.echo(markdown(None, None, summary, None))
    failed = summary["runs_finished"] < summary["cases_tried"] or summary["episodes_lost"]
    raise typer.Exit(1 if failed else 0)


@reliability_app.command("fuzz")
def fuzz(
    examples: Annotated[int, typer.Option(min=1, help="fuzzed configs to try")] = 1000,
    seed: Annotated[int, typer.Option(help="hypothesis seed")] = 0,
    out: Annotated[Path | None, typer.Option(help="write the summary here (results/reliability/fuzz.json)")] = None,
    json_out: JsonFlag = False,
) -> None:
    """Fuzz the config schema (hypothesis): each config must be rejected naming its dotted key, or accepted and
    usable by what runs first. Exit 1 on any crash."""
    from flows.campaigns.fuzz import fuzz_configs
    from flows.campaigns.page import markdown

    with tempfile.TemporaryDirectory(prefix="veritas-fuzz-") as tmp:
        summary = fuzz_configs(Path(tmp), examples=examples, seed=seed)
    _write_summary(summary, out, json_out)
    if not json_out:
        typer.echo(markdown(None, None, None, summary))
        for crash in summary["crash_examples"]:
            typer.echo(f"  crash: {crash['key']} = {crash['value']}: {crash['error']}")
    raise typer.Exit(1 if summary["crashes"] else 0)


def _replace_block(text: str, begin: str, end: str, body: str) -> str:
    if begin not in text or end not in text:
        typer.echo(f"error: {PAGE} has no {begin} ... {end} markers", err=True)
        raise typer.Exit(1)
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{body}\n{end}{tail}"


@reliability_app.command("page")
def page(results: Annotated[Path, typer.Option(help="folder of the campaigns' summaries")] = RESULTS) -> None:
    """Rewrite docs/reliability.md's generated tables from the committed summaries (kills, damage, outages,
    fuzz: those present)."""
    from flows.campaigns import kills as campaign
    from flows.campaigns import page as faults_page
    from veritas_core.atomic_io import atomic_write_bytes

    found = {name: json.loads((results / f"{name}.json").read_text()) if (results / f"{name}.json").is_file()
             else None for name in ("kills", "damage", "outages", "fuzz")}  # fmt: skip
    text = PAGE.read_text()
    text = _replace_block(text, SUMMARY_BEGIN, SUMMARY_END, faults_page.markdown(**found))
    if found["kills"]:
        text = _replace_block(text, BEGIN, END, campaign.markdown(found["kills"]))
    atomic_write_bytes(PAGE, text.encode())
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
    from flows.campaigns.kills import server_restart_case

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
