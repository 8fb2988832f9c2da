"""`veritas doctor` and `veritas config show`: is this machine ready, and what does a config resolve to."""

from __future__ import annotations

import typer
from rich.table import Table

from flows.cli.common import (
    STATUS_STYLE,
    ConfigPath,
    JsonFlag,
    SetOption,
    _load_or_exit,
    _print_json,
    _show,
    app,
    config_app,
)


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
        _show(table)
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
