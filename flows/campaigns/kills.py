"""The kill campaign: a small flywheel (`veritas flywheel`, two rounds of the smoke profile by default) SIGKILLed
at seeded random moments, resumed each time, then checked against an uninterrupted run of the same config.

Each attempt runs the real command in its own process group, waits until its flow has begun, sleeps a seeded
random delay and kills the whole group (the CLI, Prefect's task threads, rollout workers, `lerobot-train`). What
was running at that moment is read from the campaign's own Prefect server (the task runs in state RUNNING), so
the table says which phases the kills landed in. After the last kill the command is run once more to the end, and
the data root is checked:
- every batch of the final summaries holds exactly its episodes in the store (none lost, none twice) and no
  episode sits under a batch the summaries do not name;
- every store version opens, every Parquet file has a footer, every LeRobot dataset opens with `LeRobotDataset`,
  every checkpoint loads, every selection and report parses (veritas_core/data/root_check.py);
- each round's summary equals the uninterrupted run's, once paths, store versions and resume counts (which
  differ by design) are set aside.

The first seven attempts each wait for one phase in pipeline order (pretraining, collection, selection, export,
fine-tuning, evaluation, report: each is then running for the first time, since everything before it is cached)
and kill within half a second of seeing it; the rest kill at random moments. The random delay is drawn from
U(0, cap), cap = 2 x the reference run's time / kills, so that the kills spread over the
whole run; a step longer than that could be killed every time and never finish (then the campaign would measure
one step over and over), so each kill that lands in the same phase as the one before doubles the cap for the
next attempt, and progress resets it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

from veritas_core.data.root_check import check_data_root
from veritas_core.data.store import EpisodeStore

ROOT = Path(__file__).resolve().parents[2]

# Task-run name prefix -> phase (task names: tasks/steps.py)
PHASES = {"pretrain": "pretraining", "collect": "collection", "select": "selection", "materialise": "export",
          "finetune": "fine-tuning", "eval": "evaluation", "report": "report",
          "train": "verifier training"}  # fmt: skip
# The first attempts each wait for one of these phases and kill inside it (short phases, a second or two on the
# smoke profile, are rarely hit at random); the rest kill at random moments.
TARGETS = ("pretraining", "collection", "selection", "export", "fine-tuning", "evaluation", "report")
# Keys of a round summary that differ between a killed-and-resumed run and an uninterrupted one by design.
VARYING = {"store_version", "resumed", "ran", "summary_id", "command", "seconds"}


class CampaignServer:
    """A Prefect server and database of the campaign's own (not the UI's), for this process's queries and every
    run it starts (`env`); `stop()` and `start()` again keep the port and the database (the restart case)."""

    def __init__(self, workdir: Path) -> None:
        self.home = Path(workdir) / "prefect"
        self.port: int | None = None
        self._server = None
        self._saved = {k: os.environ.get(k) for k in ("PREFECT_API_URL", "PREFECT_HOME")}

    def start(self) -> None:
        from prefect.server.api.server import SubprocessASGIServer

        os.environ["PREFECT_HOME"] = str(self.home)
        self._server = SubprocessASGIServer(self.port) if self.port else SubprocessASGIServer()
        self._server.start(timeout=120)
        self.port = self._server.port
        os.environ["PREFECT_API_URL"] = self._server.api_url

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None

    @property
    def env(self) -> dict:
        return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def __enter__(self) -> CampaignServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        for key, value in self._saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _command(config: str, root: Path, overrides: tuple[str, ...]) -> list[str]:
    sets = [a for o in (*overrides, f"runtime.data_root={root}") for a in ("--set", o)]
    return [sys.executable, "-m", "flows.cli", "flywheel", "-c", config, *sets, "--json"]  # the user's command


def _spawn(command: list[str], env: dict, out: Path, log: Path) -> subprocess.Popen:
    with out.open("wb") as stdout, log.open("ab") as stderr:
        return subprocess.Popen(command, env=env, cwd=ROOT, stdout=stdout, stderr=stderr, start_new_session=True)


def _client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _after(since: float):
    from datetime import UTC, datetime

    return datetime.fromtimestamp(since, tz=UTC)


def _attempt_flow_runs(since: float) -> list:
    """The flow runs (the flywheel and its subflows) an attempt started after `since`: a killed attempt's runs
    stay RUNNING on the server forever, so every query is limited to the current attempt's."""
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterStartTime

    with _client() as client:
        runs = client.read_flow_runs(flow_run_filter=FlowRunFilter(start_time=FlowRunFilterStartTime(
            after_=_after(since))))  # fmt: skip
    return [r.id for r in runs]


def _running_tasks(flow_runs: list) -> list[str]:
    from prefect.client.schemas.filters import (
        TaskRunFilter,
        TaskRunFilterFlowRunId,
        TaskRunFilterState,
        TaskRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType

    if not flow_runs:
        return []
    with _client() as client:
        runs = client.read_task_runs(task_run_filter=TaskRunFilter(
            flow_run_id=TaskRunFilterFlowRunId(any_=flow_runs),
            state=TaskRunFilterState(type=TaskRunFilterStateType(any_=[StateType.RUNNING]))))  # fmt: skip
    return sorted(r.name for r in runs)


def _session_commands(session: int) -> list[str]:
    """Command lines of the processes in a session (the attempt's process group and its children)."""
    commands = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            fields = (proc / "stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[3]) == session:
                commands.append((proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"))
        except (OSError, IndexError, ValueError):
            continue  # the process ended while we looked
    return commands


def phase_of(running: list[str], commands: list[str], root: Path) -> str:
    """What a kill interrupted: the running task's phase, refined by the processes and staging folders."""
    # Prefect also lists a task run for each subflow call (the flywheel's rounds): those are not steps
    steps = [name for name in running if name.split("-")[0] in PHASES]
    if not steps:
        return "between tasks"
    phases = sorted({PHASES[name.split("-")[0]] for name in steps})
    phase = " + ".join(phases)
    training = "fine-tuning" in phases or "pretraining" in phases
    if training and any("lerobot-train" in c or "lerobot_train" in c for c in commands):
        phase += " (lerobot-train)"
    if "export" in phases and any((root / "lerobot").glob(".mix-*.staging")):
        phase += " (mixing)"
    return phase


def _relative(value, root: str):
    if isinstance(value, str):
        return value.replace(root, "<root>")
    if isinstance(value, dict):
        return {k: _relative(v, root) for k, v in value.items() if k not in VARYING}
    if isinstance(value, list):
        return [_relative(v, root) for v in value]
    return value


def round_summaries(result: dict) -> list[dict]:
    """The summary.json of each round of a `veritas flywheel --json` result."""
    return [json.loads((Path(r["report"]).parent / "summary.json").read_text()) for r in result["rounds"]]


def comparable(result: dict, root: Path) -> list[dict]:
    """Each round's summary with this root's paths and the by-design differences set aside."""
    summaries = round_summaries(result)
    return [_relative(s, str(root)) for s in summaries]


def _differences(a, b, where: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{where}.{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b, strict=True)) for d in _differences(x, y, f"{where}[{i}]")]
    return [] if a == b else [where or "."]


def episode_accounting(result: dict) -> dict:
    """Against the final summaries: every batch's episodes once, none lost, none under an unnamed batch."""
    summaries = round_summaries(result)
    batches = {b["batch_id"]: b["trials"] for s in summaries for b in [*s["collect"], *s["eval_batches"]]}
    rows = EpisodeStore(summaries[0]["store"]).episodes(frames=False).to_pylist()
    keys = Counter((r["batch_id"], r["label"], r["sample_seed"]) for r in rows)
    per_batch = Counter(batch for batch, _, _ in keys)
    return {"batches": len(batches), "episodes_expected": sum(batches.values()), "episodes_in_store": len(rows),
            "episodes_lost": sum(max(0, n - per_batch.get(b, 0)) for b, n in batches.items()),
            "episodes_duplicated": sum(c - 1 for c in keys.values() if c > 1),
            "episodes_under_unknown_batch": sum(1 for r in rows if r["batch_id"] not in batches)}  # fmt: skip


def _longest_task_seconds(since: float) -> float:
    from prefect.client.schemas.filters import TaskRunFilter, TaskRunFilterStartTime

    with _client() as client:
        runs = client.read_task_runs(task_run_filter=TaskRunFilter(
            start_time=TaskRunFilterStartTime(after_=_after(since))))  # fmt: skip
    return max((r.total_run_time.total_seconds() for r in runs), default=0.0)


def kill_campaign(workdir: Path, *, kills: int = 20, seed: int = 0, config: str = "configs/smoke.yaml",
                  overrides: tuple[str, ...] = (), max_delay: float | None = None,
                  attempt_timeout: float = 900.0, on_event=print) -> dict:  # fmt: skip
    """Run the campaign in `workdir` (two fresh data roots: reference/ and campaign/); its summary."""
    import random

    rng = random.Random(seed)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    with CampaignServer(workdir) as server:
        env = server.env
        reference_root = workdir / "reference"
        since = time.time()
        t0 = time.perf_counter()
        ref = subprocess.run(_command(config, reference_root, overrides), env=env, cwd=ROOT, capture_output=True,
                             timeout=attempt_timeout * 2)  # fmt: skip
        if ref.returncode != 0:
            raise RuntimeError(f"the uninterrupted run failed ({ref.returncode}): {ref.stderr.decode()[-2000:]}")
        reference_seconds = time.perf_counter() - t0
        reference = json.loads(ref.stdout)
        longest = _longest_task_seconds(since)
        delay_cap = max_delay or 2 * reference_seconds / max(kills, 1)
        on_event(f"reference run: {reference_seconds:.0f} s, longest task {longest:.0f} s; kills after U(0, "
                 f"{delay_cap:.0f} s x 2^streak) once the flow has begun")  # fmt: skip

        root = workdir / "campaign"
        log = workdir / "campaign.log"
        attempts: list[dict] = []
        for k in range(kills):
            since = time.time()
            child = _spawn(_command(config, root, overrides), env, workdir / f"attempt-{k}.json", log)
            deadline = time.monotonic() + attempt_timeout
            while child.poll() is None and not _attempt_flow_runs(since) and time.monotonic() < deadline:
                time.sleep(0.2)
            target = TARGETS[k] if k < len(TARGETS) else None
            if target:  # the first attempts wait for one phase each, in pipeline order, and kill inside it
                delay = rng.uniform(0, 0.5)
                watch_from = time.monotonic()
                while child.poll() is None and time.monotonic() < deadline:
                    phase = phase_of(_running_tasks(_attempt_flow_runs(since)), [], root)
                    # a phase shorter than the polling interval can be missed: kill in the first phase after it
                    if any(phase.startswith(p) for p in TARGETS[TARGETS.index(target) :]):
                        break
                    time.sleep(0.1)
                time.sleep(delay)
                delay += time.monotonic() - watch_from
            else:
                streak = 0
                for earlier in reversed(attempts):  # kills in a row in one phase: that step needs longer
                    if not earlier["killed"] or earlier["phase"] != attempts[-1]["phase"]:
                        break
                    streak += 1
                delay = rng.uniform(0, delay_cap * 2 ** max(0, streak - 1))
                end = time.monotonic() + delay
                while child.poll() is None and time.monotonic() < end:
                    time.sleep(0.05)
            if child.poll() is not None:  # finished (or failed) before its kill
                attempts.append({"attempt": k, "delay_s": round(delay, 1), "killed": False,
                                 "exit": child.returncode, "phase": "finished first"})  # fmt: skip
                on_event(f"attempt {k}: exited {child.returncode} before its kill at {delay:.1f} s")
                if child.returncode != 0:
                    raise RuntimeError(f"attempt {k} failed on its own (exit {child.returncode}); see {log}")
                continue
            phase = phase_of(_running_tasks(_attempt_flow_runs(since)), _session_commands(child.pid), root)
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
            attempts.append({"attempt": k, "delay_s": round(delay, 1), "killed": True, "phase": phase,
                             "target": target})  # fmt: skip
            on_event(f"attempt {k}: killed after {delay:.1f} s during {phase}")
        # the final resume, to the end
        final = subprocess.run(_command(config, root, overrides), env=env, cwd=ROOT, capture_output=True,
                               timeout=attempt_timeout * 2)  # fmt: skip
        if final.returncode != 0:
            raise RuntimeError(f"the final resume failed ({final.returncode}): {final.stderr.decode()[-2000:]}")
        result = json.loads(final.stdout)
        accounting = episode_accounting(result)
        root_report, store_report = check_data_root(root)
        differences = _differences(comparable(reference, reference_root), comparable(result, root))
    invalid = [asdict(f) for f in root_report.errors()] + [
        f for f in store_report["findings"] if f["severity"] == "error"
    ]
    killed = [a for a in attempts if a["killed"]]
    return {
        "config": config, "overrides": list(overrides), "seed": seed, "kills_tried": kills,
        "kills_landed": len(killed), "resumed": len(killed), "resumed_to_the_end": True,
        "phases": dict(Counter(a["phase"] for a in killed)), **accounting,
        "outputs_checked": {"datasets": root_report.datasets, "checkpoints": root_report.checkpoints,
                            "parquet_files": root_report.parquet_files, "json_files": root_report.json_files,
                            "store_episodes": store_report["episodes"]},
        "outputs_invalid": len(invalid), "invalid": invalid,
        "leftovers": sum(1 for f in root_report.findings if f.kind == "leftover"),
        "summary_equal": not differences, "summary_differences": differences[:50],
        "reference_seconds": round(reference_seconds, 1), "max_delay_s": round(delay_cap, 1),
        "seconds": round(time.perf_counter() - started, 1), "attempts": attempts,
    }  # fmt: skip


def markdown(summary: dict) -> str:
    """The campaign's counts as the reliability table's rows."""
    phases = ", ".join(f"{p} {n}" for p, n in sorted(summary["phases"].items(), key=lambda x: -x[1]))
    return "\n".join([
        "| kills tried | landed | resumed to the end | episodes lost | duplicated | under a wrong batch | "
        "outputs invalid | summary = uninterrupted run |",
        "|---|---|---|---|---|---|---|---|",
        f"| {summary['kills_tried']} | {summary['kills_landed']} | "
        f"{'yes' if summary['resumed_to_the_end'] else 'no'} | "
        f"{summary['episodes_lost']} of {summary['episodes_expected']} | {summary['episodes_duplicated']} | "
        f"{summary['episodes_under_unknown_batch']} | {summary['outputs_invalid']} | "
        f"{'yes' if summary['summary_equal'] else 'no: ' + ', '.join(summary['summary_differences'][:5])} |",
        "",
        f"Kills landed in: {phases}. Seed {summary['seed']}, `{summary['config']}`; the first "
        f"{min(len(TARGETS), summary['kills_tried'])} kills each waited for one phase in pipeline order, the rest "
        f"came U(0, {summary['max_delay_s']} s) after the flow began (doubling while they repeat a phase); "
        f"checked {summary['outputs_checked']['datasets']} "
        f"LeRobot datasets, {summary['outputs_checked']['checkpoints']} checkpoints, "
        f"{summary['outputs_checked']['parquet_files']} dataset Parquet files, every store version; "
        f"{summary['leftovers']} staging leftovers (harmless). {summary['seconds']:.0f} s in all.",
    ])  # fmt: skip


def server_restart_case(workdir: Path, *, config: str = "configs/smoke.yaml", after_s: float = 30.0,
                        down_s: float = 10.0, timeout: float = 1200.0, on_event=print) -> dict:  # fmt: skip
    """The Prefect server a flywheel reports to stops `after_s` seconds into its flow and comes back on the same
    port (same database) `down_s` later: does the run finish, and is its data whole?"""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    root = workdir / "restart"
    with CampaignServer(workdir) as server:
        since = time.time()
        child = _spawn(_command(config, root, ()), server.env, workdir / "restart.json", workdir / "restart.log")
        deadline = time.monotonic() + timeout
        while child.poll() is None and not _attempt_flow_runs(since) and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(after_s)
        running = _running_tasks(_attempt_flow_runs(since))
        server.stop()
        on_event(f"server stopped during {phase_of(running, [], root)}; back in {down_s:.0f} s")
        time.sleep(down_s)
        server.start()  # the same port and database
        exit_code = child.wait(timeout=timeout)
    outcome = {"exit": exit_code, "finished": exit_code == 0, "after_s": after_s, "down_s": down_s}
    if exit_code == 0:
        result = json.loads((workdir / "restart.json").read_text())
        report, store = check_data_root(root, checkpoints=False)
        outcome |= episode_accounting(result) | {"outputs_invalid": len(report.errors()) + (not store["ok"])}
    else:
        outcome["log_tail"] = (workdir / "restart.log").read_text(errors="replace")[-3000:]
    return outcome
