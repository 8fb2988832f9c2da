"""The Bridge-like pretraining corpus: every pair is solvable and grounded, and the evaluation tasks are untouched."""

import json

import numpy as np
import pytest

from veritas_core.config import ConfigError, load_config
from veritas_core.envs.expert_episodes import run_expert_episode
from veritas_core.envs.tabletop.corpus import CORPUS, phrasings, task_index
from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.expert import ExpertStyle, ScriptedExpert
from veritas_core.envs.tabletop.layouts import fixed_layout, random_layout
from veritas_core.envs.tabletop.tasks import TASKS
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


def test_scene_encoder_gives_every_object_a_slot_and_no_grounding():
    from veritas_core.generators.features import SCENE_CLASSES, SCENE_TOKENS, SLOT_DIM, FeatureEncoder

    env = TabletopEnv("carrot_on_towel", image_size=128)
    obs = env.reset(seed=2)
    encoder = FeatureEncoder(camera=env.camera, kind="scene")
    vector = encoder.environment_state(obs.rgb, env.instruction, obs.ee_pos)
    env.close()
    assert vector.shape == (encoder.dim,) == (SCENE_TOKENS + SLOT_DIM * len(SCENE_CLASSES),)
    ids, slots = vector[:SCENE_TOKENS], vector[SCENE_TOKENS:].reshape(len(SCENE_CLASSES), SLOT_DIM)
    assert np.count_nonzero(ids) == len(env.instruction.split()) and ids.max() < 256
    np.testing.assert_array_equal(ids, encoder.word_ids(env.instruction.upper()))
    assert slots[:, 0].sum() >= 7  # every object in view (one may hide behind another)
    np.testing.assert_array_equal(slots[:, 6:], np.eye(len(SCENE_CLASSES)))
    # an instruction the lexicon cannot ground is still an input: grounding is the policy's job now
    assert encoder.environment_state(obs.rgb, "tidy up the table", obs.ee_pos).shape == (encoder.dim,)


def test_slot_attention_reads_word_ids_unclipped_and_ignores_objects_out_of_view():
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature

    from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig
    from veritas_core.generators.flow_policy.modeling_veritas_flow import VeritasFlowPolicy

    tokens, slots, slot_dim = 4, 3, 5
    config = VeritasFlowConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (7,)),
                        "observation.environment_state": PolicyFeature(FeatureType.ENV, (tokens + slots * slot_dim,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        hidden_dim=32, num_layers=2, scene_tokens=tokens, scene_slots=slots, slot_dim=slot_dim, embed_dim=8,
    )  # fmt: skip
    policy = VeritasFlowPolicy(config)
    scene = torch.zeros(2, tokens + slots * slot_dim)
    scene[:, :tokens] = torch.tensor([200.0, 17.0, 0.0, 0.0])  # ids far beyond input_clip
    body = scene[:, tokens:].view(2, slots, slot_dim)
    body[:, :2, 0] = 1.0  # slots 0 and 1 visible, slot 2 not
    body[:, 2, 1:] = 50.0  # an unseen slot's junk must not leak into the condition
    batch = {"observation.state": torch.zeros(2, 7), "observation.environment_state": scene}
    condition = policy._condition(batch)
    assert condition.shape == (2, policy.scene.dim) and torch.isfinite(condition).all()
    assert condition.abs().max() < 10
    other = dict(batch, **{"observation.environment_state": scene.clone()})
    other["observation.environment_state"][:, 0] = 201.0
    assert not torch.allclose(policy._condition(other), condition)  # a different word changes the condition
    assert policy.predict_action_chunk(batch).shape == (2, config.chunk_size, 7)


def test_the_grounding_loss_ignores_a_label_on_an_object_out_of_view(tmp_path):
    """An out-of-view object's slot logit is masked to -1e4; its label would cost ~1e4 and swamp the batch."""
    import json as _json

    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature

    from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig
    from veritas_core.generators.flow_policy.modeling_veritas_flow import VeritasFlowPolicy

    tokens, slots, slot_dim = 4, 3, 5
    labels = tmp_path / "grounding.json"
    labels.write_text(_json.dumps({"put a on b": [0, 1], "put c on b": [2, 1]}))
    config = VeritasFlowConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (7,)),
                        "observation.environment_state": PolicyFeature(FeatureType.ENV, (tokens + slots * slot_dim,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        hidden_dim=32, num_layers=2, scene_tokens=tokens, scene_slots=slots, slot_dim=slot_dim, embed_dim=8,
        grounding_labels_path=str(labels),
    )  # fmt: skip
    policy = VeritasFlowPolicy(config)
    scene = torch.zeros(2, tokens + slots * slot_dim)
    scene[:, :tokens] = torch.tensor([3.0, 5.0, 7.0, 0.0])
    scene[:, tokens:].view(2, slots, slot_dim)[:, :2, 0] = 1.0  # slot 2 (object c) out of view in both frames
    batch = {"observation.state": torch.zeros(2, 7), "observation.environment_state": scene,
             "action": torch.zeros(2, config.chunk_size, 7), "task": ["put a on b", "put c on b"]}  # fmt: skip
    _, parts = policy.forward(batch)
    assert parts["grounding_loss"] < 10  # ~ln 2 per role, not ~1e4 / 4
    _, alone = policy.forward(dict(batch, task=["put c on b", "put c on b"]))
    assert alone["grounding_loss"] < 10  # only the in-view target's label counts


def test_a_generalist_pretrains_on_the_corpus_with_lerobot_train(data_root, tiny_pretrain):
    from veritas_core.config import ExperimentConfig
    from veritas_core.generators.features import SCENE_CLASSES
    from veritas_core.generators.lerobot_adapter import LeRobotGenerator
    from veritas_core.generators.pretrain import pretrain

    config = ExperimentConfig.model_validate({
        "name": "tiny-generalist", "sim": {"tasks": ["carrot_on_plate"]},
        "pretrain": {"observation": "scene", "train_steps": 4, "batch_size": 8, "demo_noise": 0.3, "hidden_dim": 64,
                     "corpus": {"pairs": ["carrot_on_towel", "spoon_on_plate", "carrot_on_plate"],
                                "demos_per_pair": 2, "rare_demos": 1}},
    })  # fmt: skip
    result = pretrain(config, workers=0, root=data_root)
    policy_config = json.loads((result.checkpoint / "config.json").read_text())
    assert policy_config["scene_tokens"] == 12 and policy_config["scene_slots"] == 8
    tasks = result.dataset / "meta" / "tasks.parquet"
    import pandas as pd

    instructions = list(pd.read_parquet(tasks).index)
    assert len(instructions) >= 3  # several pairs (and phrasings), the evaluation task among them, rarely
    labels = json.loads((result.dataset / "meta" / "veritas_grounding.json").read_text())
    assert set(labels) == set(instructions)  # every demonstrated phrasing, labelled with its pair's slots
    for instruction, (source, target) in labels.items():
        named = ground_instruction(instruction)  # the lexicon as the test's oracle only
        assert (SCENE_CLASSES[source], SCENE_CLASSES[target]) == (named.source, named.target)
    assert set(policy_config["input_features"]) == {"observation.state", "observation.environment_state"}
    log = (result.checkpoint.parent / "train.log").read_text()
    assert "grounding_loss:" in log  # the instructions reached the policy with their labels
    env = TabletopEnv("carrot_on_plate")
    obs = env.reset(layout=0)
    batch = LeRobotGenerator(result.checkpoint).sample(obs, env.instruction, 4, seed=0)
    env.close()
    assert batch.actions.shape == (4, 8, 7) and np.all(np.isfinite(batch.actions))

    # Fine-tuning labels the instructions of the data it trains on (D_auto holds the evaluation tasks' own, which
    # the corpus rarely uses), keeps the labels beside the tuned weights and points the config at them
    from veritas_core.training.finetune import finetune, grounding_labels

    tuned = finetune(result.checkpoint, result.dataset, data_root, steps=2, lr=1e-4, batch_size=4)
    tuned_config = json.loads((tuned / "config.json").read_text())
    assert tuned_config["grounding_labels_path"] == str(tuned / "veritas_grounding.json")
    assert set(json.loads((tuned / "veritas_grounding.json").read_text())) == set(instructions)
    assert "grounding_loss:" in (tuned.parent / "train.log").read_text()
    # The slot attention read back on a logged episode's frames (veritas experiment grounding-check)
    from veritas_core.analysis.grounding_check import attention_check
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.batch import SteerSettings, run_batch
    from veritas_core.steering.specs import collection_episodes

    store = EpisodeStore(data_root / "grounding-store")
    settings = SteerSettings(str(result.checkpoint), 1, 8, "first_sample", {}, {"kind": "offline"},
                             meta={"round": 0, "split": "train"})  # fmt: skip
    run_batch(settings, collection_episodes("carrot_on_plate", 1, 900_000), store, workers=0)
    episodes = store.episodes(frames=False).to_pylist()
    check = attention_check(store, episodes, {"base": result.checkpoint, "tuned": tuned}, decisions=3)
    read = {name: sum(g["decisions"] for g in groups.values()) for name, groups in check["attention"].items()}
    assert read == {"base": 3, "tuned": 3}
    assert all(0 <= g["source_right"] <= 1 and 0 < g["mean_source_weight"] <= 1
               for groups in check["attention"].values() for g in groups.values() if g["decisions"])  # fmt: skip
    from veritas_core.analysis.grounding_check import reach_check

    reach = reach_check(store, episodes)
    assert sum(g["episodes"] for g in reach.values()) == 1  # the source is in view at the start
    assert all(g["median_closest_to_source_px"] >= 0 and 0 <= g["reached_source"] <= 1 for g in reach.values())
    from veritas_core.analysis.grounding_check import clutter_check

    clutter = clutter_check(store, episodes)
    assert clutter["near"]["episodes"] + clutter["far"]["episodes"] == 1
    from veritas_core.analysis.grounding_check import moved_check, sweep_check

    sweep = sweep_check(store, episodes)
    assert sum(g["episodes"] for g in sweep.values()) == 1
    assert all(g["swept_a_distractor"] <= g["passed_over_a_distractor"] <= g["episodes"] for g in sweep.values())
    assert moved_check(store, store.episodes(frames=True).to_pylist())["episodes"] == 1
    with pytest.raises(ValueError, match="no slot attention"):
        attention_check(store, episodes, {"specialist": tiny_pretrain[2].checkpoint})
    eggplant = grounding_labels(["put eggplant into yellow basket", "dance"])
    assert {k: [SCENE_CLASSES[i] for i in v] for k, v in eggplant.items()} == {
        "put eggplant into yellow basket": ["eggplant", "basket"]
    }
