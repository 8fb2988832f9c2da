"""Fault cases beside the kill campaign (flows/campaign.py), each run for real and counted for the reliability
page: damaged files, a full disk, outside services failing mid-run, and fuzzed configs.

- `damage_cases(root)`: on a data root of its own (a flywheel's: store, MCAP logs, LeRobot datasets, checkpoints)
  each case damages one file as a dying disk or a killed writer would, runs the checker a user runs (`veritas
  store check`, `veritas reliability check-root`, or the step that reads the file), and where a repair is safe
  runs it (`veritas store check --repair`) and counts the committed episodes it kept, set aside by name, or lost.
  The root is restored from a pristine copy between cases. Two cases fill a real disk: a small tmpfs mounted for
  the case (or, where mounting is not allowed, ENOSPC injected into the same build: the summary says which).
- `outage_cases(workdir)`: a flywheel whose planner is the HTTP VLM client pointed at a local stand-in endpoint
  (veritas_core/planning/stand_in_endpoint.py) that dies, or answers HTTP 500 for a minute, mid-collection; and
  a flywheel whose Prefect server restarts mid-flow. Does each run finish, with its episodes whole, and are the
  episodes planned during the outage marked `plan_error` and counted apart in the round reports?
- `fuzz_configs(examples)`: hypothesis over the config schema; every config is rejected naming its dotted key or
  accepted and usable by what runs first. A crash is anything else.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import shutil
import subprocess
import time
from collections import Counter
from pathlib import Path

from flows.campaigns.kills import (
    ROOT,
    CampaignServer,
    _command,
    episode_accounting,
    round_summaries,
    server_restart_case,
)

# --- damage -----------------------------------------------------------------------------------------------------


def _newest(folder: Path, pattern: str) -> Path:
    return max(folder.rglob(pattern), key=lambda p: (p.stat().st_mtime_ns, str(p)))


def _truncate(path: Path, keep: float = 0.5) -> None:
    path.write_bytes(path.read_bytes()[: int(path.stat().st_size * keep)])


def _store_ids(store: Path) -> set[str]:
    from veritas_core.data.store import EpisodeStore

    return set(EpisodeStore(store).episodes(frames=False).column("episode_id").to_pylist())


def _store_case(root: Path, damage) -> dict:
    """Damage the store, check it, repair it where that is safe, and account for every committed episode."""
    from veritas_core.data.store_check import check_store, repair_store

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
    from veritas_core.data.store import EpisodeStore

    rows = EpisodeStore(store).episodes(frames=False).to_pylist()
    victim = Path(sorted(r["mcap_path"] for r in rows if r["mcap_path"])[0])
    _truncate(victim)
    return victim, False  # the episode's rows are whole; its log is what is lost


def _root_case(root: Path, damage, *, reader=None, rerun: list[str] | None = None) -> dict:
    """Damage a dataset or checkpoint, then check the whole root, and (`reader`) run the step that reads it;
    with `rerun` (the command that built the root), apply the fix the check names and check again."""
    from veritas_core.data.root_check import check_data_root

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
    from veritas_core.data.root_check import check_data_root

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
    from veritas_core.training.finetune import finetune

    finetune(_base_checkpoint(root), dataset, root / "scratch", steps=2, lr=1e-4, batch_size=4)


def _load_policy(root: Path, checkpoint: Path) -> None:
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator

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
    from veritas_core.data.export import export_lerobot
    from veritas_core.data.lerobot_io import is_dataset
    from veritas_core.data.selection import Selection
    from veritas_core.data.store import EpisodeStore
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.staging import DiskFullError
    from veritas_core.training.finetune import finetune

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

    from veritas_core.generators.lerobot_train import TrainingError

    shutil.rmtree(disk, ignore_errors=True)
    disk.mkdir(parents=True)
    if step == "export":
        import veritas_core.data.export as export

        real = export.write_dataset

        def failing(target, *args, **kwargs):
            real(target, *args, **kwargs)
            raise OSError(errno.ENOSPC, "No space left on device", str(target))

        patch = mock.patch.object(export, "write_dataset", failing)
    else:
        import veritas_core.generators.lerobot_train as train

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
    results = _without_paths(results, {str(root): "<root>", str(workdir): "<work>"})
    repairable = [r for r in results if r.get("repairable")]
    return {"cases_tried": len(results), "detected": sum(r["detected"] for r in results),
            "undetected": [r["case"] for r in results if not r["detected"]],
            "repairable": len(repairable), "repaired": sum(bool(r.get("repaired")) for r in repairable),
            "episodes_lost": sum(r.get("episodes_lost", 0) for r in results),
            "set_aside_named": sum(r.get("set_aside_named", 0) for r in results),
            "seconds": round(time.perf_counter() - started, 1), "cases": results}  # fmt: skip


def _without_paths(value, names: dict[str, str]):
    """`value` with these folders' absolute paths written by name: a committed summary names no machine's paths."""
    text = json.dumps(value)
    for path, name in names.items():
        text = text.replace(path, name)
    return json.loads(text)


# --- outside services --------------------------------------------------------------------------------------------


def _planned_apart(result: dict) -> dict:
    """Episodes without a plan in the store, and as the round reports count them."""
    from veritas_core.data.store import EpisodeStore

    summaries = round_summaries(result)
    batches = {b["batch_id"]: b for s in summaries for b in [*s["collect"], *s["eval_batches"]]}
    rows = [r for r in EpisodeStore(summaries[0]["store"]).episodes(frames=False).to_pylist()
            if r["batch_id"] in batches]  # fmt: skip
    reported = sum(b.get("plan_errors", 0) for b in batches.values())
    reports = [(Path(r["report"])).read_text() for r in result["rounds"]]
    return {"episodes": len(rows), "planned": sum(1 for r in rows if r["plan_json"] and not r["plan_error"]),
            "plan_error": sum(1 for r in rows if r["plan_error"]), "plan_errors_reported": reported,
            "report_says_so": reported == 0 or any("plan_error" in text for text in reports),
            "errors_seen": sorted({r["plan_error"].split(":")[0] for r in rows if r["plan_error"]})}  # fmt: skip


def _vlm_outage_case(workdir: Path, name: str, fault, *, config: str, overrides: tuple[str, ...],
                     timeout: float) -> dict:  # fmt: skip
    from veritas_core.planning.stand_in_endpoint import StandInEndpoint

    root = workdir / name.replace(" ", "-")
    with StandInEndpoint() as vlm, CampaignServer(workdir / f"prefect-{root.name}") as server:
        planner = ("planner.kind=openai", f"planner.base_url={vlm.base_url}", "planner.model=offline-stand-in",
                   "planner.cache=false", "planner.max_retries=1", "planner.timeout_s=5")  # fmt: skip
        fault(vlm)
        t0 = time.perf_counter()
        run = subprocess.run(_command(config, root, (*overrides, *planner)), env=server.env, cwd=ROOT,
                             capture_output=True, timeout=timeout)  # fmt: skip
        outcome = {"case": name, "finished": run.returncode == 0, "exit": run.returncode,
                   "seconds": round(time.perf_counter() - t0, 1), "requests_answered": vlm.answered,
                   "requests_failed": vlm.failed, "listener_down": len(vlm.refused_from)}  # fmt: skip
    if run.returncode != 0:
        return outcome | {"log_tail": run.stderr.decode(errors="replace")[-2000:]}
    result = json.loads(run.stdout)
    return outcome | episode_accounting(result) | _planned_apart(result)


def outage_cases(workdir: Path, *, config: str = "configs/smoke.yaml", episodes_per_task: int = 4,
                 outage_s: float = 60.0, down_s: float = 20.0, after_calls: int = 4, server_restart: bool = True,
                 timeout: float = 1200.0, on_event=print) -> dict:  # fmt: skip
    """The VLM endpoint dying and coming back, answering 500s for `outage_s`, and the Prefect server restarting,
    each during a two-round flywheel (`config`, with `episodes_per_task` collected per task and round)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    overrides = (f"rollout.episodes_per_task={episodes_per_task}",)
    started = time.perf_counter()
    cases = [
        _vlm_outage_case(workdir, f"VLM endpoint down for {down_s:.0f} s after {after_calls} calls",
                         lambda vlm: vlm.die_for(down_s, after_calls=after_calls), config=config,
                         overrides=overrides, timeout=timeout),
        _vlm_outage_case(workdir, f"VLM endpoint answering HTTP 500 for {outage_s:.0f} s after {after_calls} calls",
                         lambda vlm: vlm.fail_for(outage_s, 500, after_calls=after_calls), config=config,
                         overrides=overrides, timeout=timeout),
    ]  # fmt: skip
    for case in cases:
        on_event(f"{case['case']}: {'finished' if case['finished'] else 'FAILED'}"
                 + (f", {case['plan_error']} of {case['plan_error'] + case['planned']} steered episodes without a plan"
                    if case["finished"]
                    else ""))  # fmt: skip
    if server_restart:
        restart = server_restart_case(workdir / "server-restart", config=config, on_event=on_event)
        cases.append({"case": f"Prefect server stopped {restart['after_s']:.0f} s into the flow, back "
                              f"{restart['down_s']:.0f} s later", **restart})  # fmt: skip
        on_event(f"{cases[-1]['case']}: {'finished' if restart['finished'] else 'FAILED'}")
    cases = _without_paths(cases, {str(workdir): "<work>"})
    whole = [c for c in cases if c["finished"]]
    return {"config": config, "cases_tried": len(cases), "runs_finished": len(whole),
            "episodes_lost": sum(c.get("episodes_lost", 0) for c in whole),
            "episodes_duplicated": sum(c.get("episodes_duplicated", 0) for c in whole),
            "without_plan": sum(c.get("plan_error", 0) for c in whole),
            "without_plan_reported": sum(c.get("plan_errors_reported", 0) for c in whole),
            "seconds": round(time.perf_counter() - started, 1), "cases": cases}  # fmt: skip


# --- fuzzed configs ----------------------------------------------------------------------------------------------


class FuzzCrash(Exception):
    """A fuzzed config that crashed, or was rejected without naming its key."""


def config_leaves(tree: dict, prefix: tuple = ()) -> list[tuple[str, ...]]:
    out = []
    for key, value in tree.items():
        if isinstance(value, dict) and value:
            out += config_leaves(value, (*prefix, key))
        else:
            out.append((*prefix, key))
    return out


def config_sections(tree: dict, prefix: tuple = ()) -> list[tuple[str, ...]]:
    out = [prefix]
    for key, value in tree.items():
        if isinstance(value, dict):
            out += config_sections(value, (*prefix, key))
    return out


def set_at(tree: dict, path: tuple[str, ...], value) -> dict:
    copy = dict(tree)
    if len(path) == 1:
        copy[path[0]] = value
    else:
        copy[path[0]] = set_at(dict(copy.get(path[0]) or {}), path[1:], value)
    return copy


def fuzz_bases() -> list[dict]:
    """The schema's defaults, with and without a pretraining corpus (which has validators of its own)."""
    from veritas_core.config import ExperimentConfig

    base = ExperimentConfig.model_validate({"name": "fuzz"}).model_dump(mode="json")
    return [base, {**base, "pretrain": {**base["pretrain"], "corpus": {"pairs": "all"}}}]


def yaml_values():
    """Anything YAML can say, nested a little."""
    from hypothesis import strategies as st

    scalars = (st.none() | st.booleans() | st.integers(-(10**12), 10**12) | st.text(max_size=12)
               | st.floats(allow_nan=True, allow_infinity=True))  # fmt: skip

    def nested(inner):
        return st.lists(inner, max_size=3) | st.dictionaries(st.text(min_size=1, max_size=6), inner, max_size=3)

    return st.recursive(scalars, nested, max_leaves=5)


def like(default):
    """Values of `default`'s own type, around it."""
    from hypothesis import strategies as st

    if isinstance(default, bool):
        return st.booleans()
    if isinstance(default, int):
        return st.integers(-2, max(4, 4 * default))
    if isinstance(default, float):
        return st.floats(-1.0, max(2.0, 4 * default), allow_nan=False)
    if isinstance(default, str):
        return st.sampled_from([default, "", default.upper(), default + "x"])
    if isinstance(default, list):
        return st.lists(st.sampled_from(default), max_size=len(default) + 1) if default else st.just([])
    return yaml_values()


def _value_at(tree: dict, path: tuple[str, ...]):
    for part in path:
        tree = tree[part]
    return tree


def used_first(config) -> None:
    """What every run does with a config before any episode: each must work on an accepted config."""
    from veritas_core.config import ExperimentConfig, config_hash
    from veritas_core.planning.planners import make_planner
    from veritas_core.steering.conditions import steer_settings

    if ExperimentConfig.model_validate(config.model_dump(mode="json")) != config:
        raise FuzzCrash("the accepted config does not round-trip")
    config_hash(config)
    steer_settings(config, "checkpoint", "steered", None, {})
    steer_settings(config, "checkpoint", "base", None, {})
    make_planner(config.planner)  # an endpoint is only called when a plan is asked for
    if config.pretrain.corpus is not None and sum(config.pretrain.corpus.demo_counts(config.sim.tasks).values()) == 0:
        raise FuzzCrash("an accepted corpus selects no demonstration")
    for value in (config.finetune.lr, config.verifier.alpha, config.pretrain.lr):
        if not math.isfinite(value):
            raise FuzzCrash(f"an accepted config has a non-finite setting ({value})")


def try_config(path: Path, raw: dict, changed: tuple[str, ...]) -> str:
    """ "rejected" (a ConfigError naming the file and the changed key or its section) or "accepted" (and usable);
    raises FuzzCrash otherwise."""
    import yaml

    from veritas_core.config import ConfigError, load_config

    path.write_text(yaml.safe_dump(raw, allow_unicode=True))
    try:
        config = load_config(path)
    except ConfigError as err:
        message = str(err)
        named = any(".".join(changed[:depth]) in message for depth in range(len(changed), 0, -1))
        if str(path) not in message or not named:
            raise FuzzCrash(f"rejected without naming {'.'.join(changed)}: {message[:200]}") from err
        return "rejected"
    except Exception as exc:  # anything but a ConfigError is a crash
        raise FuzzCrash(f"{type(exc).__name__} while loading: {str(exc)[:200]}") from exc
    try:
        used_first(config)
    except FuzzCrash:
        raise
    except Exception as exc:  # accepted, then crashed on first use
        raise FuzzCrash(f"accepted, then {type(exc).__name__} on first use: {str(exc)[:200]}") from exc
    return "accepted"


def fuzz_configs(workdir: Path, *, examples: int = 1000, seed: int = 0) -> dict:
    """`examples` fuzzed configs (one in four adds a key; the rest change one value: to anything YAML can say,
    or to a value of the default's type), counted by outcome."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hypothesis_seed
    from hypothesis import strategies as st

    path = Path(workdir) / "fuzz.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    counts: Counter = Counter()
    crashes: list[dict] = []
    bases = fuzz_bases()

    def record(raw: dict, changed: tuple[str, ...], value) -> None:
        try:
            counts[try_config(path, raw, changed)] += 1
        except FuzzCrash as exc:
            counts["crash"] += 1
            if len(crashes) < 10:
                crashes.append({"key": ".".join(changed), "value": repr(value)[:80], "error": str(exc)})

    @hypothesis_seed(seed)
    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(data=st.data())
    def run(data) -> None:
        base = data.draw(st.sampled_from(bases))
        kind = data.draw(st.integers(0, 3))
        if kind > 0:
            changed = data.draw(st.sampled_from(config_leaves(base)))
            # half of them anything YAML can say, half a value of the default's own type (mostly accepted: the
            # cases where a config that loads could still crash later)
            value = data.draw(yaml_values() if kind == 1 else like(_value_at(base, changed)))
            record(set_at(base, changed, value), changed, value)
            return
        where = data.draw(st.sampled_from(config_sections(base)))
        parent = base
        for part in where:
            parent = parent[part]
        key = data.draw(st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=3, max_size=10))
        if key not in parent:
            record(set_at(base, (*where, key), 1), (*where, key), 1)

    started = time.perf_counter()
    run()
    tried = sum(counts.values())
    return {"seed": seed, "examples": examples, "configs_tried": tried, "rejected_by_name": counts["rejected"],
            "accepted_and_usable": counts["accepted"], "crashes": counts["crash"], "crash_examples": crashes,
            "seconds": round(time.perf_counter() - started, 1)}  # fmt: skip


# --- the page ----------------------------------------------------------------------------------------------------


def markdown(kills: dict | None, damage: dict | None, outages: dict | None, fuzz: dict | None) -> str:
    """One row per campaign, then one row per damage and outage case."""
    rows = ["| campaign | tried | outcome | target (0 lost, 0 duplicated, 0 undetected) |", "|---|---|---|---|"]
    if kills:
        ok = not (kills["episodes_lost"] or kills["episodes_duplicated"] or kills["outputs_invalid"])
        rows.append(f"| kills (`veritas reliability kills`) | {kills['kills_tried']} | {kills['kills_landed']} "
                    f"landed and resumed; {kills['episodes_lost']} of {kills['episodes_expected']} episodes lost, "
                    f"{kills['episodes_duplicated']} duplicated, {kills['outputs_invalid']} outputs invalid | "
                    f"{'met' if ok else 'NOT met'} |")  # fmt: skip
    if damage:
        ok = not damage["undetected"] and not damage["episodes_lost"]
        rows.append(f"| damage (`veritas reliability damage`) | {damage['cases_tried']} | {damage['detected']} "
                    f"detected, naming the file; {damage['repaired']} of {damage['repairable']} repairable repaired; "
                    f"{damage['episodes_lost']} committed episodes lost ({damage['set_aside_named']} set aside by "
                    f"name) | {'met' if ok else 'NOT met'} |")  # fmt: skip
    if outages:
        ok = outages["runs_finished"] == outages["cases_tried"] and not outages["episodes_lost"]
        rows.append(f"| outside services (`veritas reliability outages`) | {outages['cases_tried']} | "
                    f"{outages['runs_finished']} runs finished; {outages['without_plan']} episodes without a plan, "
                    f"{outages['without_plan_reported']} counted apart in the reports; {outages['episodes_lost']} "
                    f"lost | {'met' if ok else 'NOT met'} |")  # fmt: skip
    if fuzz:
        rows.append(f"| fuzzed configs (`veritas reliability fuzz`) | {fuzz['configs_tried']} | "
                    f"{fuzz['rejected_by_name']} rejected naming the key, {fuzz['accepted_and_usable']} accepted and "
                    f"usable, {fuzz['crashes']} crashes | {'met' if not fuzz['crashes'] else 'NOT met'} |")  # fmt: skip
    out = ["\n".join(rows)]
    if damage:
        lines = ["| damage | file | detected | repaired | seconds |", "|---|---|---|---|---|"]
        for c in damage["cases"]:
            if not c.get("repairable"):
                fix = c.get("fix") or ""
                repaired = fix if fix.startswith("no safe repair") else f"no safe repair: {fix}"
            elif not c.get("repaired"):
                repaired = "NO"
            elif c.get("disk"):
                repaired = f"yes: built once space was freed ({c['disk'].split(' (')[0]})"
            elif "set_aside_named" in c:
                repaired = (f"yes: `--repair` restored the last intact version; {c['set_aside_named']} episode(s) "
                            "set aside by name")  # fmt: skip
            else:
                ran = sorted({name.split("-")[0] for name in c.get("steps_rerun", [])})
                repaired = ("yes: folder deleted, the same flywheel command rerun"
                            + (f" (not cached: {', '.join(ran)})" if ran else ""))  # fmt: skip
            lines.append(f"| {c['case']} | `{c['file']}` | {'yes' if c['detected'] else 'NO'} | {repaired} | "
                         f"{c['seconds']} |")  # fmt: skip
        out.append("\n".join(lines))
    if outages:
        lines = ["| outage | finished | steered episodes without a plan (reported) | lost | duplicated | seconds |",
                 "|---|---|---|---|---|---|"]  # fmt: skip
        for c in outages["cases"]:
            planless = "-"
            if "episodes" in c and "plan_error" in c:  # of the episodes that asked for a plan (steered ones)
                planless = f"{c['plan_error']} of {c['plan_error'] + c['planned']} ({c['plan_errors_reported']})"
            lines.append(f"| {c['case']} | {'yes' if c['finished'] else 'NO'} | {planless} | "
                         f"{c.get('episodes_lost', '-')} | {c.get('episodes_duplicated', '-')} | "
                         f"{c.get('seconds', '-')} |")  # fmt: skip
        out.append("\n".join(lines))
    return "\n\n".join(out)
