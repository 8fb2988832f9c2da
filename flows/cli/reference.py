"""docs/cli.md, generated from the CLI itself: every command, its help and its options, as `--help` shows them.

A hand-kept list drifted (it missed whole commands and most of `export lerobot`'s options), so the page is
rendered from the click command tree typer builds, and tests/test_cli.py fails when the committed page differs
from what this renders. `veritas reference` rewrites it."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import typer

from flows.cli.common import app

REPO = Path(__file__).resolve().parents[2]
PAGE = REPO / "docs" / "cli.md"
INTRO = """\
# The `veritas` command

Generated from the CLI (`veritas reference` rewrites this page; `tests/test_cli.py` fails when it is out of
date), so it says what `veritas COMMAND --help` says. Every command that reads a config takes `-c FILE` and
`--set section.key=value` (repeatable, validated like the file); most take `--json` for machine-readable output.
"""


def _commands(command, path: list[str]):
    """(full name, click command) for every leaf command under `command`, in --help order."""
    subcommands = getattr(command, "commands", None)
    if subcommands is None:
        yield " ".join(path), command
        return
    for name, sub in subcommands.items():
        if not sub.hidden:
            yield from _commands(sub, [*path, name])


def _help(command) -> str:
    text = inspect.cleandoc(command.help or "")
    return text.split("\f")[0].strip()


def _first_sentence(text: str) -> str:
    """The help's first sentence: up to the first full stop outside parentheses (the whole first paragraph if
    there is none)."""
    paragraph = " ".join(text.split("\n\n")[0].split())
    depth = 0
    for i, char in enumerate(paragraph):
        depth += {"(": 1, ")": -1}.get(char, 0)
        if char == "." and depth == 0 and (i + 1 == len(paragraph) or paragraph[i + 1] == " "):
            return paragraph[: i + 1]
    return paragraph


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _option_rows(command) -> list[str]:
    """One row per option and argument, as `--help` words it (its help record: names, metavar, help, default)."""
    ctx = command.make_context(command.name or "veritas", [], resilient_parsing=True)
    rows = []
    for param in command.get_params(ctx):
        record = param.get_help_record(ctx)
        if record is None or "--help" in record[0]:
            continue
        names, text = record
        # A default under the checkout prints as an absolute path, which differs on every clone (CI's checkout
        # is not this one): the page shows it relative to the repository.
        text = text.replace(f"{REPO}/", "")
        rows.append(f"| `{_cell(names)}` | {_cell(text)} |")
    return rows


def render() -> str:
    root = typer.main.get_command(app)
    commands = list(_commands(root, ["veritas"]))
    lines = [INTRO, "| command | what it does |", "|---|---|"]
    for name, command in commands:
        anchor = re.sub(r"[^a-z0-9 -]", "", name.lower()).replace(" ", "-")
        lines.append(f"| [`{name}`](#{anchor}) | {_cell(_first_sentence(_help(command)))} |")
    for name, command in commands:
        lines += ["", f"## {name}", "", _help(command), ""]
        rows = _option_rows(command)
        if rows:
            lines += ["| option | what it sets |", "|---|---|", *rows]
    return "\n".join(lines).rstrip() + "\n"


@app.command("reference")
def reference(check: bool = typer.Option(False, "--check", help="exit 1 if docs/cli.md is out of date")) -> None:
    """Rewrite docs/cli.md from the CLI itself (every command, its help, its options)."""
    from veritas_core.atomic_io import atomic_write_bytes

    page = render()
    if check:
        current = PAGE.read_text() if PAGE.is_file() else ""
        if current != page:
            typer.echo(f"{PAGE} is out of date: run `veritas reference`", err=True)
            raise typer.Exit(1)
        typer.echo(f"{PAGE} is up to date")
        return
    atomic_write_bytes(PAGE, page.encode())
    typer.echo(f"wrote {PAGE} ({page.count(chr(10))} lines)")
