"""The episode store: Delta Lake tables of Parquet files (`episodes`, `steps`, `audits`) under one folder.

- Every write is one atomic Delta commit per table. Steps are committed first, then the episode rows that refer
  to them (with the steps table version they landed in): an episode is in the store exactly when its row is in
  `episodes`, so a process killed between the two commits leaves unreferenced step rows, never a partial episode.
- The store version is the `episodes` table's Delta version; `EpisodeStore(path).episodes(version=v)` reads the
  store as it was (time travel), and `steps(...)` for those episodes reads the steps table at the version they
  were committed in.
- `audits` holds the privileged lookahead's potentials of episodes that ran unaudited and were audited later by
  deterministic replay (veritas_core/steering/replay_audit.py): one row per decision. `steps(...)` fills a step's
  null `oracle` from it, so every reader of the labels sees an episode audited at collection and one audited by
  replay alike. An audit row is a fact about its episode (the replay reproduces it step for step, or refuses), so
  it is read at the latest version whatever store version the steps are read at.
- Any Delta or Parquet reader works: DuckDB (`delta_scan`), Polars (`pl.read_delta`), HF `datasets`
  (`Dataset.from_parquet(store.parquet_files("episodes"))`).

Schema (README, "The episode store"): see EPISODE_SCHEMA and STEP_SCHEMA below.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol, runtime_checkable

import pyarrow as pa

from veritas_core.staging import exclusive

EPISODE_SCHEMA = pa.schema([
    ("episode_id", pa.string()), ("batch_id", pa.string()), ("task", pa.string()), ("instruction", pa.string()),
    ("label", pa.string()), ("layout", pa.int32()), ("seed", pa.int64()), ("sample_seed", pa.int64()),
    ("config_hash", pa.string()), ("checkpoint_id", pa.string()), ("verifier", pa.string()),
    ("verifier_params", pa.string()), ("planner", pa.string()), ("n", pa.int32()), ("exec_horizon", pa.int32()),
    ("round", pa.int32()), ("split", pa.string()), ("success", pa.bool_()), ("first_success_step", pa.int32()),
    ("grasped", pa.bool_()), ("moved_wrong_obj", pa.bool_()), ("verifier_complete", pa.bool_()),
    ("failure_reason", pa.string()), ("plan_error", pa.string()), ("length", pa.int32()), ("decisions", pa.int32()),
    ("reset_s", pa.float64()), ("sample_s", pa.float64()), ("verify_s", pa.float64()), ("act_s", pa.float64()),
    ("render_s", pa.float64()), ("mcap_path", pa.string()), ("plan_json", pa.string()),
    ("steps_version", pa.int64()), ("final_frame_png", pa.binary()), ("audit_s", pa.float64()),
    # how it ended (the failure taxonomy): the source still held at the last step, its xy distance to the target
    ("held_at_end", pa.bool_()), ("final_target_distance_m", pa.float64()),
])  # fmt: skip
STEP_SCHEMA = pa.schema([
    ("episode_id", pa.string()), ("t", pa.int32()), ("decision", pa.int32()), ("state", pa.list_(pa.float64())),
    ("action", pa.list_(pa.float64())), ("chosen", pa.int32()), ("scores", pa.list_(pa.float64())),
    ("ee_px", pa.list_(pa.float64())), ("frame_png", pa.binary()),
    # the decision's N candidate chunks, each flattened (H * 7), on its first step only (null on the others)
    ("candidates", pa.list_(pa.list_(pa.float64()))),
    # audit only: the privileged lookahead's potential of each candidate (null when not audited)
    ("oracle", pa.list_(pa.float64())),
])  # fmt: skip
AUDIT_SCHEMA = pa.schema([
    ("episode_id", pa.string()), ("decision", pa.int32()), ("oracle", pa.list_(pa.float64())),
    ("method", pa.string()),  # how the potentials were obtained: "replay" (deterministic re-simulation)
])  # fmt: skip


class StoreError(RuntimeError):
    pass


@runtime_checkable
class Store(Protocol):
    """What the pipeline reads and writes episodes through (EpisodeStore is the Delta Lake one): whole episodes
    appended atomically under a new version, read back as they were at any version."""

    root: Path

    def exists(self) -> bool: ...

    def version(self) -> int | None: ...

    def append(self, records: list, **columns) -> int:
        """Commit whole episodes (`steering.EpisodeRecord`s), `columns` filling the fields they lack; the version."""
        ...

    def episodes(self, version: int | None = None, *, frames: bool = True) -> pa.Table: ...

    def steps(self, episode_ids: list[str] | None = None, version: int | None = None,
              columns: list[str] | None = None) -> pa.Table: ...  # fmt: skip

    def append_audits(self, rows: list[dict]) -> int | None:
        """Commit audit-by-replay labels of episodes not labelled yet (AUDIT_SCHEMA rows)."""
        ...

    def audited_ids(self, episode_ids: list[str] | set[str] | None = None) -> set[str]: ...


def _as_schema(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """The table in the declared types (Delta's datafusion reader returns string_view / binary_view columns);
    columns added to the schema after a store was written read as nulls in its older rows."""
    names = set(table.column_names)
    columns = [table.column(f.name).cast(f.type) if f.name in names else pa.nulls(len(table), f.type) for f in schema]
    return pa.Table.from_arrays(columns, schema=schema)


def _present(delta, names: list[str]) -> list[str]:
    """The wanted columns that this table version has (a store written before a column was added lacks it)."""
    have = {f.name for f in delta.schema().fields}
    return [n for n in names if n in have]


def _is_commit(name: str) -> bool:
    """A Delta log entry that makes a version readable: `<version>.json` or a `<version>.checkpoint...parquet`
    (after log cleanup only checkpoints may be left); not delta-rs's `_commit_<uuid>.json.tmp`."""
    return name[:1].isdigit() and (name.endswith(".json") or name.endswith(".parquet"))


class EpisodeStore:
    """The `Store` on Delta Lake (the module docstring)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.episodes_path = self.root / "episodes"
        self.steps_path = self.root / "steps"
        self.audits_path = self.root / "audits"

    def exists(self) -> bool:
        """True once the first commit is in the log. delta-rs creates `_delta_log/` and writes the first commit
        as a temporary file before renaming it into place: a reader that took the folder alone for a table
        could open it in between and fail (a flywheel polled while it writes its first batch)."""
        log = self.episodes_path / "_delta_log"
        return log.is_dir() and any(_is_commit(p.name) for p in log.iterdir())

    def version(self) -> int | None:
        from deltalake import DeltaTable

        return DeltaTable(str(self.episodes_path)).version() if self.exists() else None

    def append(self, records: list, **columns) -> int:
        """Commit whole episodes (`steering.EpisodeRecord`s); `columns` fill episode fields the records lack
        (round, split, config_hash, checkpoint_id, ...). Returns the new store version."""
        if not records:
            raise StoreError("nothing to append")
        # One append at a time across threads and processes: two writers creating a fresh store at once both
        # write version 0 and one fails ("Protocol changed since last commit"), and between an append and the
        # version read after it another writer's commit could land and be recorded as this one's.
        with exclusive(self.root / ".locks" / "append.lock"):
            return self._append(records, columns)

    def _append(self, records: list, columns: dict) -> int:
        from deltalake import DeltaTable, write_deltalake

        steps = [row for r in records for row in r.steps]
        self._drop_orphan_steps([r.episode["episode_id"] for r in records])
        # schema_mode="merge": a store written before a column was added takes the new column (older rows: null)
        write_deltalake(str(self.steps_path), pa.Table.from_pylist(steps, schema=STEP_SCHEMA), mode="append",
                        schema_mode="merge")  # fmt: skip
        steps_version = DeltaTable(str(self.steps_path)).version()
        rows = []
        for r in records:
            row = {**columns, **r.episode, "plan_json": json.dumps(r.plan) if r.plan else None,
                   "steps_version": steps_version}  # fmt: skip
            if isinstance(row.get("verifier_params"), dict):
                row["verifier_params"] = json.dumps(row["verifier_params"], sort_keys=True)
            rows.append({name: row.get(name) for name in EPISODE_SCHEMA.names})
        write_deltalake(str(self.episodes_path), pa.Table.from_pylist(rows, schema=EPISODE_SCHEMA), mode="append",
                        schema_mode="merge")  # fmt: skip
        return DeltaTable(str(self.episodes_path)).version()

    def _drop_orphan_steps(self, episode_ids: list[str]) -> None:
        """Episode ids are derived from what defines an episode (steering/episode.py), so an append killed between
        its two commits leaves step rows under the very ids its re-run appends: delete them first, or the episode
        would read its steps twice. Only ids with no episode row are ever appended (a batch skips what the store
        holds), so every such row is an orphan; older versions keep them for time travel, as Delta does."""
        from deltalake import DeltaTable

        if not DeltaTable.is_deltatable(str(self.steps_path)):
            return
        steps = DeltaTable(str(self.steps_path))
        wanted = sorted(set(episode_ids))
        found = steps.to_pyarrow_table(
            columns=["episode_id"], filters=[("episode_id", "in", wanted)], engine="datafusion"
        )
        if found.num_rows:
            quoted = ", ".join("'" + i.replace("'", "''") + "'" for i in wanted)
            steps.delete(f"episode_id IN ({quoted})")

    def episodes(self, version: int | None = None, *, frames: bool = True) -> pa.Table:
        """Episode rows at `version` (default: the latest); frames=False leaves out the final camera frames,
        most of the table's bytes, for callers that need only the metadata."""
        from deltalake import DeltaTable

        if not self.exists():
            raise StoreError(f"no episode store at {self.root}")
        schema = EPISODE_SCHEMA if frames else pa.schema([f for f in EPISODE_SCHEMA if f.name != "final_frame_png"])
        delta = DeltaTable(str(self.episodes_path), version=version)
        table = delta.to_pyarrow_table(columns=_present(delta, schema.names), engine="datafusion")
        return _as_schema(table, schema)

    def steps(self, episode_ids: list[str] | None = None, version: int | None = None,
              columns: list[str] | None = None) -> pa.Table:  # fmt: skip
        """Step rows of the given episodes (default: all episodes at `version`), in (episode, t) order; only
        `columns` (plus episode_id and t) when given: the frames are most of the bytes."""
        from deltalake import DeltaTable

        episodes = self.episodes(version, frames=False)
        wanted = episode_ids if episode_ids is not None else episodes.column("episode_id").to_pylist()
        steps_version = max(episodes.column("steps_version").to_pylist(), default=None)
        schema = STEP_SCHEMA
        if columns is not None:
            # the audits are joined on (episode, decision): read the decision whenever the labels are asked for
            joined = {"decision"} if "oracle" in columns else set()
            schema = pa.schema([f for f in STEP_SCHEMA if f.name in {"episode_id", "t", *columns, *joined}])
        if not wanted:
            return schema.empty_table()
        # Filter in the reader, never after: the steps table holds every camera frame of every episode (GBs once
        # a store has served a few experiments), and reading it whole to keep a few hundred episodes made an
        # export peak at 16 GB. Delta's file statistics let the reader skip the files that hold none of them.
        delta = DeltaTable(str(self.steps_path), version=steps_version)
        wanted_filter = [("episode_id", "in", sorted(set(wanted)))]
        table = delta.to_pyarrow_table(columns=_present(delta, schema.names), filters=wanted_filter,
                                       engine="datafusion")  # fmt: skip
        table = _as_schema(table, schema).sort_by([("episode_id", "ascending"), ("t", "ascending")])
        return self._with_audits(table) if "oracle" in schema.names else table

    def append_audits(self, rows: list[dict]) -> int | None:
        """Commit audit rows (AUDIT_SCHEMA) of episodes not audited yet; rows of an episode already audited are
        left out, so a replay killed and run again never labels a decision twice. Returns the audits table's
        version (None when nothing was new)."""
        from deltalake import DeltaTable, write_deltalake

        with exclusive(self.root / ".locks" / "append.lock"):
            done = self.audited_ids({r["episode_id"] for r in rows})
            fresh = [{name: r.get(name) for name in AUDIT_SCHEMA.names} for r in rows if r["episode_id"] not in done]
            if not fresh:
                return None
            write_deltalake(str(self.audits_path), pa.Table.from_pylist(fresh, schema=AUDIT_SCHEMA), mode="append")
            return DeltaTable(str(self.audits_path)).version()

    def audits(self, episode_ids: list[str] | set[str] | None = None) -> pa.Table:
        """Audit rows (all, or of the given episodes), empty when nothing was ever audited by replay."""
        from deltalake import DeltaTable

        if not DeltaTable.is_deltatable(str(self.audits_path)):
            return AUDIT_SCHEMA.empty_table()
        delta = DeltaTable(str(self.audits_path))
        filters = None if episode_ids is None else [("episode_id", "in", sorted(set(episode_ids)))]
        if filters is not None and not filters[0][2]:
            return AUDIT_SCHEMA.empty_table()
        return _as_schema(delta.to_pyarrow_table(filters=filters, engine="datafusion"), AUDIT_SCHEMA)

    def audited_ids(self, episode_ids: list[str] | set[str] | None = None) -> set[str]:
        """The episodes (of those given) that the audits table labels."""
        return set(self.audits(episode_ids).column("episode_id").to_pylist())

    def _with_audits(self, table: pa.Table) -> pa.Table:
        """`table` (step rows with `decision` and `oracle`) with each null oracle filled from the audits table."""
        oracle = table.column("oracle").to_pylist()
        missing = {e for e, o in zip(table.column("episode_id").to_pylist(), oracle, strict=True) if o is None}
        if not missing:
            return table
        audited = {(r["episode_id"], r["decision"]): r["oracle"] for r in self.audits(missing).to_pylist()}
        if not audited:
            return table
        keys = zip(table.column("episode_id").to_pylist(), table.column("decision").to_pylist(), strict=True)
        filled = [o if o is not None else audited.get(key) for o, key in zip(oracle, keys, strict=True)]
        index = table.schema.get_field_index("oracle")
        return table.set_column(index, "oracle", pa.array(filled, pa.list_(pa.float64())))

    def parquet_files(self, table: str = "episodes", version: int | None = None) -> list[str]:
        from deltalake import DeltaTable

        path = self.episodes_path if table == "episodes" else self.steps_path
        return DeltaTable(str(path), version=version).file_uris()


def labelled_ids(store, rows: list[dict]) -> set[str]:
    """Ids of the episode rows whose decisions carry the lookahead's labels: audited at collection (they spent
    audit time) or by replay since (the audits table)."""
    inline = {r["episode_id"] for r in rows if (r.get("audit_s") or 0) > 0}
    rest = {r["episode_id"] for r in rows} - inline
    return inline | (store.audited_ids(rest) if rest else set())


def batch_rows(store, batch_ids: list[str], version: int | None = None) -> list[dict]:
    """Episode rows of the given batches (without frames)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if not store.exists():
        return []
    table = store.episodes(version, frames=False)
    return table.filter(pc.is_in(table.column("batch_id"), value_set=pa.array(batch_ids, pa.string()))).to_pylist()
