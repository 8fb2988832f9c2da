"""The counterfactual verifier: a student of the lookahead's outcome of every candidate, trained on audited store
episodes, scoring from camera detections, proprioception and actions only; and its selection rules."""

from __future__ import annotations

import numpy as np
import pytest
from decoys import ExpertAmongDecoys


def test_the_conservative_rule_keeps_the_policys_sample_unless_a_candidate_is_surely_better():
    from veritas_core.steering.episode import select_best
    from veritas_core.verifiers.counterfactual import select_scores

    # 3 members x 3 candidates: candidate 1 is better on average but the members disagree; candidate 2 is better by
    # a little in every member
    members = np.array([[0.0, 1.5, 0.2], [0.0, -0.9, 0.25], [0.0, 0.6, 0.3]])
    assert select_best(select_scores(members, "argmax", 1.0, 0.05)) == 1
    assert select_best(select_scores(members, "worst", 1.0, 0.05)) == 2
    assert select_best(select_scores(members, "conservative", 1.0, 0.05)) == 2
    assert select_best(select_scores(members, "conservative", 1.0, 0.5)) == 0  # nothing clears a larger margin
    assert select_best(select_scores(np.zeros((3, 4)), "conservative", 1.0, 0.0)) == 0  # all equal: its own sample
    with pytest.raises(ValueError, match="rule must be one of"):
        select_scores(members, "best", 1.0, 0.0)


def test_the_grasp_inputs_place_the_source_in_the_jaws_frame_at_the_first_close():
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.perception.detector import ColorDetector
    from veritas_core.verifiers.counterfactual import GRASP, grasp_features
    from veritas_core.verifiers.foresight import on_table

    env = TabletopEnv("carrot_on_plate")
    try:
        obs = env.reset(layout=0)
        carrot = ColorDetector().detect(obs.rgb, ("carrot",))["carrot"]
        at = on_table(env.camera, carrot)[0]
        state = obs.state.copy()
        opened = np.tile(np.r_[np.zeros(6), 1.0], (4, 1))
        closing = opened.copy()
        closing[2:, 6] = 0.0  # commanded closed from the third action on
        out = grasp_features(np.stack([opened, closing]), 4, state, carrot, env.camera)
        assert out.shape == (2, GRASP) and not out[0].any()  # the jaws never close: nothing to judge
        assert out[1, 0] == 1.0 and out[1, 1] == pytest.approx(0.75)
        # the hand does not move, so the offset is the carrot relative to the hand, turned into the jaws' frame
        assert np.linalg.norm(out[1, 2:4]) == pytest.approx(10 * np.linalg.norm(at - state[:2]), rel=1e-6)
        assert out[1, 4] == pytest.approx(10 * state[2]) and out[1, 5] > 0 and out[1, 6] > 0
    finally:
        env.close()


@pytest.fixture(scope="module")
def audited_store(tmp_path_factory):
    """Audited episodes of the expert hidden among decoys: every decision logs each candidate's potential."""
    from veritas_core.data.store import EpisodeStore
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.steering.episode import EpisodeSpec, run_steered_episode
    from veritas_core.verifiers import make_verifier

    env = TabletopEnv("carrot_on_plate")
    store = EpisodeStore(tmp_path_factory.mktemp("counterfactual") / "store")
    records = [run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("random", seed=seed), None,
                                   EpisodeSpec("carrot_on_plate", None, seed, seed), n=4, exec_horizon=2,
                                   keep_frames=False, audit=True) for seed in range(5)]  # fmt: skip
    store.append(records, batch_id="audited", split="train", round=0)
    yield env, store, [r.episode["episode_id"] for r in records]
    env.close()


def test_the_student_learns_the_lookaheads_ranking_and_needs_audited_episodes(audited_store, tmp_path):
    from veritas_core.analysis.audit import audit_metrics
    from veritas_core.verifiers import make_verifier
    from veritas_core.verifiers.base import VerifierContext, verifier_class
    from veritas_core.verifiers.counterfactual import load_counterfactual, store_decisions

    env, store, ids = audited_store
    cls = verifier_class("counterfactual")
    assert cls.learned and cls.sim_labels and not cls.privileged and not cls.needs_plan
    train, held_out = ids[:4], ids[4:]
    data = store_decisions(store, train, env.camera, k=2)
    assert len(data) > 20 and data.x.shape[1] == 4 and data.mask.all()
    path = cls.fit(store, train, tmp_path, camera=env.camera, k=2, steps=300)
    assert path == cls.fit(store, train, tmp_path, camera=env.camera, k=2, steps=300)  # reused, not retrained
    _, _, k, meta = load_counterfactual(path)
    assert k == 2 and meta["episodes"] == 4 and meta["decisions"] == len(data) and "simulator" in meta["labels"]

    # held out: the student's argmax against the lookahead on the logged candidates of an unseen layout
    from veritas_core.images import decode_png

    verifier = make_verifier("counterfactual", model=str(path), rule="argmax")
    rows = store.steps(held_out, columns=["decision", "state", "frame_png", "candidates", "oracle"]).to_pylist()
    verifier.reset(env.instruction, decode_png(rows[0]["frame_png"]), None, env.camera, np.asarray(rows[0]["state"]))
    replayed = []
    for row in rows:
        if row["candidates"] is None:
            continue
        chunks = np.asarray(row["candidates"]).reshape(4, -1, 7)
        context = VerifierContext(np.asarray(row["state"]), decode_png(row["frame_png"]), 0, 2)
        scores = verifier.score(context, chunks).scores
        replayed.append({"episode_id": "held", "decision": row["decision"], "scores": list(scores),
                         "oracle": row["oracle"], "chosen": int(np.argmax(scores))})  # fmt: skip
    m = audit_metrics(replayed)
    assert m["kendall_tau"] > 0.3 and m["argmax_agreement"] > m["argmax_agreement_random"] + 0.2, m

    # the selection rules replayed on the same held-out decisions from the store: the student's picks hold part
    # of what the candidates hold, and adaptive N draws no more than N
    from veritas_core.analysis.selection_replay import replay_store

    replay = replay_store(store, held_out, str(path), n_values=(2, 4))
    assert replay["decisions"] == len(replayed) and replay["members"] == 5
    at4 = replay["by_n"]["4"]
    assert at4["oracle_gain"] > 0 and at4["rules"]["argmax"]["efficiency"] > 0.2, at4
    assert at4["rules"]["adaptive:2"]["drawn"] <= 4 and at4["rules"]["argmax"]["drawn"] == 4

    # episodes that were not audited carry no labels: a clear error, not a model trained on nothing
    from veritas_core.data.store import EpisodeStore
    from veritas_core.steering.episode import EpisodeSpec, run_steered_episode

    plain = EpisodeStore(tmp_path / "plain")
    record = run_steered_episode(
        env,
        ExpertAmongDecoys(env),
        make_verifier("random"),
        None,
        EpisodeSpec("carrot_on_plate", None, 9, 9),
        n=4,
        exec_horizon=2,
        keep_frames=False,
    )
    plain.append([record], batch_id="plain", split="train", round=0)
    with pytest.raises(ValueError, match="audited episodes"):
        cls.fit(plain, [record.episode["episode_id"]], tmp_path, camera=env.camera, k=2, steps=10)
    with pytest.raises(ValueError, match="needs model="):
        make_verifier("counterfactual")


def test_the_input_ceiling_replays_episodes_exactly_and_trains_a_privileged_student_beside_the_student(audited_store):
    """The PRIVILEGED reference re-simulates audited episodes from their logged actions (exactly: MuJoCo is
    deterministic) to read the scene state at each decision, and scores both students on the same decisions."""
    from veritas_core.analysis.input_ceiling import input_ceiling, resimulate
    from veritas_core.analysis.selection_replay import decision_keys

    env, store, ids = audited_store
    states, fidelity = resimulate(store, ids[:2])
    assert set(fidelity) == set(ids[:2]) and max(fidelity.values()) == 0.0
    assert set(states) == set(decision_keys(store, ids[:2]))
    out = input_ceiling(store, ids[:4], ids[4:], env.camera, steps=30)
    assert out["privileged"] and out["fidelity_test_max"] == 0.0 and out["test_episodes"] == 1
    assert len(out["students"]) == 3
    for figures in out["students"].values():
        assert -1.0 <= figures["kendall_tau"] <= 1.0 and figures["decisions"] == out["test_decisions"]
        assert figures["argmax"]["drawn"] == 4


def test_label_scaling_trains_one_student_per_label_set_and_scores_all_on_the_same_decisions(audited_store):
    from veritas_core.analysis.selection_replay import label_scaling

    env, store, ids = audited_store
    out = label_scaling(store, {"two": ids[:2], "four": ids[:4]}, ids[4:], env.camera, steps=30)
    assert [m["train_episodes"] for m in out["students"].values()] == [2, 4] and out["test_episodes"] == 1
    assert {m["decisions"] for m in out["students"].values()} == {out["test_decisions"]}
