"""Is an episode store whole? `check_store` reads what a run would need and names every damaged file or row.

What it checks, per table (`episodes/`, `steps/`): the Delta log has no gap (a deleted `<version>.json` makes
that version and every later one unreadable), every version opens, and every Parquet file any version references
is present with a footer (a process killed mid-write, or a full disk, leaves a file without one). Across tables,
at the latest version: every episode has exactly `length` step rows; step rows with no episode row are reported
as a warning (an append killed between its steps commit and its episodes commit leaves them; no reader sees
them, since steps are always read by episode id). Every episode's MCAP file is present and its summary reads.

`repair_store` does only what is safe: a table whose latest version is damaged is restored (Delta `restore`, a
new commit) to its last version whose files are all intact, so readers see a consistent store again; nothing is
deleted, the set-aside commits stay in the log and their files on disk, and the episodes that the restore takes
out of the latest view are listed by id where their version can still be read.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

TABLES = ("episodes", "steps")


@dataclass(frozen=True)
class Finding:
    severity: str  # "error": damaged, a run would fail or read wrong data; "warning": harmless, reported
    kind: str
    where: str  # the file or row (episode id) concerned
    detail: str
    fix: str = ""


class Verdict:
    """What a report of findings says: whole unless some finding is an error."""

    findings: list[Finding]

    @property
    def ok(self) -> bool:
        return not any(f.severity == "error" for f in self.findings)

    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.severity == "error"]


@dataclass
class StoreReport(Verdict):
    root: str
    versions: dict[str, int | None] = field(default_factory=dict)
    findings: list[Finding] = field(default_factory=list)
    episodes: int = 0
    files_checked: int = 0
    repaired: list[str] = field(default_factory=list)
    set_aside: list[str] = field(default_factory=list)  # episode ids a repair took out of the latest view

    def to_dict(self) -> dict:
        return {"root": self.root, "ok": self.ok, "versions": self.versions, "episodes": self.episodes,
                "files_checked": self.files_checked, "findings": [asdict(f) for f in self.findings],
                "repaired": self.repaired, "set_aside": self.set_aside}  # fmt: skip


def parquet_footer_problem(path: Path) -> str | None:
    """Why a Parquet file is unusable (missing, truncated, no footer), or None."""
    import pyarrow.parquet as pq

    if not path.is_file():
        return "missing"
    size = path.stat().st_size
    if size < 12:
        return f"{size} bytes: too short for a Parquet file"
    with open(path, "rb") as handle:
        head = handle.read(4)
        handle.seek(-4, 2)
        tail = handle.read(4)
    if head != b"PAR1" or tail != b"PAR1":
        return "no Parquet footer (truncated: the writer died or the disk filled)"
    try:
        pq.read_metadata(path)
    except Exception as exc:  # any reader error is the finding itself
        return f"footer unreadable: {exc}"
    return None


def _log_versions(table: Path) -> list[int]:
    log = table / "_delta_log"
    return sorted(int(p.name.split(".")[0]) for p in log.glob("*.json") if p.name.split(".")[0].isdigit())


def _version_files(table: Path, version: int) -> list[Path]:
    from deltalake import DeltaTable

    # add actions name data files relative to the table folder (the store writes no partitions)
    delta = DeltaTable(str(table), version=version)
    return [table / str(f) for f in delta.get_add_actions(flatten=True).column("path").to_pylist()]


def _check_table(table: Path, report: StoreReport, footers: dict[Path, str | None],
                 every_version: bool = True, latest_files: set[Path] | None = None) -> int | None:  # fmt: skip
    """Log gaps, unreadable versions, damaged files. Returns the last version whose files are all intact.
    `every_version=False` opens the latest version only: tables here are append-only, so its files include
    every earlier version's, and only time travel to an earlier version would find more."""
    versions = _log_versions(table)
    name = table.name
    if not versions:
        report.findings.append(Finding("error", "no_log", str(table / "_delta_log"), "no commit in the Delta log"))
        return None
    report.versions[name] = versions[-1]
    expected = set(range(versions[0], versions[-1] + 1))
    for missing in sorted(expected - set(versions)):
        report.findings.append(Finding(
            "error", "log_gap", str(table / "_delta_log" / f"{missing:020d}.json"),
            f"{name} version {missing} is missing from the log: it and every later version cannot be read",
            "no safe repair (versions after a gap cannot be replayed): restore the store folder from a "
            "backup"))  # fmt: skip
    gap = min(expected - set(versions), default=None)  # versions from a gap on cannot be replayed
    last_intact = None
    for version in versions if every_version else versions[-1:]:
        try:
            files = _version_files(table, version)
        except Exception as exc:  # any reader error is the finding itself
            report.findings.append(Finding("error", "version_unreadable", f"{name}@{version}",
                                           f"{type(exc).__name__}: {str(exc)[:200]}",
                                           "veritas store check --repair"))  # fmt: skip
            continue
        for path in files:
            if path not in footers:
                footers[path] = parquet_footer_problem(path)
                report.files_checked += 1
        if version == versions[-1] and latest_files is not None:
            latest_files.update(files)
        if all(footers[p] is None for p in files) and (gap is None or version < gap):
            last_intact = version
    return last_intact


def check_store(root: str | Path, *, mcap: bool = True, every_version: bool = True) -> StoreReport:
    """Every check of the module docstring on the store at `root` (`every_version=False`: the quick form a
    flywheel runs before it starts, see `_check_table`)."""
    from deltalake import DeltaTable

    root = Path(root)
    report = StoreReport(str(root))
    footers: dict[Path, str | None] = {}
    latest: set[Path] = set()
    for name in TABLES:
        if (root / name).is_dir():
            _check_table(root / name, report, footers, every_version, latest)
        else:
            report.findings.append(Finding("error", "no_table", str(root / name), "table folder missing"))
    for path, problem in sorted(footers.items()):
        if problem and path in latest:
            fix = "veritas store check --repair restores the last version without it"
            report.findings.append(Finding("error", "parquet", str(path), problem, fix))
        elif problem:  # only versions a restore set aside read it: time travel to them fails, nothing else
            report.findings.append(Finding("warning", "parquet_set_aside", str(path), problem))
    if not report.ok:
        return report
    episodes = DeltaTable(str(root / "episodes")).to_pyarrow_table(
        columns=["episode_id", "length", "mcap_path"], engine="datafusion")  # fmt: skip
    steps = DeltaTable(str(root / "steps")).to_pyarrow_table(columns=["episode_id"], engine="datafusion")
    report.episodes = episodes.num_rows
    counts = Counter(steps.column("episode_id").to_pylist())
    known = set(episodes.column("episode_id").to_pylist())
    rows = episodes.to_pylist()  # (datafusion's string_view columns do not filter in pyarrow compute)
    for row in rows:
        have = counts.get(row["episode_id"], 0)
        if have != row["length"]:
            report.findings.append(Finding("error", "steps_missing", row["episode_id"],
                                           f"{have} step rows for an episode of length {row['length']}"))  # fmt: skip
    orphans = sorted(set(counts) - known)
    if orphans:
        report.findings.append(Finding(
            "warning", "orphan_steps", f"{len(orphans)} episode ids, e.g. {orphans[0]}",
            f"{sum(counts[o] for o in orphans)} step rows with no episode row (an append killed between its two "
            "commits); invisible to readers"))  # fmt: skip
    if mcap:
        for row in rows:
            if not row["mcap_path"]:
                continue
            problem = mcap_problem(Path(row["mcap_path"]))
            if problem:
                report.findings.append(Finding("error", "mcap", row["mcap_path"],
                                               f"episode {row['episode_id']}: {problem}",
                                               "the episode's rows and steps are whole (training reads those); "
                                               "its inspection log is lost: restore it from a backup"))  # fmt: skip
    return report


def mcap_problem(path: Path) -> str | None:
    """Why an episode's MCAP log cannot be read (missing, truncated), or None."""
    from mcap.reader import make_reader

    if not path.is_file():
        return "missing"
    try:
        with open(path, "rb") as handle:
            summary = make_reader(handle).get_summary()
    except Exception as exc:  # any reader error is the finding itself
        return f"unreadable: {type(exc).__name__}: {str(exc)[:160]}"
    if summary is None:
        return "no summary section (truncated)"
    return None


def repair_store(root: str | Path) -> StoreReport:
    """Restore each table whose latest version is damaged to its last intact version (see the module docstring),
    then check again. Returns the final report with what was done in `repaired`."""
    from deltalake import DeltaTable

    root = Path(root)
    before = check_store(root, mcap=False)
    done, restored_steps, set_aside, restored_episodes = [], None, [], False
    # steps first: an episodes version is consistent only with the steps versions its rows were written against
    for name in ("steps", "episodes"):
        table = root / name
        versions = _log_versions(table) if table.is_dir() else []
        if not versions:
            continue
        target = _check_table(table, StoreReport(str(root)), {})
        if name == "episodes" and restored_steps is not None and target is not None:
            target = _last_version_within(root, target, restored_steps)
        latest = versions[-1]
        if target is None or target == latest:
            continue  # intact (or nothing intact to go back to)
        dropped = _episodes_after(root, target) if name == "episodes" else []
        try:
            DeltaTable(str(table)).restore(target)
        except Exception as exc:  # e.g. a lost log entry: the latest version cannot be loaded to commit on
            done.append(f"{name}: could not restore version {target} ({type(exc).__name__}: {str(exc)[:120]}); "
                        "restore the store folder from a backup")  # fmt: skip
            continue
        if name == "steps":
            restored_steps = target
        else:
            restored_episodes = True
        set_aside += dropped
        note = f"; episodes taken out of the latest view: {', '.join(dropped)}" if dropped else ""
        done.append(f"{name}: restored version {target} as a new commit (versions {target + 1}..{latest} set "
                    f"aside, their files left on disk){note}")  # fmt: skip
    unlisted = _steps_without_rows(root) - set(set_aside) if restored_episodes else set()
    if unlisted:  # rows in a damaged file cannot be read back, but their episodes' steps name them
        set_aside += sorted(unlisted)
        done.append(f"episodes whose rows were in the damaged file, named by their kept steps: "
                    f"{', '.join(sorted(unlisted))}")  # fmt: skip
    after = check_store(root)
    after.repaired = done or ([] if before.ok else ["nothing safe to do: see the findings"])
    after.set_aside = set_aside
    return after


def _steps_without_rows(root: Path) -> set[str]:
    from deltalake import DeltaTable

    def ids(name: str) -> set[str]:
        table = DeltaTable(str(root / name)).to_pyarrow_table(columns=["episode_id"], engine="datafusion")
        return set(table.column("episode_id").to_pylist())

    return ids("steps") - ids("episodes")


def _last_version_within(root: Path, version: int, steps_version: int) -> int | None:
    """The latest episodes version at or before `version` whose rows all point at steps versions up to
    `steps_version` (each row records the steps version its steps were committed in)."""
    from deltalake import DeltaTable

    for v in range(version, -1, -1):
        try:
            table = DeltaTable(str(root / "episodes"), version=v).to_pyarrow_table(
                columns=["steps_version"], engine="datafusion")  # fmt: skip
        except Exception:  # an unreadable version cannot be the one to restore
            continue
        if all(x is None or x <= steps_version for x in table.column("steps_version").to_pylist()):
            return v
    return None


def _episode_ids(root: Path, version: int) -> set[str]:
    from deltalake import DeltaTable

    table = DeltaTable(str(root / "episodes"), version=version)
    return set(table.to_pyarrow_table(columns=["episode_id"], engine="datafusion").column("episode_id").to_pylist())


def _episodes_after(root: Path, version: int) -> list[str]:
    """Episode ids committed after `version`, as far as the later versions can still be read."""
    kept, later = _episode_ids(root, version), set()
    for v in _log_versions(root / "episodes"):
        if v <= version:
            continue
        try:
            later |= _episode_ids(root, v)
        except Exception:  # a damaged version: its episodes cannot be listed
            continue
    return sorted(later - kept)


class DamagedStoreError(RuntimeError):
    pass


def require_whole_store(root: str | Path) -> None:
    """The quick check a flywheel runs before any work: a damaged store fails now, naming the file, instead of
    an hour in. A store not created yet passes."""
    root = Path(root)
    if not (root / "episodes" / "_delta_log").is_dir():
        return
    report = check_store(root, every_version=False)
    if not report.ok:
        problems = "; ".join(f"{f.kind} {f.where}: {f.detail}" for f in report.errors()[:5])
        more = f" (and {len(report.errors()) - 5} more)" if len(report.errors()) > 5 else ""
        raise DamagedStoreError(f"episode store {root} is damaged: {problems}{more}. Run `veritas store check "
                                f"--store {root}` for the full list and `--repair` to restore its last intact "
                                "version")  # fmt: skip
