"""The documentation says what the code and the repository hold: the CLI reference is the CLI's own, README is a
front door, and no page names a checkpoint that is neither shipped, recorded with a committed result, nor marked
historical."""

import re
from pathlib import Path

import typer

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT_ID = re.compile(r"(?:pretrain|ft)-[0-9a-f]{16}")


def test_the_cli_reference_is_generated_from_the_cli_and_current():
    from flows.cli import app
    from flows.cli.reference import PAGE, render

    page = render()
    # Nothing on the page depends on where the checkout lies (CI's clone is elsewhere).
    assert str(ROOT) not in page, "docs/cli.md names this checkout's absolute path"
    assert PAGE.read_text() == page, "docs/cli.md is out of date: run `veritas reference` and commit it"
    leaves = []

    def walk(command, path):
        if hasattr(command, "commands"):
            for name, sub in command.commands.items():
                walk(sub, [*path, name])
        elif not command.hidden:
            leaves.append(" ".join(path))

    walk(typer.main.get_command(app), ["veritas"])
    for name in leaves:  # every command has its section, with what --help says of it
        assert f"\n## {name}\n" in page, name
    assert "## veritas experiment compare-checkpoints" in page and "`--split <str>`" in page


def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines: dated notes and histories belong in docs/"
    first = "\n".join(lines[:40])
    assert "make demo" in first and "make test" in first, "the two commands come within README's first 40 lines"
    for target in re.findall(r"\]\(((?:docs/)?[\w./-]+\.md)(?:#[\w-]+)?\)", text):  # every page it links exists
        assert (ROOT / target).is_file(), target


def test_no_page_names_a_checkpoint_that_is_gone_unless_marked_historical():
    """A checkpoint id in README or docs/ is shipped (checkpoints/), the checkpoint a committed result was measured
    with (results/: the page quotes a record), on docs/history.md (whose ids are all historical), or marked
    "(historical)" right after it."""
    shipped = {p.name for p in (ROOT / "checkpoints").iterdir()}
    recorded = {i for p in (ROOT / "results").rglob("*.json") for i in CHECKPOINT_ID.findall(p.read_text())}
    stale = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        if page.name == "history.md":
            continue
        text = page.read_text()
        for match in CHECKPOINT_ID.finditer(text):
            marked = re.match(r"`?\s*\(historical", text[match.end() : match.end() + 20])
            if match.group() not in shipped | recorded and not marked:
                stale.append(f"{page.relative_to(ROOT)}: {match.group()}")
    assert not stale, f"checkpoint ids neither shipped, recorded nor marked historical: {stale}"
