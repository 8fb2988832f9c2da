"""The learned foresight verifier: its labels from logged frames, training from an episode store, and scoring
that applies the trace to the predicted object."""

from __future__ import annotations

import numpy as np
import pytest
from decoys import ExpertGenerator

from veritas_core.perception.detector import ObjectDetection


def detection(center, box, visible=True):
    return ObjectDetection("x", visible, tuple(map(float, box)), tuple(map(float, center)), 20.0)


def test_the_hold_and_placed_labels_read_only_proprioception_and_detections():
    from veritas_core.verifiers.foresight import holds, placed

    ee = np.array([50.0, 50.0])
    gripping = np.array([0, 0, 0, 0, 0, 0, 0.3])  # jaws blocked open by something
    assert holds(gripping, 0.0, (52.0, 51.0), ee, 128.0)
    assert not holds(gripping, 1.0, (52.0, 51.0), ee, 128.0)  # commanded open: not holding
    assert not holds(np.r_[gripping[:6], 0.0], 0.0, (52.0, 51.0), ee, 128.0)  # closed on nothing
    assert not holds(gripping, 0.0, (90.0, 90.0), ee, 128.0)  # something else between the jaws
    target = detection((60, 60), (55, 55, 65, 65))
    assert placed(detection((61, 54), (58, 51, 64, 57)), target, False, 1.0)  # resting on top, above the box
    assert not placed(detection((80, 60), (77, 57, 83, 63)), target, False, 1.0)
    assert not placed(detection((61, 58), (58, 55, 64, 61)), target, True, 1.0)  # still held


@pytest.fixture(scope="module")
def store_of_expert_episodes(tmp_path_factory):
    """Noisy scripted-expert episodes of one task, logged by the steering loop (frames, proprioception)."""
    from veritas_core.data.store import EpisodeStore
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
    from veritas_core.verifiers import make_verifier

    env = TabletopEnv("carrot_on_plate")
    store = EpisodeStore(tmp_path_factory.mktemp("foresight") / "store")
    records = [run_steered_episode(env, ExpertGenerator(env, noise=0.6), make_verifier("first_sample"), None,
                                   EpisodeSpec("carrot_on_plate", None, seed, seed), n=1, exec_horizon=4,
                                   keep_frames=False) for seed in range(6)]  # fmt: skip
    store.append(records, batch_id="experts", split="train", round=0)
    yield env, store, [r.episode["episode_id"] for r in records]
    env.close()


def test_foresight_trains_from_the_store_and_scores_a_grasp_above_a_miss(store_of_expert_episodes, tmp_path):
    from veritas_core.envs.tabletop.expert import ScriptedExpert
    from veritas_core.planning.planners import OfflinePlanner, PlanningFrame
    from veritas_core.verifiers import make_verifier
    from veritas_core.verifiers.base import VerifierContext, verifier_class
    from veritas_core.verifiers.foresight import load_foresight, store_samples

    env, store, ids = store_of_expert_episodes
    samples = store_samples(store, ids, env.camera, k=4)
    assert len(samples) > 100 and 0 < samples.hold.mean() < 1 and samples.placed.max() == 1.0
    path = verifier_class("foresight").fit(store, ids, tmp_path, camera=env.camera, k=4, steps=400)
    assert path == verifier_class("foresight").fit(store, ids, tmp_path, camera=env.camera, k=4, steps=400)  # reused
    _, _, k, meta = load_foresight(path)
    assert k == 4 and meta["episodes"] == 6 and meta["samples"] == len(samples)

    obs = env.reset(layout=0)
    expert = ScriptedExpert(env.task)
    while expert.phase != "close":  # bring the jaws around the carrot
        obs = env.step(expert.act(obs)).observation
    plan = OfflinePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos))
    v = make_verifier("foresight", model=str(path))
    v.reset(env.instruction, obs.rgb, plan, env.camera, obs.state)
    close = np.tile(np.r_[np.zeros(6), 0.0], (4, 1))  # close the jaws here, then hold still
    stay_open = np.tile(np.r_[np.zeros(6), 1.0], (4, 1))
    scored = v.score(VerifierContext(obs.state, obs.rgb, obs.t, 4), np.stack([stay_open, close]))
    assert scored.details["p_hold"][1] > scored.details["p_hold"][0], scored.details
    assert scored.best == 1
