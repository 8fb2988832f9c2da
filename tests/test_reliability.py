"""The kill campaign (flows/campaign.py) and the whole-root check it ends with (veritas_core/data/root_check.py).

The default suite checks the root checker on real outputs and the campaign's pieces; the campaign itself (a
reference run plus 20 killed-and-resumed runs of a two-round flywheel) is the slow test at the end."""

from __future__ import annotations

import json
import shutil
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
    from flows.campaign import _differences, _relative, phase_of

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
    from flows.campaign import kill_campaign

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

    from flows.campaign import _command, episode_accounting, round_summaries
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
    from flows.campaign import server_restart_case

    outcome = server_restart_case(tmp_path, after_s=30.0, down_s=10.0)
    assert outcome["finished"], outcome.get("log_tail")
    assert outcome["episodes_lost"] == outcome["episodes_duplicated"] == outcome["outputs_invalid"] == 0


def test_the_reliability_page_shows_the_committed_campaign_summary():
    """docs/reliability.md's campaign table is markdown(results/reliability/kills.json): no count typed by hand."""
    from flows.campaign import markdown
    from flows.cli.reliability import BEGIN, END

    page = (ROOT / "docs" / "reliability.md").read_text()
    summary = json.loads((ROOT / "results" / "reliability" / "kills.json").read_text())
    assert page.split(BEGIN, 1)[1].split(END, 1)[0] == f"\n{markdown(summary)}\n"
    assert summary["kills_tried"] >= 20 and summary["episodes_lost"] == summary["episodes_duplicated"] == 0
