"""Damaged files and full disks, each run for real and counted for the reliability page (docs/reliability.md).

`damage_cases(root)`: on a data root of its own (a flywheel's: store, MCAP logs, LeRobot datasets, checkpoints)
each case damages one file as a dying disk or a killed writer would, runs the checker a user runs (`veritas store
check`, `veritas reliability check-root`, or the step that reads the file), and where a repair is safe runs it
(`veritas store check --repair`) and counts the committed episodes it kept, set aside by name, or lost. The root
is restored from a pristine copy between cases. Two cases fill a real disk: a small tmpfs mounted for the case
(or, where mounting is not allowed, ENOSPC injected into the same build: the summary says which). The kill
campaign is flows/campaigns/kills.py."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import veritas_core.data.export as export
import veritas_core.generators.lerobot_train as train
from flows.campaigns.kills import (
    ROOT,
)
from veritas_core.data.export import export_lerobot
from veritas_core.data.lerobot_io import is_dataset
from veritas_core.data.root_check import check_data_root
from veritas_core.data.selection import Selection
from veritas_core.data.store import EpisodeStore
from veritas_core.data.store_check import check_store, repair_store
from veritas_core.generators.features import FeatureEncoder
from veritas_core.generators.lerobot_train import TrainingError
from veritas_core.staging import DiskFullError
from veritas_core.training.finetune import finetune


def _newest(folder: Path, pattern: str) -> Path:
    return max(folder.rglob(pattern), key=lambda p: (p.stat().st_mtime_ns, str(p)))


def _truncate(path: Path, keep: float = 0.5) -> None:
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * keep)])


def _store_ids(store: Path) -> set[str]:
    return set(EpisodeStore(store).episodes(frames=False).column("episode_id").to_pylist())


def _store_case(root: Path, damage) -> dict:
    """Damage the store, check it, repair it where that is safe, and account for every committed episode."""
    store = root / "store"
    before = _store_ids(store)
    victim, repairable = damage(store)
    report = check_store(store)
    named = [f for f in report.errors() if f.where == str(victim)]
    first = (named or report.errors() or [None])[0]
    outcome = {"file": str(victim.relative_to(root)), "detected": bool(named),
               "message": first.detail[:300] if first else None, "repairable": repairable}  # fmt: skip
    if repairable:
        repaired = repair_store(store)
        after = _store_ids(store) if repaired.ok else set()
        set_aside = set(repaired.set_aside)
        outcome |= {"repaired": repaired.ok, "repair": repaired.repaired,
                    "episodes_before": len(before), "episodes_after": len(after), "set_aside_named": len(set_aside),
                    "episodes_lost": len(before - after - set_aside),
                    "victim_kept": victim.is_file()}  # fmt: skip
    else:
        outcome["fix"] = named[0].fix if named and named[0].fix else "restore the file or folder from a backup"
    return outcome


def _truncated_table_file(table: str):
    def damage(store: Path):
        victim = _newest(store / table, "*.parquet")
        _truncate(victim)  # a writer killed mid-file, or a disk that filled
        return victim, True

    return damage


def _deleted_log_entry(store: Path):
    entry = store / "episodes" / "_delta_log" / f"{1:020d}.json"
    entry.unlink()
    return entry, False  # the versions after a gap cannot be replayed: only a backup brings them back


def _truncated_mcap(store: Path):
    rows = EpisodeStore(store).episodes(frames=False).to_pylist()
    victim = Path(sorted(r["mcap_path"] for r in rows if r["mcap_path"])[0])
    _truncate(victim)
    return victim, False  # the episode's rows are whole; its log is what is lost


def _root_case(root: Path, damage, *, reader=None, rerun: list[str] | None = None) -> dict:
    """Damage a dataset or checkpoint, then check the whole root, and (`reader`) run the step that reads it;
    with `rerun` (the command that built the root), apply the fix the check names and check again."""
    victim, folder = damage(root)
    report, _ = check_data_root(root)
    named = [f for f in report.errors() if f.where in (str(victim), str(folder))]
    outcome = {"file": str(victim.relative_to(root)), "detected": bool(named),
               "message": named[0].detail[:300] if named else None, "repairable": False,
               "fix": named[0].fix if named else None}  # fmt: skip
    if reader is not None:
        try:
            reader(root, folder)
            outcome |= {"step_refused": False, "step_message": None}
        except Exception as exc:  # the step's own error is what the user sees: it must name the file
            outcome |= {"step_refused": victim.name in str(exc) or folder.name in str(exc),
                        "step_message": f"{type(exc).__name__}: {str(exc)[:300]}"}  # fmt: skip
        outcome["detected"] = outcome["detected"] and outcome["step_refused"]
    if rerun is not None and named:
        outcome |= _apply_fix(root, folder, rerun)
    return outcome


def _apply_fix(root: Path, folder: Path, rerun: list[str]) -> dict:
    """The fix a dataset or checkpoint finding names: delete the folder, rerun the command as it was (no flag:
    the cached step whose output it was rebuilds it). Which steps ran again, not Cached, is read from the log."""
    before = len(_store_ids(root / "store"))
    shutil.rmtree(folder)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    run = subprocess.run(rerun, env=env, cwd=ROOT, capture_output=True, timeout=1800)
    log = (run.stdout + run.stderr).decode(errors="replace")
    ran = sorted(set(re.findall(r"Task run '([^']+)' - Finished in state Completed\(\)", log)))
    report, store = check_data_root(root)
    after = len(_store_ids(root / "store"))
    return {"repairable": True, "repair": "deleted the folder, reran the same command", "steps_rerun": ran,
            "repaired": run.returncode == 0 and folder.is_dir() and report.ok and store["ok"] and after == before,
            "rerun_exit": run.returncode, "rebuilt": folder.is_dir(), "episodes_before": before,
            "episodes_after": after, "episodes_lost": max(0, before - after),
            "rerun_log_tail": run.stderr.decode(errors="replace")[-600:] if run.returncode else None}  # fmt: skip


def _base_checkpoint(root: Path) -> Path:
    return sorted((root / "checkpoints").glob("pretrain-*/pretrained_model"))[0]


def _auto_dataset(root: Path) -> Path:
    """A dataset the flywheel exported (else any): the one its fine-tune reads."""
    datasets = sorted(p for p in (root / "lerobot").iterdir() if (p / "meta" / "info.json").is_file())
    return next((p for p in datasets if p.name.startswith("auto-")), datasets[-1])


def _truncated_dataset_parquet(root: Path):
    dataset = _auto_dataset(root)
    victim = sorted((dataset / "data").rglob("*.parquet"))[0]
    _truncate(victim)
    return victim, dataset


def _corrupted_info(root: Path):
    dataset = _auto_dataset(root)
    info = dataset / "meta" / "info.json"
    info.write_text(info.read_text()[: info.stat().st_size // 2])
    return info, dataset


def _truncated_weights(root: Path):
    checkpoint = _base_checkpoint(root)
    weights = checkpoint / "model.safetensors"
    _truncate(weights)
    return weights, checkpoint.parent


def _finetune_on(root: Path, dataset: Path) -> None:
    finetune(_base_checkpoint(root), dataset, root / "scratch", steps=2, lr=1e-4, batch_size=4)


def _load_policy(root: Path, checkpoint: Path) -> None:
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator  # lazy: it imports torch (import cost)

    LeRobotGenerator(checkpoint / "pretrained_model")


@contextlib.contextmanager
def small_filesystem(path: Path, size_kb: int):
    """A tmpfs of `size_kb` mounted at `path` for the block; raises PermissionError where mounting is not
    allowed (not root, or a container without the capability)."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                             capture_output=True, text=True)  # fmt: skip
    if mounted.returncode != 0:
        raise PermissionError(f"cannot mount a small filesystem at {path}: {mounted.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _fill(folder: Path, leave_kb: int) -> Path:
    """Fill the filesystem under `folder` until `leave_kb` are free; the filler file, to remove later."""
    filler = folder / "filler.bin"
    free = shutil.disk_usage(folder).free - leave_kb * 1024
    with open(filler, "wb") as handle:
        while free > 0:
            chunk = min(free, 1 << 20)
            try:
                handle.write(b"\0" * chunk)
                handle.flush()
            except OSError:
                break
            free -= chunk
    return filler


def _full_disk_case(root: Path, workdir: Path, step: str) -> dict:
    """`step` ("export" or "fine-tune") on a data root whose disk fills mid-build: a DiskFullError naming the
    folder and the fix, nothing under the final name, what was there before untouched, and the same call
    building it once space is freed."""
    store = EpisodeStore(root / "store")
    ids = tuple(sorted(_store_ids(root / "store")))
    base = _base_checkpoint(root)
    encoder = FeatureEncoder.load(base)

    def selection(part: tuple[str, ...]) -> Selection:
        return Selection(f"{step}-{len(part)}", store.version(), "all", {}, part)

    def build(target_root: Path) -> Path:
        if step == "export":
            return export_lerobot(store, selection(ids), encoder, target_root)
        return finetune(base, _auto_dataset(root), target_root, steps=2, lr=1e-4, batch_size=4)

    def attempt(disk: Path, fill) -> dict:
        earlier = export_lerobot(store, selection(ids[:1]), encoder, disk)  # there before the disk fills
        filler = fill(disk)
        try:
            build(disk)
            return {"detected": False, "message": "the build finished on a full disk"}
        except DiskFullError as exc:
            message = str(exc)
        except Exception as exc:  # anything else is a confusing error: counted as undetected
            return {"detected": False, "message": f"{type(exc).__name__}: {str(exc)[:300]}"}
        outputs = disk / ("lerobot" if step == "export" else "checkpoints")
        published = [p.name for p in outputs.iterdir() if not p.name.startswith(".")] if outputs.is_dir() else []
        untouched = is_dataset(earlier)
        filler.unlink()
        rebuilt = build(disk)
        return {"detected": "no space left" in message and "free space" in message, "message": message[:300],
                "published_half": [p for p in published if p != earlier.name],
                "earlier_untouched": untouched, "repairable": True,
                "repaired": rebuilt.exists()}  # fmt: skip

    disk = workdir / f"full-{step}"
    try:
        with small_filesystem(disk, 8 * 1024 if step == "export" else 24 * 1024):
            outcome = attempt(disk, lambda d: _fill(d, leave_kb=16))
            outcome["disk"] = "a real full disk (tmpfs)"
    except PermissionError as exc:
        outcome = _injected_full_disk(disk, attempt, step)
        outcome["disk"] = f"ENOSPC injected ({exc})"
    return outcome | {"file": f"{'lerobot' if step == 'export' else 'checkpoints'}/ (the folder being built)"}


def _injected_full_disk(disk: Path, attempt, step: str) -> dict:
    """Where no small filesystem can be mounted: the same build, failing as a full disk makes it fail."""
    from unittest import mock

    shutil.rmtree(disk, ignore_errors=True)
    disk.mkdir(parents=True)
    if step == "export":
        real = export.write_dataset

        def failing(target, *args, **kwargs):
            real(target, *args, **kwargs)
            raise OSError(errno.ENOSPC, "No space left on device", str(target))

        patch = mock.patch.object(export, "write_dataset", failing)
    else:

        def failing(*args, **kwargs):
            raise TrainingError("lerobot-train exited 1; last lines of train.log:\nOSError: [Errno 28] No space left")

        patch = mock.patch.object(train, "run_lerobot_train", failing)

    class Freed:
        """What `attempt` removes to free the space: here, the injection."""

        @staticmethod
        def unlink() -> None:
            with contextlib.suppress(RuntimeError):  # already stopped
                patch.stop()

    def fill(_disk):
        patch.start()
        return Freed

    try:
        result = attempt(disk, fill)
    finally:
        Freed.unlink()
    return result


def _store(damage):
    return lambda root, work, rerun: _store_case(root, damage)


def _in_root(damage, reader=None):
    return lambda root, work, rerun: _root_case(root, damage, reader=reader, rerun=rerun)


def _full_disk(step: str):
    return lambda root, work, rerun: _full_disk_case(root, work, step)


# case -> (root, workdir, rerun) -> outcome
DAMAGE_CASES = {
    "truncated episodes-table Parquet file": _store(_truncated_table_file("episodes")),
    "truncated steps-table Parquet file": _store(_truncated_table_file("steps")),
    "deleted Delta log entry": _store(_deleted_log_entry),
    "truncated MCAP log": _store(_truncated_mcap),
    "truncated LeRobot dataset Parquet file": _in_root(_truncated_dataset_parquet),
    "corrupted LeRobot info.json": _in_root(_corrupted_info, reader=_finetune_on),
    "truncated model.safetensors": _in_root(_truncated_weights, reader=_load_policy),
    "full disk during an export": _full_disk("export"),
    "full disk during lerobot-train": _full_disk("fine-tune"),
}


def damage_cases(root: Path, workdir: Path, *, rerun: list[str] | None = None, cases: list[str] | None = None,
                 on_event=print) -> dict:  # fmt: skip
    """Every damage case on `root` (damaged and restored case by case: give it a root of its own). `rerun`: the
    command that built the root, to apply the fixes that rebuild a dataset or checkpoint (else only named)."""
    root, workdir = Path(root), Path(workdir)
    pristine = workdir / "pristine"
    shutil.copytree(root, pristine, symlinks=True)
    started = time.perf_counter()
    results = []
    try:
        for name in cases or list(DAMAGE_CASES):
            t0 = time.perf_counter()
            outcome = {"case": name, **DAMAGE_CASES[name](root, workdir, rerun), "seconds": 0.0}
            outcome["seconds"] = round(time.perf_counter() - t0, 1)
            results.append(outcome)
            on_event(f"{name}: {'detected' if outcome['detected'] else 'NOT DETECTED'}"
                     + (f", repaired: {outcome.get('repaired')}" if outcome.get("repairable") else ""))  # fmt: skip
            shutil.rmtree(root)
            shutil.copytree(pristine, root, symlinks=True)
    finally:
        if not root.exists():
            shutil.copytree(pristine, root, symlinks=True)
        shutil.rmtree(pristine, ignore_errors=True)
    results = without_paths(results, {str(root): "<root>", str(workdir): "<work>"})
    repairable = [r for r in results if r.get("repairable")]
    return {"cases_tried": len(results), "detected": sum(r["detected"] for r in results),
            "undetected": [r["case"] for r in results if not r["detected"]],
            "repairable": len(repairable), "repaired": sum(bool(r.get("repaired")) for r in repairable),
            "episodes_lost": sum(r.get("episodes_lost", 0) for r in results),
            "set_aside_named": sum(r.get("set_aside_named", 0) for r in results),
            "seconds": round(time.perf_counter() - started, 1), "cases": results}  # fmt: skip


def without_paths(value, names: dict[str, str]):
    """`value` with these folders' absolute paths written by name: a committed summary names no machine's paths."""
    text = json.dumps(value)
    for path, name in names.items():
        text = text.replace(path, name)
    return json.loads(text)
