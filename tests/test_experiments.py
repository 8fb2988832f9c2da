"""The paper's experiments at the smoke profile (configs/smoke.yaml): every one runs end to end as a flow, writes
its report, tables and plots, and the README's results section is regenerated from their outputs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke(tiny_pretrain):
    from veritas_core.config import load_config

    config = load_config(ROOT / "configs" / "smoke.yaml", [f"runtime.data_root={tiny_pretrain[1]}"])
    return config.model_dump(mode="json")


def test_smoke_profile_pretrains_the_same_tiny_base_as_the_tests(smoke, tiny_pretrain):
    from veritas_core.config import ExperimentConfig
    from veritas_core.generators.pretrain import pretrain

    assert pretrain(ExperimentConfig.model_validate(smoke), workers=0).checkpoint == tiny_pretrain[2].checkpoint


def test_verifier_comparison_reports_success_differences_and_calibration(harness, smoke):
    from flows.experiments import verifier_comparison

    result = verifier_comparison(smoke, command="veritas experiment run verifiers -c configs/smoke.yaml")
    table = result["table"]
    steered = ["veritas", "veritas:preset=informative", "vlm_constraints", "heuristic", "random", "oracle_lookahead",
               "foresight", "counterfactual", "counterfactual (argmax)", "vgps", "robomonkey"]  # fmt: skip
    assert list(table) == ["base", *steered]
    assert all(table[c][t]["trials"] == 2 for c in table for t in ("stack_cube", "carrot_on_plate"))
    results = json.loads(Path(result["results"]).read_text())
    assert set(results["differences"]) == {f"{c} - base" for c in list(table)[1:]}
    assert set(results["calibration"]) == set(steered)
    # every steered condition was audited against the privileged lookahead, and set against its gain
    assert set(results["audit"]) == set(steered) - {"counterfactual (argmax)"}  # a second rule is not audited
    ablations = results["ablations"]
    assert ablations["decisions_of"] == "counterfactual" and set(ablations["inputs"]) == {
        "counterfactual inputs=full", "counterfactual inputs=foresight", "counterfactual inputs=no_shape",
        "counterfactual inputs=no_jaws", "foresight"}  # fmt: skip
    assert len({a["decisions"] for a in ablations["inputs"].values()}) == 1  # every one on the same decisions
    assert all(a["overall"]["decisions"] > 0 for a in results["audit"].values())
    assert set(results["efficiency"]) == set(steered) - {"oracle_lookahead"}
    foresight = next(b for b in results["batches"] if b["label"] == "foresight")
    assert foresight["verifier"] == "foresight"
    assert str(smoke["runtime"]["data_root"]) not in results["description"]  # models named relative to the root
    student = next(b for b in results["batches"] if b["label"] == "counterfactual")
    assert student["verifier"] == "counterfactual" and student["sim_labels"] and not student["privileged"]
    vgps = next(b for b in results["batches"] if b["label"] == "vgps")
    assert vgps["verifier"] == "vgps"
    metas = [json.loads(p.read_text()) for p in (Path(smoke["runtime"]["data_root"]) / "learned").glob("vgps-*.json")]
    assert any(m["episodes"] == 2 * 2 and m["iql"]["steps"] == 100 for m in metas)  # trained on collection episodes
    assert all(c["episodes"] == 4 for c in results["calibration"].values())
    assert all(c["matched"]["decisions"] >= 1 for c in results["calibration"].values())
    assert Path(result["reliability"]).stat().st_size > 1000 and Path(result["plot"]).stat().st_size > 1000
    report = Path(result["report"]).read_text()
    assert "## Calibration" in report and "Audit against the privileged lookahead" in report
    assert set(results["failures"]) == {"base", *steered}
    assert all(sum(f["overall"].values()) == 4 for f in results["failures"].values())  # 2 tasks x 2 episodes


def test_length_matched_calibration_sees_no_signal_in_scores_that_ignore_the_chunks():
    from veritas_core.analysis.comparison import calibration

    # A verifier whose per-decision scores repeat the same draws in every episode (chance, ignoring what it scores):
    # successes end after 6 decisions, failures run 15. The all-decision mean differs by length alone.
    draws = [0.9, 0.95, 0.8, 0.99, 0.85, 0.97, 0.2, 0.3, 0.1, 0.25, 0.15, 0.3, 0.2, 0.1, 0.3]
    rows = [{"episode_id": f"e{i}", "success": i % 2 == 0} for i in range(40)]
    scores = {r["episode_id"]: draws[: 6 if r["success"] else 15] for r in rows}
    result = calibration(rows, scores, bins=4)
    assert result["auroc"]["auroc"] == 1.0  # all decisions: perfectly "predictive", by length
    assert result["matched"]["decisions"] == 6 and result["matched"]["auroc"]["auroc"] == 0.5
    assert sum(b["episodes"] for b in result["bins"]) == 40


def test_a_paired_interval_does_not_depend_on_the_order_the_store_returns_episodes():
    import random

    from veritas_core.analysis.comparison import differences_of_rows

    rng = random.Random(3)
    a = [{"task": t, "label": f"{t}/random/{i}", "sample_seed": 0, "success": rng.random() < 0.3}
         for t in ("spoon", "carrot") for i in range(40)]  # fmt: skip
    b = [{**r, "success": rng.random() < 0.5} for r in a]
    b.append({"task": "spoon", "label": "spoon/random/99", "sample_seed": 0, "success": True})  # unpaired: ignored
    first = differences_of_rows(a, b)
    shuffled_a, shuffled_b = a[::-1], b[:]
    rng.shuffle(shuffled_b)
    assert differences_of_rows(shuffled_a, shuffled_b) == first
    assert first["overall"]["pairs"] == 80 and first["spoon"]["pairs"] == 40
    wins = sum(r["success"] for r in b[:80]) - sum(r["success"] for r in a)
    assert first["overall"]["mean"] == pytest.approx(wins / 80)


def test_n_and_horizon_sweeps_run_as_conditions(harness, smoke):
    from flows.experiments import horizon_sweep, n_sweep
    from veritas_core.data.store import EpisodeStore

    n = n_sweep(smoke)
    assert list(n["table"]) == ["base", "steered:n=2", "steered:n=4"]
    h = horizon_sweep(smoke)
    assert list(h["table"]) == ["base", "base:h=2", "steered:h=2", "steered:h=4"]  # each horizon's plain control
    differences = json.loads(Path(h["results"]).read_text())["differences"]
    assert {"steered:h=2 - base:h=2", "steered:h=4 - base", "base:h=2 - base"} <= set(differences)
    rows = EpisodeStore(Path(smoke["runtime"]["data_root"]) / "store").episodes().to_pylist()
    assert {r["n"] for r in rows if r["split"] == "eval"} >= {1, 2, 4}
    assert {r["exec_horizon"] for r in rows if r["split"] == "eval"} >= {2, 4}


# The two experiments below are slow (make test-slow): each chains collection, export, lerobot-train and
# evaluation, which the flywheel tests (tests/test_flows.py) run by default; what is theirs alone is a few lines
# of labelling and subsets, and together they cost three minutes of a ten-minute suite.
@pytest.mark.slow
def test_rounds_experiment_and_the_generated_results_section(harness, smoke, tmp_path):
    from flows.experiments import rounds_experiment
    from veritas_core.analysis.report import RESULTS_BEGIN, RESULTS_END, replace_results_section
    from veritas_core.analysis.results import collect, render_section

    # One round: the experiment's own plumbing (labels, distillation pair, results); chaining rounds is the
    # two-round flywheel test's (test_flows.py), and a second round here doubled this test's time.
    result = rounds_experiment({**smoke, "flywheel": {**smoke["flywheel"], "rounds": 1}})
    labels = list(result["table"])
    assert labels == ["round 1: base", "round 1: steered", "round 1: fine-tuned", "round 1: fine-tuned + steered"]
    assert "round 1: fine-tuned - round 1: steered" in json.loads(Path(result["results"]).read_text())["differences"]
    root = Path(smoke["runtime"]["data_root"])
    results = tmp_path / "results"
    written = collect(root / "experiments", results, "smoke")
    assert {p.name for p in written} >= {"flywheel-smoke.json", "rounds-smoke.json"}
    for path in written:  # small and portable: no absolute path of this machine in a committed summary
        assert str(root) not in path.read_text() and path.stat().st_size < 200_000
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{RESULTS_BEGIN}\nold\n{RESULTS_END}\n\nafter\n")
    section = render_section(results)  # from results/ alone
    replace_results_section(readme, section)
    text = readme.read_text()
    assert "old" not in text and text.endswith("after\n")
    for heading in ("### flywheel round 1 (smoke)", "### rounds (smoke)"):  # this test's own experiments
        assert heading in text
    assert re.search(r"\d\.\d\d \[\d\.\d\d, \d\.\d\d\] \(\d+/\d+\)", section)  # every rate with its interval
    bare = tmp_path / "bare.md"
    bare.write_text("no markers here")
    with pytest.raises(ValueError, match="no results markers"):
        replace_results_section(bare, section)


def test_finetune_recipes_tune_round_one_collection_each_paired_with_base_and_steered(harness, smoke):
    """Each named recipe fine-tunes round 1's own collection (the rounds experiment's lineage, so nothing is
    collected again) and is evaluated unsteered on round 1's evaluation episodes, paired with base and steered."""
    from flows.experiments import finetune_recipes

    config = {**smoke, "flywheel": {**smoke["flywheel"], "rounds": 1, "selection_rule": "sim_success"},
              "experiments": {**smoke["experiments"], "finetune_recipes": ["config", "all-choices"]}}  # fmt: skip
    result = finetune_recipes(config)
    results = json.loads(Path(result["results"]).read_text())
    recipes = results["recipes"]
    # a 4-step policy succeeds at nothing: the config's rule keeps nothing to tune on, all-choices keeps every episode
    assert recipes["config"]["kept"] == 0 and "checkpoint" not in recipes["config"]
    assert recipes["all-choices"]["selection_rule"] == "all" and recipes["all-choices"]["kept"] == 2 * 2
    assert list(result["table"]) == ["base", "steered", "recipe all-choices"]
    assert "recipe all-choices - steered" in results["differences"]
    assert "| all-choices | the config's, on every collected episode" in result["markdown"]


def test_a_bad_condition_is_refused_before_anything_runs(smoke):
    from veritas_core.config import ExperimentConfig
    from veritas_core.steering.conditions import steer_settings

    config = ExperimentConfig.model_validate(smoke)
    with pytest.raises(ValueError, match="unknown verifier 'veritass'"):
        steer_settings(config, "ckpt", "veritass:n=4", None, {})
    with pytest.raises(ValueError, match=r"h must be in 1\.\.8"):
        steer_settings(config, "ckpt", "steered:h=9", None, {})
    settings = steer_settings(config, "ckpt", "veritas:n=16,depth_aware=true", None, {})
    assert settings.n == 16 and settings.verifier_params["depth_aware"] is True and "alpha" in settings.verifier_params
    with pytest.raises(ValueError, match="the plain policy takes only h=H"):
        steer_settings(config, "ckpt", "base:n=4", None, {})
    plain = steer_settings(config, "ckpt", "base:h=8", None, {})
    assert (plain.n, plain.exec_horizon, plain.verifier) == (1, 8, "first_sample")


@pytest.mark.slow  # see test_rounds_experiment_and_the_generated_results_section
def test_data_scaling_fine_tunes_on_auto_and_expert_data_of_equal_size(harness, smoke):
    from flows.experiments import data_scaling
    from veritas_core.training.finetune import lineage_chain

    # One K keeps this test to two lerobot-train runs (each ~20 s of imports alone); the loop over K is the same code.
    result = data_scaling({**smoke, "experiments": {**smoke["experiments"], "data_sizes": [2]}})
    labels = list(result["table"])
    assert labels == ["base", "auto K=2", "expert K=2"]
    results = json.loads(Path(result["results"]).read_text())
    tuned = {b["label"]: b["checkpoint"] for b in results["batches"]}
    assert len(set(tuned.values())) == 3  # base plus two distinct fine-tunes
    expert_dataset = lineage_chain(Path(tuned["expert K=2"]))[0]["dataset"]
    assert Path(expert_dataset).name.startswith("expert-")  # smoke mixes nothing in: the expert data itself


def test_two_names_for_the_same_steering_run_its_episodes_once(harness, smoke):
    from prefect import flow

    from flows.experiments import evaluate_conditions
    from veritas_core.data.store import EpisodeStore

    @flow
    def both(config: dict) -> list[dict]:
        return evaluate_conditions(config, config["generator"]["checkpoint"], ["steered", "veritas"])

    config = {**smoke, "generator": {**smoke["generator"], "kind": "lerobot"}}
    from veritas_core.config import ExperimentConfig
    from veritas_core.generators.pretrain import pretrain

    config["generator"]["checkpoint"] = str(pretrain(ExperimentConfig.model_validate(smoke), workers=0).checkpoint)
    batches = both(config)
    by_label = {}
    for b in batches:
        by_label.setdefault(b["label"], set()).add(b["batch_id"])
    assert by_label["steered"] == by_label["veritas"]  # the same settings are the same batch
    rows = EpisodeStore(Path(smoke["runtime"]["data_root"]) / "store").episodes().to_pylist()
    keys = [(r["batch_id"], r["label"], r["sample_seed"]) for r in rows if r["batch_id"] in by_label["steered"]]
    assert len(keys) == len(set(keys)) == 2 * 2  # 2 tasks x 2 layouts, once


def test_the_headline_figures_come_from_the_n8_verifier_comparison(tmp_path):
    from veritas_core.analysis.results import best_verifier, headline, render_section

    def rate(k, n):
        return {"successes": k, "trials": n, "rate": k / n, "ci95_low": 0.0, "ci95_high": 1.0}

    def diff(mean):
        return {"overall": {"mean": mean, "ci95_low": mean - 0.05, "ci95_high": mean + 0.05, "pairs": 200}}

    summary = {
        "experiment": "verifiers", "config": "paper-n8", "config_hash": "h", "code_version": "c",
        "command": "veritas experiment run verifiers -c configs/paper.yaml --set steer.n=8", "description": "d",
        "checkpoint": "pretrain-x", "planner": "offline (VLM stand-in)", "episodes_per_task": 50, "eval_seed": 1,
        "sampling_seed": 0, "conditions": ["base", "veritas", "foresight", "oracle_lookahead"],
        "condition_settings": {}, "privileged": ["oracle_lookahead"],
        "table": {c: {"overall": rate(k, 200)} for c, k in (("base", 90), ("veritas", 92), ("foresight", 110),
                                                            ("oracle_lookahead", 130))},
        "differences": {"veritas - base": diff(0.01), "foresight - base": diff(0.10),
                        "oracle_lookahead - base": diff(0.20)},
        "calibration": {"foresight": {"matched": {"decisions": 5, "auroc": {"auroc": 0.7, "ci95_low": 0.6,
                                                                            "ci95_high": 0.8, "episodes": 200}},
                                      "all_decisions": None, "episodes": 200}},
        "audit": {"foresight": {"overall": {"kendall_tau": 0.35, "kendall_tau_ci95": [0.3, 0.4], "decisions": 4000,
                                            "argmax_agreement": 0.6, "argmax_agreement_random": 0.4,
                                            "stage_pick_rate": 0.6, "stage_pick_rate_random": 0.5,
                                            "stage_deciding_decisions": 300, "tied_decisions": 0.1,
                                            "trace_complete_among_failures": None}}},
        "efficiency": {"foresight": {"overall": {"efficiency": 0.5, "ci95_low": 0.3, "ci95_high": 0.7,
                                                 "triples": 200}}},
    }  # fmt: skip
    (tmp_path / "verifiers-paper-n8.json").write_text(json.dumps(summary))
    assert best_verifier(summary) == "foresight"  # never the privileged oracle
    figures = {f["figure"]: f for f in headline(tmp_path)}
    assert figures["base_success"]["value"] == 0.45 and figures["steering_gain.veritas.n8"]["value"] == 0.01
    assert figures["steering_gain.best.n8"]["verifier"] == "foresight"
    assert figures["steering_gain.oracle_lookahead.n8"]["value"] == 0.2
    assert figures["efficiency.best.n8"]["value"] == 0.5 and figures["kendall_tau.best.n8"]["value"] == 0.35
    assert figures["auroc.best.n8"]["value"] == 0.7
    assert all(set(f) >= {"figure", "value", "ci_low", "ci_high", "episodes", "command"} for f in figures.values())
    (tmp_path / "verifiers-paper-n5.json").write_text(json.dumps(summary))  # the paper's N = 5: its own figures
    names = [f["figure"] for f in headline(tmp_path)]
    assert names.count("base_success") == 1 and {"steering_gain.best.n5", "efficiency.best.n5"} <= set(names)
    # the specialist profile is the paper's N = 8 comparison (no taxonomy in it here: no wrong-object share)
    assert {"base_success.specialist", "steering_gain.veritas.n8.specialist"} <= set(names)
    assert "wrong_object_share.specialist" not in names
    specialist = summary | {"table": {"base": {"overall": {"rate": 0.6, "ci95_low": 0.5, "ci95_high": 0.7,
                                                           "trials": 200}}}}  # fmt: skip
    (tmp_path / "verifiers-specialist.json").write_text(json.dumps(specialist))  # its own run comes first
    figures = {f["figure"]: f for f in headline(tmp_path)}
    assert figures["base_success.specialist"]["value"] == 0.6 and figures["base_success"]["value"] == 0.45
    (tmp_path / "verifiers-specialist.json").unlink()
    generalist = summary | {"failures": {"base": {"overall": {"success": 90, "wrong_object": 22, "not_placed": 88}}}}
    (tmp_path / "verifiers-generalist.json").write_text(json.dumps(generalist))  # a base-policy profile
    profile = {f["figure"]: f for f in headline(tmp_path) if f["figure"].endswith(".generalist")}
    assert profile["base_success.generalist"]["value"] == 0.45
    assert profile["wrong_object_share.generalist"]["value"] == 0.2 and profile["steering_gain.veritas.n8.generalist"]
    assert "steering_gain.best.n8.generalist" not in profile  # the test split's comparison says that
    one_task = summary | {"table": {c: {"eggplant_in_basket": rate(9, 50), "overall": rate(9, 50)}
                                    for c in summary["conditions"]}}  # fmt: skip
    (tmp_path / "verifiers-diffusion.json").write_text(json.dumps(one_task))
    diffusion = {f["figure"]: f for f in headline(tmp_path) if f["figure"].endswith(".diffusion")}
    assert diffusion["base_success.diffusion"]["value"] == 0.18
    assert diffusion["base_success.diffusion"]["tasks"] == ["eggplant_in_basket"]  # the figure names what it covers
    best = diffusion["steering_gain.best.n8.diffusion"]
    assert best["verifier"] == "foresight" and best["value"] == 0.10  # never the privileged oracle
    labels = ["round 1: base", "round 1: steered", "round 1: fine-tuned", "round 3: fine-tuned"]
    rounds = summary | {"experiment": "rounds", "config": "generalist", "privileged": [], "conditions": labels,
                        "differences": {"round 1: fine-tuned - round 1: base": diff(0.08),
                                        "round 3: fine-tuned - round 1: base": diff(0.12),
                                        "round 3: fine-tuned - round 1: steered": diff(-0.02)}}  # fmt: skip
    (tmp_path / "rounds-generalist.json").write_text(json.dumps(rounds))
    profile = {f["figure"]: f["value"] for f in headline(tmp_path) if f["figure"].endswith(".generalist")}
    assert profile["finetune_gain.round1.generalist"] == 0.08 and profile["finetune_gain.round3.generalist"] == 0.12
    assert profile["distillation_gap.generalist"] == -0.02
    (tmp_path / "rounds-generalist.json").unlink()
    one_round = rounds | {"conditions": labels[:3],
                          "differences": {"round 1: fine-tuned - round 1: base": diff(0.08),
                                          "round 1: fine-tuned - round 1: steered": diff(0)}}  # fmt: skip
    (tmp_path / "rounds-specialist.json").write_text(json.dumps(one_round))  # one round: no distillation gap
    names = [f["figure"] for f in headline(tmp_path) if f["figure"].endswith(".specialist")]
    assert names.count("finetune_gain.round1.specialist") == 1 and "distillation_gap.specialist" not in names
    (tmp_path / "rounds-specialist.json").unlink()
    section = render_section(tmp_path)
    assert "oracle_lookahead (privileged)" in section and "| foresight | 0.35 |" in section

    # the final comparison on the test split takes the plain names; the development figures move to NAME.dev
    test = summary | {"split": "test", "config": "specialist-test",
                      "conditions": ["base", "foresight", "counterfactual", "oracle_lookahead"],
                      "sim_labels": ["counterfactual"], "table": {**summary["table"], "counterfactual": {
                          "overall": rate(126, 200)}},
                      "differences": {"foresight - base": diff(0.10), "counterfactual - base": diff(0.18),
                                      "oracle_lookahead - base": diff(0.30)}}  # fmt: skip
    (tmp_path / "verifiers-specialist-test.json").write_text(json.dumps(test))
    sweep = summary | {
        "experiment": "n-sweep", "split": "test", "conditions": ["base", "steered:n=16", "steered:n=32"],
        "condition_settings": {"steered:n=16": {"n": 16, "verifier": "counterfactual"},
                               "steered:n=32": {"n": 32, "verifier": "counterfactual"}},
        "differences": {"steered:n=16 - base": diff(0.17), "steered:n=32 - base": diff(0.16)},
        "table": {"base": {"overall": rate(90, 200)}, "steered:n=16": {"overall": rate(124, 200)},
                  "steered:n=32": {"overall": rate(122, 200)}}, "audit": {}, "efficiency": {}, "calibration": {},
    }  # fmt: skip
    (tmp_path / "n-sweep-specialist-test.json").write_text(json.dumps(sweep))
    figures = {f["figure"]: f for f in headline(tmp_path)}
    assert figures["steering_gain.best.n8"]["split"] == "test" and figures["steering_gain.best.n8"]["value"] == 0.18
    assert figures["steering_gain.best.n8"]["verifier"] == "counterfactual"
    dev = figures["steering_gain.best.n8.dev"]
    assert dev["split"] == "dev" and dev["value"] == 0.1 and dev["verifier"] == "foresight"
    assert figures["steering_gain.student.n8"]["value"] == 0.18
    assert figures["steering_gain.foresight.n8"]["value"] == 0.1
    assert figures["steering_gain.best.n16"]["value"] == 0.17 and figures["steering_gain.best.n32"]["value"] == 0.16
    assert all(f["split"] in ("dev", "test") for f in figures.values())
    assert "counterfactual (sim labels)" in render_section(tmp_path)


def test_every_episode_ends_in_exactly_one_kind():
    from veritas_core.analysis.taxonomy import KINDS, failure_kind, taxonomy

    base = {"task": "t", "success": False, "failure_reason": None, "first_success_step": None,
            "moved_wrong_obj": False, "grasped": True}  # fmt: skip
    cases = {
        "success": {"success": True, "first_success_step": 10},
        "physics": {"failure_reason": "physics unstable: speeds 12 m/s"},
        "object_lost": {"failure_reason": "carrot left the table"},
        "success_lost": {"first_success_step": 30},
        "wrong_object": {"moved_wrong_obj": True},
        "missed_grasp": {"grasped": False},
        "timeout": {"held_at_end": True, "final_target_distance_m": 0.02},
        "misplaced": {"held_at_end": False, "final_target_distance_m": 0.07},
        "dropped": {"held_at_end": False, "final_target_distance_m": 0.25},
        "not_placed": {},  # a row from before the store recorded how a grasped source ended
    }
    rows = [base | change for change in cases.values()]
    assert [failure_kind(r) for r in rows] == list(cases)
    counts = taxonomy(rows)
    assert counts["overall"] == dict.fromkeys(KINDS, 1) and counts["t"] == counts["overall"]


def test_the_published_results_page_is_what_results_renders():
    """docs/results.md's generated section is render_section(results/) exactly: no figure typed by hand, none
    stale, and no machine path."""
    from veritas_core.analysis.report import RESULTS_BEGIN, RESULTS_END
    from veritas_core.analysis.results import render_section

    root = Path(__file__).resolve().parents[1]
    page = (root / "docs" / "results.md").read_text()
    published = page.split(RESULTS_BEGIN, 1)[1].split(RESULTS_END, 1)[0]
    assert published == "\n" + render_section(root / "results")
    assert "/work/" not in page and "/home/" not in page and "/tmp/" not in page


def test_a_shoved_target_counts_as_wrong_object_and_the_camera_tells_it_from_a_distractor():
    """SimplerEnv's moved_wrong_obj (the taxonomy's `wrong_object`) counts the target among the other objects; the
    grounding check's camera reading (first against final frame) says which one moved: here the basket, then a
    distractor, each shoved 6 cm by hand with the eggplant untouched."""
    import mujoco

    from veritas_core.analysis.grounding_check import moved_check
    from veritas_core.analysis.taxonomy import failure_kind
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.images import encode_png

    class OneEpisodeStore:
        def __init__(self, first):
            self.first = first

        def steps(self, ids, columns):
            import pyarrow as pa

            return pa.Table.from_pylist([{"episode_id": i, "frame_png": self.first} for i in ids])

    rows = []
    for shoved in ("basket", "plate"):
        env = TabletopEnv("eggplant_in_basket", render=True)
        observation = env.reset(layout=3)
        first = encode_png(env.render())
        d, m = env.data, env.model
        adr = m.jnt_qposadr[m.joint(f"{shoved}_free").id]
        d.qpos[adr : adr + 2] += [0.0, 0.06]
        d.qvel[:] = 0
        mujoco.mj_forward(m, d)
        info = env.success.update(observation)
        assert info["moved_wrong_obj"] is True and info["moved_correct_obj"] is False
        row = {"episode_id": shoved, "task": "eggplant_in_basket", "success": False, "moved_wrong_obj": True,
               "grasped": False, "final_frame_png": encode_png(env.render())}  # fmt: skip
        assert failure_kind(row) == "wrong_object"
        rows.append((row, first))
    target = moved_check(OneEpisodeStore(rows[0][1]), [rows[0][0]])
    distractor = moved_check(OneEpisodeStore(rows[1][1]), [rows[1][0]])
    assert target["wrong_object_moved_most"] == {"target": 1, "distractor": 0, "unseen": 0}
    assert target["moved_a_distractor"] == 0
    assert distractor["wrong_object_moved_most"] == {"target": 0, "distractor": 1, "unseen": 0}
    assert distractor["moved_a_distractor"] == 1


def test_the_chosen_recipe_reported_on_the_test_split_becomes_headline_figures(tmp_path):
    """finetune_gain.round1.P.test and distillation_efficiency.round1.P from the committed test-split summary;
    the efficiency is null, with the reason, where steering found nothing above the base."""
    import shutil

    from veritas_core.analysis.results import TEST_RECIPES, headline

    repo = Path(__file__).resolve().parents[1]
    for name in TEST_RECIPES.values():
        shutil.copy(repo / "results" / f"{name}.json", tmp_path)
    figures = {f["figure"]: f for f in headline(tmp_path)}
    committed = json.loads((repo / "results" / "finetune-recipes-quickstart-test.json").read_text())
    gain = figures["finetune_gain.round1.specialist.test"]
    assert (
        gain["split"] == "test" and gain["value"] == committed["differences"]["recipe config - base"]["overall"]["mean"]
    )
    efficiency = figures["distillation_efficiency.round1.specialist"]
    steered = committed["differences"]["steered - base"]["overall"]["mean"]
    if steered <= 0:
        assert efficiency["value"] is None and "nothing above the base" in efficiency["undefined_because"]
    else:
        assert efficiency["value"] == pytest.approx(gain["value"] / steered, abs=0.01)


def test_a_learned_verifier_lineage_gives_its_round_1_and_3_efficiency_as_headline_figures(tmp_path):
    """efficiency.learned.roundK from the collecting verifier's audit of round K's collection, with its tau and
    the layouts it was measured on; rounds without an audit (a verifier that reads no labels) give none."""
    from veritas_core.analysis.results import LEARNED_LINEAGES, headline

    rows = [{"round": 0, "verifier_efficiency": None}]
    rows += [{"round": k, "verifier": "counterfactual", "verifier_efficiency": e, "verifier_tau": t, "collected": 40}
             for k, e, t in ((1, 0.31, 0.30), (2, None, None), (3, 0.42, 0.36))]  # fmt: skip
    summary = {"experiment": "lineage", "config": "quickstart", "split": "dev", "command": "veritas flywheel",
               "rounds": rows, "vs_base": {}, "steered_vs_round1": {}}  # fmt: skip
    (tmp_path / f"{LEARNED_LINEAGES[0]}.json").write_text(json.dumps(summary))
    figures = {f["figure"]: f for f in headline(tmp_path, {}, {}, {}, {})}
    assert set(figures) == {"efficiency.learned.round1", "efficiency.learned.round3"}
    third = figures["efficiency.learned.round3"]
    assert third["value"] == 0.42 and third["kendall_tau"] == 0.36 and third["split"] == "dev"
    assert third["verifier"] == "counterfactual" and third["measured_on"] == "round 3's collection layouts"


def test_a_test_split_lineage_gives_round_3s_fine_tune_gain_and_a_dev_one_does_not(tmp_path):
    """finetune_gain.round3.P.test: round 3's policy unsteered against the base, paired, from a lineage evaluated
    on the test split; a development lineage's round 3 is not a test figure. Round 1's distillation efficiency,
    which the chosen recipe's test run also gives, is in the headline once: the recipe run's."""
    from veritas_core.analysis.results import TEST_RECIPES, headline

    unsteered = {"successes": 40, "trials": 200, "rate": 0.2, "ci95_low": 0.15, "ci95_high": 0.26}
    rows = [{"round": k, "checkpoint": f"ft-{k}", "unsteered": unsteered} for k in range(4)]
    rows[1] |= {"distillation_efficiency": 0.9, "gain": {"mean": 0.1, "pairs": 200}}
    gain = {"mean": 0.09, "ci95_low": 0.02, "ci95_high": 0.16, "pairs": 200}
    recipe = {
        "split": "test",
        "command": "veritas experiment run finetune-recipes",
        "recipes": {"config": {"checkpoint": "ft-1", "distillation_efficiency": 1.04}},
        "differences": {"recipe config - base": {"overall": gain}, "steered - base": {"overall": gain}},
    }
    (tmp_path / f"{TEST_RECIPES['generalist']}.json").write_text(json.dumps(recipe))
    for split in ("test", "dev"):
        summary = {"experiment": "lineage", "config": "generalist", "split": split, "command": "veritas flywheel",
                   "rounds": rows, "vs_base": {"3": gain}, "steered_vs_round1": {"3": gain}}  # fmt: skip
        (tmp_path / "lineage-g.json").write_text(json.dumps(summary))
        listed = headline(tmp_path, {}, {}, {}, {"generalist": ("lineage-g",)})
        figures = {f["figure"]: f for f in listed}
        assert len(figures) == len(listed)  # one figure a name
        assert figures["steering_gain.round3_vs_round1.steered.generalist"]["split"] == split
        assert figures["distillation_efficiency.round1.generalist"]["value"] == 1.04  # the recipe run's
        if split == "test":
            third = figures["finetune_gain.round3.generalist.test"]
            assert (third["value"], third["ci_low"], third["episodes"], third["split"]) == (0.09, 0.02, 200, "test")
        else:
            assert not any(f.startswith("finetune_gain.round3") for f in figures)
            assert figures["distillation_efficiency.round1.generalist.dev"]["value"] == 0.9


def test_a_round_measured_against_the_base_on_the_test_split_gives_its_fine_tune_gain(tmp_path):
    """finetune_gain.round3.pixels.test from a compare-checkpoints summary of the round's policy against the base on
    the test split; the same comparison on the development layouts is no test figure."""
    from veritas_core.analysis.results import TEST_CHECKPOINT_GAINS, headline

    name = TEST_CHECKPOINT_GAINS["round3.pixels"]
    (tmp_path / name).parent.mkdir(parents=True)
    gain = {"mean": 0.12, "ci95_low": 0.06, "ci95_high": 0.18, "pairs": 200}
    for split in ("test", "eval"):
        summary = {"experiment": "compare-checkpoints", "a": "pretrain-b", "b": "ft-3", "split": split,
                   "difference": {"overall": gain}, "command": "veritas experiment compare-checkpoints"}  # fmt: skip
        (tmp_path / f"{name}.json").write_text(json.dumps(summary))
        figures = {f["figure"]: f for f in headline(tmp_path, {}, {}, {}, {})}
        if split == "test":
            third = figures["finetune_gain.round3.pixels.test"]
            assert (third["value"], third["ci_low"], third["episodes"], third["split"]) == (0.12, 0.06, 200, "test")
            assert (third["checkpoint"], third["base"]) == ("ft-3", "pretrain-b")
        else:
            assert "finetune_gain.round3.pixels.test" not in figures
