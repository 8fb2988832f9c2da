"""A flywheel lineage: a named sequence of finished rounds in the data root, which every run continues.

    <data root>/lineages/<name>/manifest.json   what each finished round made (its checkpoint, report, the batches
                                                a learned verifier learns from), written atomically once per round
    <data root>/lineages/<name>/lock            held by the one run that is advancing the lineage
    <data root>/lineages/<name>/report.md       success per round (unsteered and steered, 95% intervals), redrawn
                                                after every round, with lineage.png

Round k+1 collects with round k's recorded checkpoint on its own collection layouts (round k draws seeds from
rollout.seed + 10,000 k, so no two rounds share one), so a schedule that adds one round a night grows the
lineage instead of re-running it. Finished rounds are records, never recomputed:

- a finished round whose steps would be computed exactly as before (the same round key: config, parent
  checkpoint, the batches before it and the code version of every step) is walked again, and every task is Cached;
- a finished round whose key changed (an edit to code it ran, for example) is not run again: its record stands,
  the next round starts from its recorded checkpoint, and the run says so (`kept`). The lineage never forks
  silently, and never throws away what a week of nights made;
- a run whose config differs from the lineage's (apart from where and how it runs, and how many rounds it asks
  for) is refused, naming the fields, unless it says `allow_config_change`: then the new config is recorded on
  each round it runs.

This module is plain library code (no Prefect): flows/flywheel.py composes it with the cached steps.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.config import ExperimentConfig, config_key_record
from veritas_core.hashing import content_hash
from veritas_core.pipeline.versions import checkpoint_id

MANIFEST = "manifest.json"
# Fields that say where or how a run happens, or how far it goes: never a reason to refuse continuing a lineage.
LINEAGES = "lineages"  # <data root>/lineages/<name>/: manifest.json, lock, report.md, lineage.png
# what no round computes from: where it runs, its labels, how many rounds, and which recipes an experiment compares
NOT_LINEAGE = {"runtime": None, "name": None, "description": None, "flywheel": {"rounds", "lineage"},
               "experiments": {"finetune_recipes"}}  # fmt: skip


class LineageConflict(ValueError):
    """The run's config is not the lineage's, and it did not ask to continue under a new one."""


class LineageBusy(RuntimeError):
    """Another run holds the lineage's lock, and this one asked not to wait."""


def lineage_name(experiment: ExperimentConfig, override: str | None = None) -> str:
    name = override or experiment.flywheel.lineage or experiment.name
    if not name or any(c in name for c in "/\\\0") or name.startswith("."):
        raise ValueError(f"flywheel.lineage: {name!r} is not a usable lineage name (a folder name in the data root)")
    return name


def lineage_config(experiment: ExperimentConfig) -> dict:
    """The part of a config that decides what a lineage's rounds compute."""
    dumped = config_key_record(experiment.model_dump(mode="json"))
    for section, fields in NOT_LINEAGE.items():
        if fields is None:
            dumped.pop(section, None)
        else:
            dumped[section] = {k: v for k, v in dumped.get(section, {}).items() if k not in fields}
    return dumped


PURPOSES = ("demo", "rounds")  # the lineages the tool names for itself (lineage_named_by_config)


def lineage_named_by_config(experiment: ExperimentConfig, purpose: str) -> str:
    """A lineage of its own for `purpose` (the demo, an experiment's rounds), named by what its rounds compute: the
    same config finds its finished rounds (all Cached), another config (a new release's quickstart, other
    settings) starts its own instead of refusing to continue one built with another."""
    if purpose not in PURPOSES:
        raise ValueError(f"no lineage purpose {purpose!r}; the purposes: {', '.join(PURPOSES)}")
    return f"{experiment.name}-{purpose}-{content_hash(lineage_config(experiment), 8)}"


def results_name(experiment: ExperimentConfig, lineage: str) -> str:
    """The name a round's results go under (`experiments/flywheel/latest-<name>.json`, then
    `results/flywheel-<name>.json`): a lineage a person named (`--lineage`, flywheel.lineage) its own, so that a
    round of another lineage run under the same config does not overwrite the config's; the config's own lineage
    and those the tool names for itself (the demo's, an experiment's) the config's name, as before lineages had
    names."""
    if lineage in {experiment.name, *(lineage_named_by_config(experiment, p) for p in PURPOSES)}:
        return experiment.name
    return lineage


def config_changes(old: dict, new: dict, prefix: str = "", defaults: dict | None = None) -> list[str]:
    """'section.key: old -> new' for every field that differs (nested sections flattened). A field the old
    config does not have (recorded before the field existed) counts only where the new value is not its default:
    a release that adds a setting does not fork every lineage."""
    if defaults is None:
        defaults = lineage_config(ExperimentConfig.model_validate({"name": "defaults"}))
    out = []
    for key in sorted(set(old) | set(new)):
        a, b, default = old.get(key), new.get(key), (defaults or {}).get(key)
        if key not in old and b == default:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_changes(a, b, f"{prefix}{key}.", default if isinstance(default, dict) else {})
        elif a != b:
            out.append(f"{prefix}{key}: {json.dumps(a)} -> {json.dumps(b)}")
    return out


def round_key(experiment: ExperimentConfig, checkpoint_in: str, round_k: int, history: list, earlier: list,
              code: dict) -> str:  # fmt: skip
    """What decides a round's results: walking a finished round again is all Cached exactly when this is unchanged."""
    return content_hash({"config": lineage_config(experiment), "checkpoint_in": checkpoint_id(checkpoint_in),
                         "round": round_k, "history": history, "earlier": earlier, "code": code})  # fmt: skip


# Manifest fields that name files: stored relative to the data root when inside it, so a moved data root (or a copy
# of it) keeps its lineage; read back as absolute paths.
PATH_FIELDS = ("base_checkpoint", "checkpoint_in", "checkpoint_out", "report", "summary")


class Lineage:
    def __init__(self, root: Path, name: str) -> None:
        self.name = name
        self.root = Path(root).absolute()  # paths read back are absolute, as the steps hand them on
        self.folder = self.root / LINEAGES / name

    def _paths(self, entry: dict, to_disk: bool) -> dict:
        out = dict(entry)
        for field in PATH_FIELDS:
            if isinstance(out.get(field), str):
                path = Path(out[field])
                if to_disk:
                    inside = path.is_absolute() and path.resolve().is_relative_to(self.root.resolve())
                    out[field] = str(path.resolve().relative_to(self.root.resolve())) if inside else str(path)
                else:
                    out[field] = str(path if path.is_absolute() else self.root / path)
        return out

    @property
    def manifest_path(self) -> Path:
        return self.folder / MANIFEST

    def load(self) -> dict | None:
        if not self.manifest_path.is_file():
            return None
        try:
            manifest = json.loads(self.manifest_path.read_text())
        except json.JSONDecodeError as exc:  # written atomically, so only damage gets here: never overwrite it
            raise ValueError(f"{self.manifest_path} is not valid JSON ({exc}): the lineage's record is damaged; "
                             "restore it or start another lineage with --lineage NAME") from None  # fmt: skip
        manifest = self._paths(manifest, to_disk=False)
        manifest["rounds"] = [self._paths(r, to_disk=False) for r in manifest["rounds"]]
        return manifest

    def rounds(self) -> list[dict]:
        manifest = self.load()
        return manifest["rounds"] if manifest else []

    def finished(self) -> int:
        return len(self.rounds())

    def target(self, until: int | None, add: int | None, default: int) -> int:
        """The round a run goes to: `add` more than the lineage has now, else `until`, else `default`. Fixed before
        the run waits for the lock, so a run started while another makes round k+1 also asks for round k+1."""
        return self.finished() + add if add is not None else (until or default)

    def _write(self, manifest: dict) -> None:
        manifest = self._paths(manifest, to_disk=True)
        manifest["rounds"] = [self._paths(r, to_disk=True) for r in manifest["rounds"]]
        atomic_write_bytes(self.manifest_path, json.dumps(manifest, indent=2).encode())

    @contextlib.contextmanager
    def hold(self, target: int, on_wait=None, wait: bool = True, doing: str | None = None) -> Iterator[None]:
        """The lineage's lock, across processes and machines that share the data root's filesystem (flock: the
        kernel releases it if the holder dies, so a killed run never leaves the lineage locked). A second run
        waits, then finds the rounds the first one finished: two runs started at once make one round k+1.
        `wait=False`: LineageBusy, naming the holder, instead of waiting. `doing`: what the holder says it does
        (default: advancing to round `target`)."""
        import fcntl

        self.folder.mkdir(parents=True, exist_ok=True)
        with open(self.folder / "lock", "a+") as handle:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = (self.folder / "lock.holder").read_text() if (self.folder / "lock.holder").is_file() \
                    else "another run"  # fmt: skip
                if not wait:
                    raise LineageBusy(f"lineage {self.name} is held by {holder}") from None
                if on_wait:
                    on_wait(f"lineage {self.name} is being advanced by {holder}: waiting for it")
                fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                holder = f"pid {os.getpid()} on {socket.gethostname()} since {now()} ({doing or f'to round {target}'})"
                atomic_write_bytes(self.folder / "lock.holder", holder.encode())
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def start(self, experiment: ExperimentConfig, base: str) -> dict:
        manifest = {"name": self.name, "created": now(), "base_checkpoint": base,
                    "config": lineage_config(experiment), "rounds": []}  # fmt: skip
        self._write(manifest)
        return self.load()

    def check_config(self, experiment: ExperimentConfig, allow_change: bool) -> list[str]:
        """The fields in which this run's config differs from the lineage's latest; refused unless allowed."""
        manifest = self.load()
        recorded = manifest["rounds"][-1]["config"] if manifest["rounds"] else manifest["config"]
        changes = config_changes(recorded, lineage_config(experiment))
        if changes and not allow_change:
            done = len(manifest["rounds"])
            raise LineageConflict(
                f"lineage {self.name!r} ({done} round(s) in {self.folder}) was built with another config: "
                + "; ".join(changes)
                + ". Start a new lineage (--lineage NAME, or flywheel.lineage), or continue this one under the new "
                "config with --allow-config-change (recorded on every round it runs)"
            )
        return changes

    def record(self, entry: dict) -> None:
        """Append a finished round (rounds are added in order, once each)."""
        manifest = self.load()
        if entry["round"] != len(manifest["rounds"]) + 1:
            raise RuntimeError(f"lineage {self.name}: round {entry['round']} recorded after "
                               f"{len(manifest['rounds'])} round(s)")  # fmt: skip
        manifest["rounds"].append(entry | {"finished": now()})
        self._write(manifest)

    def annotate(self, round_k: int, field: str, value) -> None:
        """Add what was measured of a finished round after it finished (its collection's audit, when no later
        round has audited it yet); the round's summary, keyed and content-addressed, stays as written. Under
        the lineage's lock (hold)."""
        manifest = self.load()
        if not 1 <= round_k <= len(manifest["rounds"]):
            raise ValueError(f"lineage {self.name} has no finished round {round_k}")
        manifest["rounds"][round_k - 1][field] = value
        self._write(manifest)


def now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _overall(table: dict, label: str) -> dict | None:
    return (table.get(label) or {}).get("overall")


def lineage_rows(manifest: dict) -> list[dict]:
    """One row per policy in the lineage: round 0 is the base, round k its k-th fine-tune. Each: the checkpoint,
    its unsteered and steered success on the evaluation layouts (95% intervals), and for rounds >= 1 what made it:
    verified successes kept, D_auto's size, the learned verifier's ranking quality on the decisions it collected
    (Kendall tau against the privileged lookahead, when the collection was audited), distillation efficiency
    (fine-tuned unsteered - parent unsteered) / (parent steered - parent unsteered), and each phase's wall time."""
    rows, kept_before = [], 0
    summaries = [json.loads(Path(entry["summary"]).read_text()) for entry in manifest["rounds"]]
    for i, (entry, summary) in enumerate(zip(manifest["rounds"], summaries, strict=True)):
        table = summary["eval"]
        if not rows:
            rows.append({"round": 0, "checkpoint": checkpoint_id(entry["checkpoint_in"]),
                         "unsteered": _overall(table, "base"), "steered": _overall(table, "steered")})  # fmt: skip
        tuned = summary["checkpoint_out"] != summary["checkpoint_in"]
        unsteered = _overall(table, "fine-tuned" if tuned else "base")
        steered = _overall(table, "fine-tuned + steered" if tuned else "steered")
        parent_u, parent_s = _overall(table, "base"), _overall(table, "steered")
        efficiency = None
        if unsteered and parent_u and parent_s and parent_s["rate"] > parent_u["rate"]:  # else nothing to distil
            efficiency = (unsteered["rate"] - parent_u["rate"]) / (parent_s["rate"] - parent_u["rate"])
        # audited while it collected (older rounds), by replay when the next round started, or by replay on
        # request (`veritas rounds --audit`, recorded on the round's manifest entry); None until one of them
        audit = (
            summary.get("collection_audit")
            or ((summaries[i + 1].get("earlier_collection_audit") or {}) if i + 1 < len(summaries) else {})
            or entry.get("collection_audit")
            or {}
        )
        learned = summary.get("learned_verifier") or {}
        # a cumulative D_auto's selection holds every round's kept episodes so far: this round's are the rest
        kept = summary["selection"]["episodes"] - (kept_before if summary.get("d_auto_rule") == "cumulative" else 0)
        kept_before += kept
        rows.append({
            "round": entry["round"], "checkpoint": checkpoint_id(summary["checkpoint_out"]),
            "unsteered": unsteered, "steered": steered,
            "gain": (summary["differences"].get("fine-tuned - base") or {}).get("overall") if tuned else None,
            "validation": summary.get("validation"),
            "kept": kept,
            "d_auto": summary["dataset"].get("train_episodes", summary["dataset"].get("episodes")),
            "collected": sum(b["trials"] for b in summary["collect"]),
            "collect_success": sum(b["successes"] for b in summary["collect"]) / max(
                sum(b["trials"] for b in summary["collect"]), 1),
            "verifier": learned.get("model") or summary["verifier"],
            "verifier_tau": audit.get("kendall_tau"), "verifier_decisions": audit.get("decisions"),
            "verifier_efficiency": audit.get("selection_efficiency"),
            "distillation_efficiency": efficiency, "seconds": entry.get("phase_seconds", {}),
            "report": entry["report"], "finished": entry.get("finished"),
        })  # fmt: skip
    return rows


def latest_learned_model(root: Path, verifier: str, checkpoint: str | Path) -> dict | None:
    """The newest model of the learned `verifier` that a lineage in `root` steered `checkpoint` with: trained for a
    round that collected with it, or that evaluated it steered (a round's fine-tuned checkpoint is evaluated with its
    round's model). {"model", "lineage", "round", "finished"}, or None: what `veritas eval` and `rollout` use when
    the config names a learned verifier and no model."""
    wanted, best = checkpoint_id(checkpoint), None
    for manifest in sorted((Path(root) / LINEAGES).glob("*/manifest.json")):
        try:
            rounds = Lineage(root, manifest.parent.name).rounds()
        except ValueError:  # a damaged manifest is its own lineage's problem, said when that lineage runs
            continue
        for entry in rounds:
            if wanted not in (checkpoint_id(entry["checkpoint_in"]), checkpoint_id(entry["checkpoint_out"])):
                continue
            try:
                summary = json.loads(Path(entry["summary"]).read_text())
            except (OSError, ValueError):
                continue
            learned = summary.get("learned_verifier") or {}
            if summary.get("verifier") != verifier or not learned.get("model"):
                continue
            found = {"model": learned["model"], "lineage": manifest.parent.name, "round": entry["round"],
                     "finished": entry.get("finished") or ""}  # fmt: skip
            if best is None or (found["finished"], found["round"]) > (best["finished"], best["round"]):
                best = found
    return best


def write_lineage_files(line, per_task: int | None) -> dict:
    """The lineage's report (success per round, its plot) and its summary (every round against the base and
    against round 1, paired) written again from the manifest, and the pointer `veritas experiment results` follows
    to the summary: what a round redraws when it finishes, and `veritas rounds --audit` when it adds a measurement.
    Returns write_lineage_report's paths and Markdown."""
    from veritas_core.analysis.lineage_report import lineage_comparisons, lineage_summary, write_lineage_report

    manifest = line.load()
    rows = lineage_rows(manifest)
    written = write_lineage_report(line.name, rows, line.folder, per_task)
    comparisons = lineage_comparisons(manifest, line.root / "store")
    summary = line.folder / "summary.json"
    atomic_write_bytes(summary, json.dumps(lineage_summary(line.name, manifest, rows, comparisons, per_task),
                                           indent=1).encode())  # fmt: skip
    atomic_write_bytes(line.root / "experiments" / "lineage" / f"latest-{line.name}.json",
                       json.dumps({"results": str(summary)}).encode())  # fmt: skip
    return written
