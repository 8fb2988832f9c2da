"""Outside services failing mid-run, counted for the reliability page: `outage_cases(workdir)` runs flywheels whose
planner is the HTTP VLM client pointed at a local stand-in endpoint (veritas_core/planning/stand_in_endpoint.py)
that dies, or answers HTTP 500 for a minute, mid-collection, and a flywheel whose Prefect server restarts
mid-flow. Does each run finish, with its episodes whole, and are the episodes planned during the outage marked
`plan_error` and counted apart in the round reports?"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from flows.campaigns.damage import without_paths
from flows.campaigns.kills import (
    ROOT,
    CampaignServer,
    _command,
    episode_accounting,
    round_summaries,
    server_restart_case,
)
from veritas_core.data.store import EpisodeStore
from veritas_core.planning.stand_in_endpoint import StandInEndpoint


def _planned_apart(result: dict) -> dict:
    """Episodes without a plan in the store, and as the round reports count them."""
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
    cases = without_paths(cases, {str(workdir): "<work>"})
    whole = [c for c in cases if c["finished"]]
    return {"config": config, "cases_tried": len(cases), "runs_finished": len(whole),
            "episodes_lost": sum(c.get("episodes_lost", 0) for c in whole),
            "episodes_duplicated": sum(c.get("episodes_duplicated", 0) for c in whole),
            "without_plan": sum(c.get("plan_error", 0) for c in whole),
            "without_plan_reported": sum(c.get("plan_errors_reported", 0) for c in whole),
            "seconds": round(time.perf_counter() - started, 1), "cases": cases}  # fmt: skip
