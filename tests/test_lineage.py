"""A flywheel lineage continues across runs: the library's record and lock (fast, with two real processes), its
report, and the served deployment adding one round a run (the real flow on a tiny config)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import TINY

ROOT = Path(__file__).resolve().parents[1]


def tiny(data_root: Path, **flywheel) -> dict:
    from veritas_core.config import ExperimentConfig

    config = {**TINY, "sim": {"tasks": ["stack_cube"]}, "steer": {"n": 2, "exec_horizon": 4},
              "rollout": {"episodes_per_task": 2, "episodes_per_job": 2, "workers": 1},
              "evaluate": {"episodes_per_task": 1},
              "finetune": {"steps": 2, "batch_size": 4, "lr": 1e-3, "mix_pretrain_fraction": 0.0},
              "flywheel": {"rounds": 1, "selection_rule": "all", "report_overlays": 0, "evaluate_steered": False,
                           **flywheel},
              "runtime": {"task_runner": "thread", "data_root": str(data_root)}}  # fmt: skip
    return ExperimentConfig.model_validate(config).model_dump(mode="json")


def test_a_config_change_is_refused_naming_the_fields_unless_allowed(tmp_path):
    from veritas_core.config import ExperimentConfig
    from veritas_core.pipeline.lineage import Lineage, LineageConflict, lineage_config, lineage_name

    experiment = ExperimentConfig.model_validate(tiny(tmp_path))
    line = Lineage(tmp_path, lineage_name(experiment))
    assert line.name == "tiny" and line.load() is None and line.finished() == 0
    line.start(experiment, "/somewhere/pretrain-0123456789abcdef/pretrained_model")
    # where and how it runs, and how far: the same lineage
    moved = ExperimentConfig.model_validate(tiny(tmp_path / "elsewhere", rounds=5) | {"runtime": {"torch_threads": 2}})
    assert lineage_config(moved) == lineage_config(experiment) and line.check_config(moved, False) == []
    other = ExperimentConfig.model_validate(tiny(tmp_path, selection_rule="sim_success"))
    with pytest.raises(LineageConflict, match=r'flywheel.selection_rule: "all" -> "sim_success"'):
        line.check_config(other, allow_change=False)
    assert line.check_config(other, allow_change=True) == ['flywheel.selection_rule: "all" -> "sim_success"']
    # a lineage recorded before a setting existed: its default is no change, another value is one
    manifest = json.loads(line.manifest_path.read_text())
    del manifest["config"]["finetune"]["device"]
    line.manifest_path.write_text(json.dumps(manifest))
    assert line.check_config(experiment, allow_change=False) == []
    on_gpu = ExperimentConfig.model_validate(tiny(tmp_path) | {"finetune": {**tiny(tmp_path)["finetune"],
                                                                            "device": "cuda"}})  # fmt: skip
    assert line.check_config(on_gpu, allow_change=True) == ['finetune.device: null -> "cuda"']
    with pytest.raises(RuntimeError, match="round 2 recorded after 0"):
        line.record({"round": 2})
    with pytest.raises(ValueError, match=r"flywheel\.lineage"):
        lineage_name(experiment, "../escape")
    # paths inside the data root are stored relative to it: a moved data root keeps its lineage
    line.record({"round": 1, "checkpoint_in": str(tmp_path / "checkpoints/pretrain-0123456789abcdef/pretrained_model"),
                 "summary": str(tmp_path / "reports/r1/summary.json")})  # fmt: skip
    stored = json.loads(line.manifest_path.read_text())["rounds"][0]
    assert stored["checkpoint_in"] == "checkpoints/pretrain-0123456789abcdef/pretrained_model"
    assert stored["summary"] == "reports/r1/summary.json"
    moved_root = tmp_path.parent / (tmp_path.name + "-moved")
    moved_root.mkdir()
    (tmp_path / "lineages").rename(moved_root / "lineages")
    assert Lineage(moved_root, "tiny").rounds()[0]["summary"] == str(moved_root / "reports/r1/summary.json")
    assert Lineage(moved_root, "tiny").load()["base_checkpoint"].startswith("/somewhere/")  # outside: as given
    line = Lineage(moved_root, "tiny")
    line.manifest_path.write_text("{ half a file")
    with pytest.raises(ValueError, match="damaged"):
        line.load()


CONTEND = """
import json, sys, time
from pathlib import Path
from veritas_core.pipeline.lineage import Lineage
line = Lineage(Path(sys.argv[1]), "contended")
target = line.target(None, 1, 1)  # a schedule's run: one round more than the lineage has now
Path(sys.argv[2]).touch()  # started
with line.hold(target):
    made = []
    for k in range(line.finished() + 1, target + 1):
        time.sleep(1.5)  # a round's work
        line.record({"round": k, "by": sys.argv[2]})
        made.append(k)
print(json.dumps(made))
"""


def test_two_runs_of_one_lineage_started_at_once_make_one_round(tmp_path):
    from veritas_core.config import ExperimentConfig
    from veritas_core.pipeline.lineage import Lineage

    line = Lineage(tmp_path, "contended")
    line.start(ExperimentConfig.model_validate(tiny(tmp_path)), "base")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    starts = [tmp_path / "a.started", tmp_path / "b.started"]
    runs = [subprocess.Popen([sys.executable, "-c", CONTEND, str(tmp_path), str(s)], env=env, cwd=ROOT,
                             stdout=subprocess.PIPE, text=True) for s in starts]  # fmt: skip
    made = [json.loads(r.communicate(timeout=120)[0]) for r in runs]
    assert sorted(made, key=len) == [[], [1]]  # one made round 1; the other waited and found it made
    assert [r["round"] for r in line.rounds()] == [1]
    # the next run adds the next round
    again = subprocess.run([sys.executable, "-c", CONTEND, str(tmp_path), str(tmp_path / "c.started")], env=env,
                           cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)  # fmt: skip
    assert json.loads(again.stdout) == [2] and line.finished() == 2


def test_the_lineage_report_plots_success_per_round(tmp_path):
    from veritas_core.analysis.lineage_report import write_lineage_report
    from veritas_core.pipeline.lineage import lineage_rows

    def rate(r):
        return {"rate": r, "ci95_low": max(r - 0.1, 0), "ci95_high": min(r + 0.1, 1), "trials": 20}

    manifest = {"rounds": []}
    rates = [(0.2, 0.4, 0.35, 0.5), (0.35, 0.5, 0.45, 0.6)]
    for k, (base, steered, tuned, tuned_steered) in enumerate(rates, start=1):
        parent, child = (
            f"/d/checkpoints/ft-{k - 1:016x}/pretrained_model",
            f"/d/checkpoints/ft-{k:016x}/pretrained_model",
        )
        summary = {"eval": {"base": {"overall": rate(base)}, "steered": {"overall": rate(steered)},
                            "fine-tuned": {"overall": rate(tuned)},
                            "fine-tuned + steered": {"overall": rate(tuned_steered)}},
                   "checkpoint_in": parent, "checkpoint_out": child, "verifier": "veritas",
                   "differences": {"fine-tuned - base": {"overall": {"mean": tuned - base, "ci95_low": 0.01,
                                                                     "ci95_high": 0.2, "pairs": 20}}},
                   "selection": {"episodes": 7}, "dataset": {"episodes": 7},
                   "collect": [{"trials": 10, "successes": 7}], "collection_audit": {"kendall_tau": 0.4}}  # fmt: skip
        path = tmp_path / f"summary-{k}.json"
        path.write_text(json.dumps(summary))
        manifest["rounds"].append({"round": k, "checkpoint_in": parent, "checkpoint_out": child,
                                   "summary": str(path), "report": "r.md",
                                   "phase_seconds": {"collection": 3.0, "finetune": 4.0}})  # fmt: skip
    rows = lineage_rows(manifest)
    assert [r["round"] for r in rows] == [0, 1, 2]
    assert rows[0]["unsteered"]["rate"] == 0.2 and rows[0]["steered"]["rate"] == 0.4
    assert rows[1]["unsteered"]["rate"] == 0.35 and rows[1]["distillation_efficiency"] == pytest.approx(0.75)
    assert rows[2]["distillation_efficiency"] == pytest.approx(2 / 3) and rows[2]["verifier_tau"] == 0.4
    # a collection audited by replay when the next round started: its tau is in that round's summary, and the
    # last round's stays blank until a round after it runs
    for k, fields in (
        (1, {"collection_audit": None}),
        (2, {"collection_audit": None, "earlier_collection_audit": {"round": 1, "kendall_tau": 0.3}}),
    ):
        path = Path(manifest["rounds"][k - 1]["summary"])
        path.write_text(json.dumps(json.loads(path.read_text()) | fields))
    replayed = lineage_rows(manifest)
    assert replayed[1]["verifier_tau"] == 0.3 and replayed[2]["verifier_tau"] is None
    for k in (1, 2):
        path = Path(manifest["rounds"][k - 1]["summary"])
        path.write_text(json.dumps(json.loads(path.read_text()) | {"collection_audit": {"kendall_tau": 0.4}}))
    written = write_lineage_report("demo", rows, tmp_path / "lineage", per_task=5)
    text = Path(written["report"]).read_text()
    assert "![success per round](lineage.png)" in text and "| 1 | `ft-0000000000000001` | 35.0 [25, 45]" in text
    assert "0.75" in text and "+15.0 [+1.0, +20.0]" in text and Path(written["plot"]).stat().st_size > 1000

    # a round whose fine-tune lost to its parent on the validation layouts keeps the parent: the lineage shows the
    # parent's success for it, no gain, and says why
    summary = json.loads(Path(manifest["rounds"][1]["summary"]).read_text())
    parent = summary["checkpoint_in"]
    summary |= {"checkpoint_out": parent, "fine_tuned": "/d/checkpoints/ft-00000000000000ff/pretrained_model",
                "validation": {"parent": 9, "fine_tuned": 6, "trials": 20, "keep": False}}  # fmt: skip
    Path(manifest["rounds"][1]["summary"]).write_text(json.dumps(summary))
    manifest["rounds"][1]["checkpoint_out"] = parent
    rows = lineage_rows(manifest)
    assert rows[2]["checkpoint"] == "ft-0000000000000001" and rows[2]["unsteered"]["rate"] == 0.35
    assert rows[2]["gain"] is None and rows[2]["distillation_efficiency"] == pytest.approx(0.0)
    text = write_lineage_report("demo", rows, tmp_path / "lineage", per_task=5)["markdown"]
    assert (
        "Round 2: the fine-tune succeeded 6 times on 20 fresh collection layouts against its parent's 9, "
        "unsteered; not kept: the parent carries on."
    ) in text


def test_a_fine_tune_is_kept_unless_it_lost_to_its_parent_on_fresh_collection_layouts():
    """finetune.validation_episodes_per_task: the round's own collection seed range, past its collection, the same
    layouts and sampling seeds for parent and fine-tune; ties keep the fine-tune."""
    from veritas_core.config import ExperimentConfig
    from veritas_core.pipeline.flywheel import validation_verdict
    from veritas_core.steering.conditions import batch_specs

    def batches(*successes):
        return [{"batch_id": f"b{i}", "successes": s, "trials": 5} for i, s in enumerate(successes)]

    assert validation_verdict(batches(2, 3), batches(3, 2))["keep"]  # a tie keeps the new data
    lost = validation_verdict(batches(2, 3), batches(1, 3))
    assert not lost["keep"] and (lost["parent"], lost["fine_tuned"], lost["trials"]) == (5, 4, 10)
    config = ExperimentConfig.model_validate({"name": "x", "rollout": {"episodes_per_task": 999},
                                              "finetune": {"validation_episodes_per_task": 5}})  # fmt: skip
    for k in (1, 2):
        val = batch_specs(config, "stack_cube", "validate", k)
        collect = {s.seed for r in (1, 2, 3) for s in batch_specs(config, "stack_cube", "collect", r)}
        evaluation = {s.seed for s in batch_specs(config, "stack_cube", "eval", k)}
        assert len(val) == 5 and all(s.layout is None for s in val)  # random layouts, as collection draws them
        assert not {s.seed for s in val} & (collect | evaluation)


def test_a_served_schedule_adds_a_round_a_run_and_keeps_what_it_made(harness, tiny_pretrain, tmp_path):
    """`veritas schedule` serves the continuing form: two triggered runs make rounds 1 and 2, round 2 fine-tuning
    round 1's checkpoint on other collection layouts. A config change is refused; a finished round whose keys
    changed (here: its recorded key, as an edit to code it ran would) is kept as recorded, never recomputed."""
    from prefect.deployments import run_deployment
    from prefect.settings import PREFECT_API_URL

    from flows.flywheel import flywheel
    from veritas_core.data.store import EpisodeStore
    from veritas_core.pipeline.lineage import Lineage, LineageConflict

    config = tiny(tmp_path) | {"generator": {"kind": "lerobot", "checkpoint": str(tiny_pretrain[2].checkpoint)}}
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(config))
    env = {**os.environ, "PREFECT_API_URL": PREFECT_API_URL.value(), "PYTHONPATH": str(ROOT)}
    served = subprocess.Popen([sys.executable, "-m", "flows.cli", "schedule", "-c", str(path), "--cron", "0 2 * * *"],
                              env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              start_new_session=True)  # fmt: skip
    try:
        states = []
        for _ in range(2):
            deadline = time.monotonic() + 60
            while True:  # until the served deployment is registered
                try:
                    run = run_deployment("flywheel/tiny-flywheel", timeout=400)
                    break
                except Exception:
                    if time.monotonic() > deadline or served.poll() is not None:
                        raise
                    time.sleep(1)
            states.append(run.state.name)
    finally:
        os.killpg(served.pid, 15)
        out = served.communicate(timeout=30)[0]
    assert states == ["Completed", "Completed"], out[-3000:]
    line = Lineage(tmp_path, "tiny")
    rounds = line.rounds()
    assert [r["round"] for r in rounds] == [1, 2]
    assert rounds[1]["checkpoint_in"] == rounds[0]["checkpoint_out"] != rounds[0]["checkpoint_in"]
    store = EpisodeStore(tmp_path / "store")
    layouts = {k: {e["label"] for e in store.episodes().to_pylist() if e["batch_id"] in set(rounds[k]["collected"])}
               for k in (0, 1)}  # fmt: skip
    assert layouts[0] and layouts[1] and not layouts[0] & layouts[1]  # no two rounds collect on one layout
    report = (line.folder / "report.md").read_text()
    assert "| 2 | `ft-" in report and (line.folder / "lineage.png").is_file()
    from typer.testing import CliRunner

    from flows.cli import app

    shown = CliRunner().invoke(app, ["rounds", "-c", str(path), "--json"])
    assert shown.exit_code == 0, shown.output
    rows = json.loads(shown.stdout)["rounds"]
    assert [r["round"] for r in rows] == [0, 1, 2] and rows[2]["collected"] == 2 and rows[1]["seconds"]["finetune"] > 0
    # the lineage's summary, where `veritas experiment results` finds it: every round against the base, paired on
    # the same evaluation episodes (one here), into results/ and its headline without a machine path
    from veritas_core.analysis.results import collect, headline, render_section

    summary = json.loads((line.folder / "summary.json").read_text())
    assert [r["round"] for r in summary["rounds"]] == [0, 1, 2] and summary["split"] == "dev"
    assert set(summary["vs_base"]) == {"1", "2"} and summary["vs_base"]["2"]["pairs"] == 1
    assert summary["steered_vs_round1"] == {"2": None}  # evaluate_steered is off here
    written = collect(tmp_path / "experiments", tmp_path / "results")
    assert [p.name for p in written if p.name.startswith("lineage-")] == ["lineage-tiny.json"]
    assert str(tmp_path) not in (tmp_path / "results" / "lineage-tiny.json").read_text()
    section = render_section(tmp_path / "results")
    assert "### lineage tiny" in section and "| 2 | `" + rows[2]["checkpoint"] + "`" in section
    figures = {f["figure"]: f for f in headline(tmp_path / "results", {}, {}, {}, {"tiny": ("lineage-tiny",)})}
    assert figures["base_success.tiny.round2"]["value"] == rows[2]["unsteered"]["rate"]
    missing = CliRunner().invoke(app, ["rounds", "-c", str(path), "--lineage", "nobody"])
    assert missing.exit_code == 1 and "no lineage 'nobody'" in missing.output
    unaudited = CliRunner().invoke(app, ["rounds", "-c", str(path), "--audit"])  # VERITAS collected: no labels
    assert unaudited.exit_code == 1 and "learns no simulator labels" in unaudited.output

    with pytest.raises(LineageConflict, match=r"finetune\.steps"):
        flywheel(config | {"finetune": {**config["finetune"], "steps": 3}})
    manifest = line.load()
    manifest["rounds"][0]["round_key"] = "from-other-code"
    line.manifest_path.write_text(json.dumps(manifest))
    count = len(store.episodes())
    result = flywheel(config, until=2)
    assert result["kept"] == [1] and result["added"] == [] and len(store.episodes()) == count
    assert result["checkpoint"] == rounds[1]["checkpoint_out"]


def test_two_data_roots_built_by_one_command_hold_the_same_episodes_and_verifier(tiny_pretrain, tmp_path):
    """Same commit, same command, same data: an audited batch run into two data roots gives the same episode ids
    and outcomes, and the counterfactual student trained on each is the same model, byte for byte. The second
    root's config differs in a fine-tuning setting only (another config hash, the same batch): a data root whose
    collection was cached under an earlier config holds the ids a fresh one makes."""
    import hashlib

    from veritas_core.config import ExperimentConfig
    from veritas_core.data.store import EpisodeStore
    from veritas_core.pipeline import flywheel

    checkpoint = str(tiny_pretrain[2].checkpoint)
    settings = {"generator": {"kind": "lerobot", "checkpoint": checkpoint}, "experiments": {"foresight_steps": 20}}
    experiment = ExperimentConfig.model_validate(tiny(tmp_path) | settings)
    built = []
    retuned = experiment.model_copy(update={"finetune": experiment.finetune.model_copy(update={"lr": 3e-4})})
    for name, run_config in (("one", experiment), ("two", retuned)):
        root = tmp_path / name
        batch = flywheel.rollouts(run_config, checkpoint, "stack_cube", purpose="collect",
                                  condition="first_sample:n=2,audit=true", round_k=1, root=root, workers=0)  # fmt: skip
        rows = EpisodeStore(root / "store").episodes(frames=False).to_pylist()
        model = flywheel.train_learned_verifier(run_config, "counterfactual", str(root / "store"),
                                                batch["store_version"], [batch["batch_id"]], root)  # fmt: skip
        digest = hashlib.sha256((root / model["model"]).read_bytes()).hexdigest()
        built.append(({(r["episode_id"], r["success"], r["length"]) for r in rows}, model["model"], digest))
    assert built[0] == built[1] and len(built[0][0]) == 2


def test_commands_that_steer_find_the_learned_verifier_a_lineage_trained_or_say_how_to_make_one(tmp_path):
    """`veritas eval` with a learned verifier and no model: the newest model a lineage steered that checkpoint
    with, or an exit before any episode that names the command making one."""
    from typer.testing import CliRunner

    from flows.cli import app
    from veritas_core.pipeline.lineage import Lineage, latest_learned_model

    base = "checkpoints/pretrain-0123456789abcdef/pretrained_model"
    tuned = "checkpoints/ft-fedcba9876543210/pretrained_model"
    line = Lineage(tmp_path, "learned")
    from veritas_core.config import ExperimentConfig

    line.start(ExperimentConfig.model_validate(tiny(tmp_path)), str(tmp_path / base))
    for k, (model, finished) in enumerate([("learned/counterfactual-aaaa.pt", "2026-12-20T10:00:00Z")], start=1):
        summary = tmp_path / f"reports/r{k}/summary.json"
        summary.parent.mkdir(parents=True)
        summary.write_text(json.dumps({"verifier": "counterfactual", "learned_verifier": {"model": model}}))
        line.record({"round": k, "checkpoint_in": str(tmp_path / base), "checkpoint_out": str(tmp_path / tuned),
                     "summary": str(summary), "finished": finished})  # fmt: skip
    for checkpoint in (base, tuned):  # collected with the base; the fine-tuned one was evaluated with it steered
        found = latest_learned_model(tmp_path, "counterfactual", tmp_path / checkpoint)
        assert found["model"] == "learned/counterfactual-aaaa.pt" and found["round"] == 1
    assert latest_learned_model(tmp_path, "foresight", tmp_path / base) is None
    assert latest_learned_model(tmp_path, "counterfactual", tmp_path / "checkpoints/pretrain-ffff/x") is None

    config = tmp_path / "learned.yaml"
    config.write_text(json.dumps({**tiny(tmp_path / "empty"), "verifier": {"name": "counterfactual"}}))
    result = CliRunner().invoke(app, ["eval", "-c", str(config), "--checkpoint", str(tmp_path / base)])
    assert result.exit_code == 1 and "veritas flywheel -c CONFIG --until 1" in result.output
    assert not (tmp_path / "empty" / "store").exists()  # before any episode


def test_a_command_that_steers_trains_the_learned_verifier_on_the_labels_the_store_holds(tiny_pretrain, tmp_path):
    """No lineage steered the checkpoint with a model, but the store holds its audited collection episodes: the
    command trains the counterfactual student on them (the same model when asked again) instead of refusing."""
    from flows.cli.rollouts import _with_learned_model
    from veritas_core.config import ExperimentConfig
    from veritas_core.pipeline import flywheel
    from veritas_core.steering.condition import Condition

    checkpoint = str(tiny_pretrain[2].checkpoint)
    settings = {"generator": {"kind": "lerobot", "checkpoint": checkpoint}, "experiments": {"foresight_steps": 20},
                "verifier": {"name": "counterfactual"}}  # fmt: skip
    experiment = ExperimentConfig.model_validate(tiny(tmp_path) | settings)
    flywheel.rollouts(experiment, checkpoint, "stack_cube", purpose="collect", condition="first_sample:n=2,audit=true",
                      round_k=1, root=tmp_path, workers=0)  # fmt: skip
    condition = Condition.parse(_with_learned_model(experiment, Path(checkpoint)))
    model = condition.verifier_params["model"]
    assert condition.name == "steered" and model.startswith("learned/counterfactual-") and (tmp_path / model).is_file()
    assert Condition.parse(_with_learned_model(experiment, Path(checkpoint))) == condition  # reused, not retrained
    plain = ExperimentConfig.model_validate(tiny(tmp_path / "plain") | settings)  # unaudited episodes only
    flywheel.rollouts(plain, checkpoint, "stack_cube", purpose="collect", condition="base", round_k=1,
                      root=tmp_path / "plain", workers=0)  # fmt: skip
    assert flywheel.learned_from_store(plain, checkpoint, tmp_path / "plain") is None  # no simulator labels there


def test_a_lineage_summary_names_the_command_that_builds_it_to_its_last_round():
    """The recorded `veritas flywheel` command with --until K (a config's flywheel.rounds need not be K); an
    experiment's own command is left as it ran."""
    from veritas_core.analysis.lineage_report import rebuild_command

    flywheel_round = {"round": 3, "command": "veritas flywheel -c configs/quickstart.yaml --set seed=1"}
    assert rebuild_command(flywheel_round) == "veritas flywheel -c configs/quickstart.yaml --set seed=1 --until 3"
    experiment = {"round": 2, "command": "veritas experiment run rounds -c configs/generalist.yaml"}
    assert rebuild_command(experiment) == experiment["command"]
    assert rebuild_command({}) == "veritas flywheel"
    # the command a round records names a lineage given by --lineage (the demo's among them), or its rebuild
    # would build the config's default lineage instead
    from pathlib import Path

    from flows.cli.runs import flywheel_command

    recorded = flywheel_command(Path("configs/quickstart.yaml"), ["seed=1"], "quickstart-demo-5caff4fd")
    assert recorded == "veritas flywheel -c configs/quickstart.yaml --set seed=1 --lineage quickstart-demo-5caff4fd"
    assert flywheel_command(Path("c.yaml"), None, None) == "veritas flywheel -c c.yaml"


def test_a_round_of_a_lineage_named_apart_keeps_its_results_apart_from_the_configs():
    """`veritas experiment results` writes results/flywheel-<name>.json from the newest round under <name>: a
    lineage a person named gets its own name there, the config's own lineage and the tool's (the demo's, an
    experiment's rounds) the config's, as their results always were."""
    from veritas_core.config import ExperimentConfig
    from veritas_core.pipeline.lineage import lineage_named_by_config, results_name

    experiment = ExperimentConfig.model_validate({"name": "generalist-student"})
    assert results_name(experiment, "generalist-student") == "generalist-student"
    assert results_name(experiment, "generalist-lineage-test") == "generalist-lineage-test"
    for purpose in ("demo", "rounds"):
        assert results_name(experiment, lineage_named_by_config(experiment, purpose)) == "generalist-student"
    with pytest.raises(ValueError, match="no lineage purpose 'nightly'"):
        lineage_named_by_config(experiment, "nightly")
