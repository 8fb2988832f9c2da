"""The registered analyses (veritas_core/analysis/registry.py): one record each, one CLI command each built from
it, inputs validated with the field named, and a new analysis runnable with no CLI code."""

import copy
import json
import re
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from flows.cli import app
from veritas_core.analysis import registry
from veritas_core.analysis.registry import (
    AnalysisError,
    AnalysisInputError,
    AnalysisInputs,
    SummaryTable,
    analyses,
    register_analysis,
    run_analysis,
    validate_inputs,
)
from veritas_core.config import load_config

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
SIX = {"replay-selection", "input-ceiling", "label-scaling", "reach-check", "compare-checkpoints", "grounding-check"}


def _experiment_commands() -> dict:
    root = typer.main.get_command(app)
    return root.commands["experiment"].commands


def test_every_analysis_is_registered_and_is_one_command_with_its_inputs_as_options():
    registered = analyses()
    assert set(registered) >= SIX
    commands = _experiment_commands()
    for name, analysis in registered.items():
        command = commands[name]
        options = {p.name for p in command.params} - {"config", "set_", "out", "json_out"}
        assert options == set(analysis.inputs.fields()), name
        assert command.help.split()[:4] == analysis.description.split()[:4]
        assert analysis.tables and callable(analysis.run)
    # the CLI holds no analysis's body: every command of the six is the one generated from its record
    source = (ROOT / "flows" / "cli" / "experiment.py").read_text()
    assert not [n for n in SIX if re.search(rf'@experiment_app\.command\("{n}"\)', source)]


def test_inputs_are_validated_with_the_field_named():
    with pytest.raises(AnalysisInputError, match=r"label-scaling: train: '200': expected NAME=ROUND:VERIFIER"):
        validate_inputs("label-scaling", {"checkpoint": "pretrain-a", "train": ["200"]})
    with pytest.raises(AnalysisInputError, match=r"grounding-check: decisions: 0 is fewer than one decision"):
        validate_inputs("grounding-check", {"summary": "x.json", "decisions": 0})
    with pytest.raises(AnalysisInputError, match=r"compare-checkpoints: c: Unexpected keyword argument"):
        validate_inputs("compare-checkpoints", {"a": "pretrain-a", "b": "pretrain-b", "c": "pretrain-c"})
    with pytest.raises(AnalysisInputError, match=r"no analysis named 'reach'; registered: .*reach-check"):
        validate_inputs("reach", {})
    inputs = validate_inputs("replay-selection", {"model": "learned/m.pt"})
    assert inputs.n == [2, 4, 8] and inputs.batch == [] and inputs.trace is False


def test_the_cli_says_which_input_is_wrong_and_exits_2(tmp_path):
    root = f"runtime.data_root={tmp_path}"
    bad = runner.invoke(app, ["experiment", "label-scaling", "-c", "configs/smoke.yaml", "--checkpoint", "p",
                              "--train", "200", "--set", root])  # fmt: skip
    assert bad.exit_code == 2 and "train: '200'" in bad.stderr and "NAME=ROUND:VERIFIER" in bad.stderr
    zero = runner.invoke(app, ["experiment", "grounding-check", "-c", "configs/smoke.yaml", "--summary", "s.json",
                               "--decisions", "0", "--set", root])  # fmt: skip
    assert zero.exit_code == 2 and "decisions" in zero.stderr
    listing = runner.invoke(app, ["experiment", "analyses", "--json"])
    assert listing.exit_code == 0 and set(json.loads(listing.stdout)) >= SIX


def _tiny_store(tmp_path, checkpoints=("pretrain-a",), outcomes=(True, False, True)):
    from decoys import ExpertAmongDecoys

    from veritas_core.data.store import EpisodeStore
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
    from veritas_core.verifiers import make_verifier

    env = TabletopEnv("stack_cube", image_size=32)
    record = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("first_sample"), None,
                                 EpisodeSpec("stack_cube", 0, None, sample_seed=0), n=2, exec_horizon=8)  # fmt: skip
    env.close()
    store = EpisodeStore(tmp_path / "store")
    for k, checkpoint in enumerate(checkpoints):
        clones = []
        for layout, success in enumerate(outcomes[k] if isinstance(outcomes[0], tuple) else outcomes):
            clone = copy.deepcopy(record)
            kind = "fixed" if layout < 2 else "random"  # labels as the suite writes them
            clone.episode |= {"episode_id": f"{checkpoint}-e{layout}", "label": f"stack_cube/{kind}/{layout}",
                              "success": success, "n": 1}  # fmt: skip
            for row in clone.steps:
                row["episode_id"] = clone.episode["episode_id"]
            clones.append(clone)
        store.append(clones, batch_id=f"b{k}", round=0, split="eval", checkpoint_id=checkpoint)
    return store


def test_a_new_analysis_is_one_registered_function_and_runs_on_a_real_store(tmp_path, monkeypatch):
    store = _tiny_store(tmp_path)
    monkeypatch.setattr(registry, "ANALYSES", dict(analyses()))  # the registration below stays in this test

    @dataclass(frozen=True)
    class SuccessesInputs(AnalysisInputs):
        checkpoint: str

    def tables(summary: dict) -> list[SummaryTable]:
        return [SummaryTable("successes", ("checkpoint", "successes"), [(summary["inputs"]["checkpoint"],
                                                                        str(summary["successes"]))])]  # fmt: skip

    @register_analysis("successes", SuccessesInputs, tables)
    def successes(context, inputs):
        """Successes of one checkpoint's episodes."""
        rows = context.store.episodes(context.version, frames=False).to_pylist()
        mine = [r for r in rows if r["checkpoint_id"] == inputs.checkpoint]
        if not mine:
            raise AnalysisError(f"no episodes of {inputs.checkpoint}")
        return {"successes": sum(bool(r["success"]) for r in mine), "episodes": len(mine)}

    experiment = load_config("configs/smoke.yaml", [f"runtime.data_root={tmp_path}"])
    summary = run_analysis("successes", experiment, {"checkpoint": "pretrain-a"})
    assert summary["successes"] == 2 and summary["episodes"] == 3
    assert summary["store_version"] == store.version() and summary["inputs"] == {"checkpoint": "pretrain-a"}
    assert summary["experiment"] == "successes" and summary["config"] == experiment.name
    assert registry.ANALYSES["successes"].tables(summary)[0].rows == [("pretrain-a", "2")]
    with pytest.raises(AnalysisError, match="no episodes of pretrain-z"):
        run_analysis("successes", experiment, {"checkpoint": "pretrain-z"})
    with pytest.raises(ValueError, match="registered twice"):
        register_analysis("successes", SuccessesInputs, tables)(successes)


def test_grounding_check_names_a_file_that_is_not_a_round_summary(tmp_path):
    _tiny_store(tmp_path)
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"eval_batches": [{"batch_id": "b0", "label": "base"}],
                                   "checkpoint_in": "a", "checkpoint_out": "b"}))  # fmt: skip
    root = f"runtime.data_root={tmp_path}"
    wrong_label = runner.invoke(app, ["experiment", "grounding-check", "-c", "configs/smoke.yaml", "--summary",
                                      str(summary), "--set", root])  # fmt: skip
    assert wrong_label.exit_code == 1 and "no evaluation batches labelled 'fine-tuned'" in wrong_label.stderr
    assert "labels: base" in wrong_label.stderr
    (tmp_path / "other.json").write_text("[]")
    not_a_summary = runner.invoke(app, ["experiment", "grounding-check", "-c", "configs/smoke.yaml", "--summary",
                                        str(tmp_path / "other.json"), "--set", root])  # fmt: skip
    assert not_a_summary.exit_code == 1 and "is not a flywheel round's summary.json" in not_a_summary.stderr


def test_compare_checkpoints_pairs_on_the_fixed_or_the_random_layouts_alone(tmp_path):
    _tiny_store(tmp_path, ("pretrain-a", "ft-b"), ((False, False, True, True), (True, True, False, False)))
    experiment = load_config("configs/smoke.yaml", [f"runtime.data_root={tmp_path}"])
    values = {"a": "pretrain-a", "b": "ft-b"}
    every = run_analysis("compare-checkpoints", experiment, values)
    fixed = run_analysis("compare-checkpoints", experiment, values | {"layouts": "fixed"})
    random = run_analysis("compare-checkpoints", experiment, values | {"layouts": "random"})
    assert every["difference"]["overall"]["mean"] == 0 and every["difference"]["overall"]["pairs"] == 4
    assert fixed["difference"]["overall"]["mean"] == 1 and fixed["difference"]["overall"]["pairs"] == 2
    assert random["difference"]["overall"]["mean"] == -1 and random["layouts"] == "random"
    with pytest.raises(AnalysisInputError, match="layouts: Input should be 'all', 'fixed' or 'random'"):
        validate_inputs("compare-checkpoints", values | {"layouts": "odd"})
