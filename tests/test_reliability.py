"""The kill campaign (flows/campaign.py) and the whole-root check it ends with (veritas_core/data/root_check.py).

The default suite checks the root checker on real outputs and the campaign's pieces; the campaign itself (a
reference run plus 20 killed-and-resumed runs of a two-round flywheel) is the slow test at the end."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def copied_root(tiny_pretrain, tmp_path):
    """The tiny pretraining's demonstrations and checkpoint, copied: real LeRobot outputs to damage."""
    source = Path(tiny_pretrain[1])
    for folder in ("lerobot", "checkpoints"):
        shutil.copytree(source / folder, tmp_path / folder, ignore=shutil.ignore_patterns(".*"))
    return tmp_path


def test_a_whole_root_check_passes_real_outputs_and_names_each_damaged_file(copied_root):
    from veritas_core.data.root_check import check_data_root

    report, store = check_data_root(copied_root)
    assert report.ok and store["ok"], report.errors()
    assert report.datasets >= 1 and report.checkpoints >= 1 and report.parquet_files >= 2

    dataset = next(p for p in (copied_root / "lerobot").iterdir() if (p / "meta" / "info.json").is_file())
    victim = sorted((dataset / "data").rglob("*.parquet"))[0]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # a dying disk: half a file
    (copied_root / "lerobot" / "auto-half").mkdir()  # a folder under a final name without LeRobot's meta
    (copied_root / "lerobot" / ".auto-next.x1.staging").mkdir()  # a killed build's staging: harmless
    weights = next((copied_root / "checkpoints").glob("*/pretrained_model/model.safetensors"))
    weights.write_bytes(weights.read_bytes()[:100])
    report, _ = check_data_root(copied_root)
    named = {(f.kind, Path(f.where).name) for f in report.errors()}
    assert ("parquet", victim.name) in named and ("incomplete_dataset", "auto-half") in named
    assert any(kind == "checkpoint" for kind, _ in named)
    assert [f.kind for f in report.findings if f.severity == "warning"] == ["leftover"]


def test_check_root_command_exits_non_zero_naming_the_file(copied_root):
    from typer.testing import CliRunner

    import flows.cli as cli

    good = CliRunner().invoke(cli.app, ["reliability", "check-root", "--root", str(copied_root), "--json"])
    assert good.exit_code == 0 and json.loads(good.output)["ok"] is True
    info = next((copied_root / "lerobot").glob("*/meta/info.json"))
    info.write_text("{ not json")
    bad = CliRunner().invoke(cli.app, ["reliability", "check-root", "--root", str(copied_root),
                                       "--skip-checkpoints"])  # fmt: skip
    assert bad.exit_code == 1 and info.parent.parent.name in bad.output and "DAMAGED" in bad.output


def test_a_kill_is_placed_in_its_phase_and_summaries_compare_without_by_design_differences(tmp_path):
    from flows.campaigns.kills import _differences, _relative, phase_of

    assert phase_of([], [], tmp_path) == "between tasks"
    assert phase_of(["collect-steered-stack_cube@pretrain-1", "flywheel-0"], [], tmp_path) == "collection"
    assert phase_of(["round-1"], [], tmp_path) == "between tasks"  # a subflow's task run is not a step
    trainer = ["python -m lerobot.scripts.lerobot_train --policy.type=veritas_flow"]
    assert phase_of(["finetune-abc"], trainer, tmp_path) == "fine-tuning (lerobot-train)"
    (tmp_path / "lerobot" / ".mix-1.a.staging").mkdir(parents=True)
    assert phase_of(["materialise-1"], [], tmp_path) == "export (mixing)"

    one = {"store": "/a/store", "store_version": 7, "eval": {"base": {"rate": 0.5}}, "collect": [{"resumed": 0}]}
    other = {"store": "/b/store", "store_version": 9, "eval": {"base": {"rate": 0.5}}, "collect": [{"resumed": 2}]}
    assert _differences(_relative(one, "/a"), _relative(other, "/b")) == []
    other["eval"]["base"]["rate"] = 0.25
    assert _differences(_relative(one, "/a"), _relative(other, "/b")) == [".eval.base.rate"]


@pytest.mark.slow
def test_twenty_kills_over_a_two_round_flywheel_lose_and_duplicate_nothing(tmp_path):
    from flows.campaigns.kills import kill_campaign

    summary = kill_campaign(tmp_path, kills=20, seed=0)
    assert summary["kills_landed"] >= 15  # the rest finished before their kill: the run was nearly done
    assert summary["episodes_lost"] == summary["episodes_duplicated"] == 0
    assert summary["episodes_under_unknown_batch"] == 0 and summary["outputs_invalid"] == 0
    assert len(summary["phases"]) >= 4  # spread over the run, not all in one step
    assert summary["summary_equal"], summary["summary_differences"]


@pytest.mark.slow
def test_two_flywheels_with_different_configs_share_one_data_root_and_a_killed_one_resumes(tmp_path):
    """Two `veritas flywheel` runs (VERITAS and the heuristic verifier) write one store at once; one is SIGKILLed
    mid-run, the other goes on, and the killed one resumed finishes: its locks died with it."""
    import os
    import signal
    import subprocess
    import time

    from flows.campaigns.kills import _command, episode_accounting, round_summaries
    from veritas_core.data.root_check import check_data_root

    root = tmp_path / "shared"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    configs = {"veritas": (), "heuristic": ("verifier.name=heuristic",)}

    def start(overrides):
        return subprocess.Popen(_command("configs/smoke.yaml", root, overrides), env=env, cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)  # fmt: skip

    runs = {name: start(o) for name, o in configs.items()}
    time.sleep(60)  # both past pretraining's lock (one built it, the other waited and reused it)
    os.killpg(runs["heuristic"].pid, signal.SIGKILL)
    runs["heuristic"].wait()
    results = {"veritas": json.loads(runs["veritas"].communicate(timeout=1200)[0])}
    resumed = start(configs["heuristic"])
    results["heuristic"] = json.loads(resumed.communicate(timeout=1200)[0])
    assert runs["veritas"].returncode == 0 and resumed.returncode == 0
    for result in results.values():
        accounting = episode_accounting(result)
        assert accounting["episodes_lost"] == accounting["episodes_duplicated"] == 0
    summaries = {name: round_summaries(r)[0] for name, r in results.items()}
    from veritas_core.data.store import EpisodeStore

    rows = EpisodeStore(root / "store").episodes(frames=False).to_pylist()
    for name, summary in summaries.items():  # every collection episode sits under its own run's batch
        batches = {b["batch_id"] for b in summary["collect"]}
        assert {r["verifier"] for r in rows if r["batch_id"] in batches} == {name}
    report, store = check_data_root(root)
    assert report.ok and store["ok"], (report.errors(), store["findings"])


@pytest.mark.slow
def test_a_flywheel_outlives_its_prefect_server_restarting(tmp_path):
    from flows.campaigns.kills import server_restart_case

    outcome = server_restart_case(tmp_path, after_s=30.0, down_s=10.0)
    assert outcome["finished"], outcome.get("log_tail")
    assert outcome["episodes_lost"] == outcome["episodes_duplicated"] == outcome["outputs_invalid"] == 0


def test_the_reliability_page_shows_the_committed_campaign_summaries():
    """docs/reliability.md's generated tables are markdown() of results/reliability/*.json: no count typed by
    hand, and the committed campaigns met their targets."""
    from flows.campaigns import kills as campaign
    from flows.campaigns import page as faults_page
    from flows.cli.reliability import BEGIN, END, SUMMARY_BEGIN, SUMMARY_END

    page = (ROOT / "docs" / "reliability.md").read_text()
    found = {name: json.loads((ROOT / "results" / "reliability" / f"{name}.json").read_text())
             for name in ("kills", "damage", "outages", "fuzz")}  # fmt: skip
    assert page.split(BEGIN, 1)[1].split(END, 1)[0] == f"\n{campaign.markdown(found['kills'])}\n"
    assert page.split(SUMMARY_BEGIN, 1)[1].split(SUMMARY_END, 1)[0] == f"\n{faults_page.markdown(**found)}\n"
    kills, damage, outages, fuzz = found.values()
    assert kills["kills_tried"] >= 20 and kills["episodes_lost"] == kills["episodes_duplicated"] == 0
    assert damage["undetected"] == [] and damage["episodes_lost"] == 0
    assert outages["runs_finished"] == outages["cases_tried"] >= 3 and fuzz["crashes"] == 0


@pytest.fixture()
def small_root(tiny_pretrain, tmp_path):
    """A data root of its own to damage: three commits of a store with MCAP logs (a deleted log entry in the
    middle is a gap), and the tiny pretraining's demonstrations and checkpoint."""
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    root = tmp_path / "root"
    source = Path(tiny_pretrain[1])
    for folder in ("lerobot", "checkpoints"):
        shutil.copytree(source / folder, root / folder, ignore=shutil.ignore_patterns(".*"))
    store = EpisodeStore(root / "store")
    settings = SteerSettings(str(tiny_pretrain[2].checkpoint), 2, 4, "first_sample", {}, {"kind": "offline"},
                             mcap_dir=str(root / "mcap"), meta={"round": 0, "split": "train"})  # fmt: skip
    for commit in range(3):
        run_batch(settings, collection_episodes("stack_cube", 1, 600_000 + 10 * commit), store, workers=0)
    return root


def test_every_damage_case_is_detected_naming_the_file_and_no_committed_episode_is_lost(small_root, tmp_path):
    """`veritas reliability damage`'s cases on a small root (lerobot-train on a full disk is the campaign's:
    test_staging injects it here)."""
    from flows.campaigns.damage import DAMAGE_CASES, damage_cases

    cases = [name for name in DAMAGE_CASES if name != "full disk during lerobot-train"]
    summary = damage_cases(small_root, tmp_path / "work", cases=cases, on_event=lambda line: None)
    by_case = {c["case"]: c for c in summary["cases"]}
    assert summary["cases_tried"] == len(cases) and summary["undetected"] == [], summary["cases"]
    assert summary["episodes_lost"] == 0
    # the two truncated store files: restored to the last intact version, the lost commit's episodes named
    for table in ("episodes", "steps"):
        case = by_case[f"truncated {table}-table Parquet file"]
        assert case["repaired"] and case["set_aside_named"] == 1 and case["episodes_after"] == 2, case
        assert case["victim_kept"]  # set aside, never deleted
    assert by_case["full disk during an export"]["repaired"] and by_case["full disk during an export"][
        "earlier_untouched"]  # fmt: skip
    fix = by_case["truncated model.safetensors"]["fix"]
    assert "run the command that built it again" in fix and "PREFECT" not in fix  # an ordinary rerun, no flag
    # the root is left as it was given
    from veritas_core.data.root_check import check_data_root

    report, store = check_data_root(small_root)
    assert report.ok and store["ok"] and store["episodes"] == 3


def test_the_http_planner_through_a_dying_endpoint_marks_plan_errors_and_recovers(tiny_pretrain, tmp_path):
    """The stand-in endpoint answers as the offline planner does; down (connection refused) and then answering
    500s, the batch's episodes in the outage run unsteered with plan_error and every episode commits."""
    from dataclasses import replace

    from test_steering import tiny_settings

    from veritas_core.data.store import EpisodeStore
    from veritas_core.planning.planners import OfflinePlanner, PlanningFrame
    from veritas_core.planning.stand_in_endpoint import StandInEndpoint
    from veritas_core.steering.batch import run_batch
    from veritas_core.steering.specs import collection_episodes

    with StandInEndpoint() as vlm:
        planner = {"kind": "openai", "base_url": vlm.base_url, "model": "offline-stand-in", "max_retries": 0,
                   "cache": False, "timeout_s": 5.0}  # fmt: skip
        settings = replace(tiny_settings(tiny_pretrain, tmp_path), planner=planner)
        store = EpisodeStore(tmp_path / "store")
        run_batch(settings, collection_episodes("carrot_on_plate", 1, 800_000), store, workers=0)
        vlm.die_for(2.0)
        run_batch(settings, collection_episodes("carrot_on_plate", 1, 800_001), store, workers=0)
        time.sleep(2.5)
        vlm.fail_for(60.0, 500, after_calls=2)  # the next episode is planned, then every call fails
        run_batch(settings, collection_episodes("carrot_on_plate", 2, 800_002), store, workers=0)
    rows = sorted(store.episodes(frames=False).to_pylist(), key=lambda r: r["seed"])
    errors = [r["plan_error"] for r in rows]
    assert errors[0] is None and "Connection refused" in errors[1] and errors[2] is None, errors
    assert errors[3].startswith("VLM endpoint failed") and "HTTP 500" in errors[3]
    assert vlm.failed >= 1 and len(vlm.refused_from) == 1
    # what the endpoint drew is what the offline planner draws from the same first frame
    from veritas_core.envs.tabletop.env import TabletopEnv

    env = TabletopEnv("carrot_on_plate", image_size=settings.image_size)
    obs = env.reset(seed=rows[0]["seed"])
    offline = OfflinePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos))
    env.close()
    served = json.loads(rows[0]["plan_json"])
    assert served["planner"] == "openai" and not served["stand_in"]  # to the client it is an endpoint like any
    assert [w["uv"] for w in served["trace"]["waypoints"]] == [list(w.uv) for w in offline.trace.waypoints]
