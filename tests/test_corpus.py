"""The Bridge-like pretraining corpus: every pair is solvable and grounded, and the evaluation tasks are untouched."""

import numpy as np
import pytest

from veritas_core.config import ConfigError, load_config
from veritas_core.envs.expert_episodes import run_expert_episode
from veritas_core.envs.tabletop.corpus import CORPUS, phrasings, task_index
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.expert import ExpertStyle, ScriptedExpert
from veritas_core.envs.tabletop.tasks import TASKS, fixed_layout, random_layout
from veritas_core.perception.grounding import ground_instruction

NEW_PAIRS = [name for name in CORPUS if name not in TASKS]


def test_the_corpus_holds_the_four_evaluation_tasks_unchanged_and_thirteen_new_pairs():
    assert len(CORPUS) == 17 and len(NEW_PAIRS) == 13
    assert all(CORPUS[name] is spec for name, spec in TASKS.items())
    assert [task_index(name) for name in TASKS] == [0, 1, 2, 3]  # so their layouts are the historical ones
    assert len({task_index(name) for name in CORPUS}) == 17
    basket = [s for s in CORPUS.values() if s.target == "basket"]
    assert all(s.max_steps == 120 and s.z_tolerance == 0.06 for s in basket)


@pytest.mark.parametrize("name", list(CORPUS))
def test_every_phrasing_grounds_to_the_pairs_source_and_target(name):
    spec = CORPUS[name]
    options = phrasings(name)
    assert options[0] == spec.instruction and len(options) >= 3
    for instruction in options:
        grounded = ground_instruction(instruction)
        assert (grounded.source, grounded.target) == (spec.source, spec.target), instruction


def test_layouts_of_a_new_pair_keep_its_source_and_target_apart_and_are_seeded():
    first, again = random_layout("carrot_on_towel", 5), random_layout("carrot_on_towel", 5)
    assert first == again and first.poses != random_layout("carrot_on_towel", 6).poses
    (sx, sy, _), (tx, ty, _) = first.poses["carrot"], first.poses["towel"]
    assert np.hypot(sx - tx, sy - ty) > 0.05
    assert fixed_layout("eggplant_on_plate", 0).label == "eggplant_on_plate/fixed/0"


def test_an_unstyled_expert_is_the_original_single_strategy():
    env = TabletopEnv("stack_cube", render=False)
    runs = []
    for style in (None, ExpertStyle()):
        obs = env.reset(seed=3)
        expert = ScriptedExpert(env.task, noise=0.5, seed=3, style=style)
        actions = []
        for _ in range(20):
            action = expert.act(obs)
            actions.append(action)
            obs = env.step(action).observation
        runs.append(np.stack(actions))
    env.close()
    np.testing.assert_array_equal(runs[0], runs[1])


def test_styles_differ_between_operators():
    rng = np.random.default_rng(0)
    styles = [ExpertStyle.draw(rng, "green_cube", "basket") for _ in range(50)]
    assert len({round(s.carry_z, 4) for s in styles}) > 40 and all(0.14 <= s.carry_z <= 0.17 for s in styles)
    assert {s.yaw_turn for s in styles} == {-1, 0, 1} and any(s.regrasp for s in styles)
    assert all(ExpertStyle.draw(rng, "spoon", "towel").grasp_along <= 0.012 for _ in range(20))  # on the handle


def test_the_styled_noisy_expert_solves_the_new_pairs():
    # Operator variability fails now and then (the demos keep only successes; 165/170 in a 10-seed check), so
    # one episode per pair may fail, not more.
    failed = {}
    for name in NEW_PAIRS:
        env = TabletopEnv(name, render=False)
        episode = run_expert_episode(env, seed=0, noise=0.5, expert_seed=0, styled=True)
        env.close()
        if not episode.success:
            failed[name] = episode.failure_reason or f"first success {episode.first_success_step}"
    assert len(failed) <= 1, failed


def test_a_regrasp_still_succeeds():
    env = TabletopEnv("carrot_on_towel", render=False)
    obs = env.reset(seed=1)
    expert = ScriptedExpert(env.task, noise=0.0, style=ExpertStyle(regrasp=True))
    phases = []
    while True:
        result = env.step(expert.act(obs))
        obs = result.observation
        phases.append(expert.phase)
        if result.done:
            break
    env.close()
    assert "regrasp_lift" in phases and result.info["success"]


def test_corpus_config_counts_demos_and_rejects_unknown_pairs(tmp_path):
    path = tmp_path / "g.yaml"
    path.write_text("pretrain:\n  corpus:\n    demos_per_pair: 4\n    rare_demos: 1\n")
    corpus = load_config(path).pretrain.corpus
    counts = corpus.demo_counts(TASKS)
    assert sum(counts.values()) == 13 * 4 + 4 * 1 and counts["stack_cube"] == 1
    held_out = corpus.model_copy(update={"evaluation_tasks": "held_out"}).demo_counts(TASKS)
    assert set(held_out) == set(NEW_PAIRS)
    path.write_text("pretrain:\n  corpus:\n    pairs: [carrot_on_towel, spoon_on_cube]\n")
    with pytest.raises(ConfigError, match=r"pretrain\.corpus.*spoon_on_cube"):
        load_config(path)


def test_corpus_demos_carry_their_phrasing_and_a_style():
    from veritas_core.generators.demos import collect_demos
    from veritas_core.generators.features import FeatureEncoder

    env = TabletopEnv("carrot_on_towel", image_size=64, render=False)
    encoder = FeatureEncoder(camera=env.camera)
    env.close()
    demos = collect_demos({"carrot_on_towel": 3}, 0, 0.5, 0, encoder, image_size=64, workers=1, styled=True,
                          phrased=True)  # fmt: skip
    assert len(demos["carrot_on_towel"]) == 3
    for demo in demos["carrot_on_towel"]:
        assert demo.instruction in phrasings("carrot_on_towel") and len(demo.states) == len(demo.actions)
    assert len({d.instruction for d in demos["carrot_on_towel"]}) >= 2
