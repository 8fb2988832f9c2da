"""The privileged references (snapshot, stage potential, lookahead verifier, expert-trace planner), the audit that
compares any verifier's choices with them, and the rule that they never select training data by default."""

from __future__ import annotations

import numpy as np
import pytest
from decoys import ExpertAmongDecoys

from veritas_core.envs.tabletop.env import TabletopEnv
from veritas_core.envs.tabletop.expert import ScriptedExpert
from veritas_core.steering.episode import EpisodeSpec, run_steered_episode


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv("carrot_on_plate", image_size=128)
    yield e
    e.close()


def expert_run(env, layout: int, steps: int, noise: float = 0.0, seed: int = 0):
    obs = env.reset(layout=layout)
    expert = ScriptedExpert(env.task, noise=noise, seed=seed)
    for _ in range(steps):
        obs = env.step(expert.act(obs)).observation
    return obs, expert


def test_a_snapshot_restored_into_another_env_continues_exactly(env):
    import copy

    obs, expert = expert_run(env, layout=3, steps=12, noise=0.5, seed=1)
    snapshot = env.snapshot()
    twin_expert = copy.deepcopy(expert)
    actions, states, infos = [], [], []
    for _ in range(20):
        actions.append(expert.act(obs))
        result = env.step(actions[-1])
        obs = result.observation
        states.append(obs.state)
        infos.append(result.info)
    shadow = TabletopEnv("carrot_on_plate", render=False)
    shadow.restore(snapshot)
    for action, state, info in zip(actions, states, infos, strict=True):
        result = shadow.step(action)
        np.testing.assert_array_equal(result.observation.state, state)
        assert result.info["grasped"] == info["grasped"] and result.info["success"] == info["success"]
    assert twin_expert.phase != expert.phase or twin_expert.phase == "idle"  # the expert really moved on
    with pytest.raises(ValueError, match="cannot be restored"):
        TabletopEnv("stack_cube", render=False).restore(snapshot)


def test_the_stage_potential_orders_an_expert_episode_and_does_not_saturate_at_success(env):
    from veritas_core.envs.tabletop.potential import stage_of, stage_potential

    obs = env.reset(layout=0)
    expert = ScriptedExpert(env.task)
    values = []
    for _ in range(env.max_steps):
        result = env.step(expert.act(obs))
        obs = result.observation
        values.append(stage_potential(env, result.terminated).value)
    stages = stage_of(np.array(values))
    assert result.info["success"] and stages[-1] == 4  # success band at the end
    assert list(stages) == sorted(stages)  # reach -> grasped -> (released) -> success, never backwards
    first_success = int(np.argmax(stages == 4))
    assert values[-1] > values[first_success]  # jaws open and clear of the placed carrot beat the moment of release
    assert stage_potential(env, terminated=True).value == -1.0


def test_oracle_lookahead_finds_the_expert_among_decoys_and_reproduces_the_executed_path(env):
    from veritas_core.envs.tabletop.potential import Lookahead
    from veritas_core.verifiers import make_verifier

    spec = EpisodeSpec("carrot_on_plate", 0, None, sample_seed=0)
    steered = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("oracle_lookahead"), None, spec,
                                  n=4, exec_horizon=1)  # fmt: skip
    plain = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("first_sample"), None, spec, n=4,
                                exec_horizon=1)  # fmt: skip
    assert steered.episode["success"] and not plain.episode["success"]
    # the shadow's future is the real one: a chunk looked ahead then executed lands where the lookahead said
    expert_run(env, layout=2, steps=10)
    chunk = np.tile([0.01, 0.0, -0.005, 0, 0, 0, 1.0], (1, 4, 1))
    look = Lookahead(env)
    potential, _ = look.potentials(chunk, 4)
    for action in chunk[0]:
        env.step(action)
    from veritas_core.envs.tabletop.potential import stage_potential

    assert potential[0] == pytest.approx(stage_potential(env).value)


def test_the_oracle_planner_draws_the_experts_path_with_its_gripper_events(env):
    from veritas_core.planning.oracle import OraclePlanner
    from veritas_core.planning.planners import PlanningFrame

    obs = env.reset(layout=4)
    plan = OraclePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos, sim=env))
    events = [w.gripper for w in plan.trace.waypoints]
    assert events.count("close") == 1 and events.count("open") == 1 and events.index("close") < events.index("open")
    assert plan.meta["privileged"] and not plan.stand_in and plan.reference is not None
    assert all(w.height_m is not None and w.tol_m is not None for w in plan.trace.waypoints)
    grasp = plan.trace.waypoints[events.index("close")]
    carrot = env.camera.project(obs.object_poses["carrot"][:3])[0]
    assert np.hypot(*(np.array(grasp.uv) - carrot)) < 6  # the expert grasps the carrot near its centre
    assert env.observe().t == 0  # planning ran in a shadow copy: the live episode did not move
    with pytest.raises(Exception, match="privileged"):
        OraclePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos))


def test_kendall_tau_and_the_decision_metrics():
    from veritas_core.analysis.audit import audit_metrics, kendall_tau_b
    from veritas_core.envs.tabletop.potential import stage_of

    assert kendall_tau_b([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert kendall_tau_b([3, 2, 1], [10, 20, 30]) == pytest.approx(-1.0)
    assert kendall_tau_b([1, 1, 1], [1, 2, 3]) is None
    assert list(stage_of([-1, 0.5, 2.5, 5.6, 6.2])) == [0, 1, 2, 3, 4]
    steps = [  # decision 0: the verifier picks the grasp (stage 2) over two misses; decision 1: it picks wrong
        {"episode_id": "e", "decision": 0, "chosen": 1, "scores": [0.1, 0.9, 0.2], "oracle": [1.2, 2.5, 1.3]},
        {"episode_id": "e", "decision": 0, "chosen": 1, "scores": [0.1, 0.9, 0.2], "oracle": [1.2, 2.5, 1.3]},
        {"episode_id": "e", "decision": 1, "chosen": 0, "scores": [0.5, 0.5, 0.1], "oracle": [3.0, 3.5, 3.1]},
    ]
    m = audit_metrics(steps, [{"episode_id": "e", "success": False, "verifier_complete": True}])
    assert m["decisions"] == 2 and m["stage_deciding_decisions"] == 1 and m["stage_pick_rate"] == 1.0
    assert m["argmax_agreement"] == 0.5 and m["argmax_agreement_random"] == pytest.approx(1 / 3)
    assert m["tied_decisions"] == 0.5 and m["regret"] == pytest.approx(0.25)
    assert m["stage_pair_accuracy"] == 1.0 and m["trace_complete_among_failures"] == 1.0
    # the choices' potential over a random pick's, as a share of the best pick's: (5/6 - 0.2) / (5/6 + 0.3)
    assert m["selection_efficiency"] == pytest.approx((5 / 6 - 0.2) / (5 / 6 + 0.3))


def test_an_audited_episode_logs_the_oracle_beside_the_choice_and_replays_offline(env, tmp_path):
    from veritas_core.analysis.audit import audit_metrics, replay_scores
    from veritas_core.data.store import EpisodeStore
    from veritas_core.planning.planners import OfflinePlanner
    from veritas_core.verifiers import make_verifier

    spec = EpisodeSpec("carrot_on_plate", 1, None, sample_seed=1)
    record = run_steered_episode(env, ExpertAmongDecoys(env), make_verifier("veritas"), OfflinePlanner(), spec, n=4,
                                 exec_horizon=2, audit=True)  # fmt: skip
    first_steps = [s for s in record.steps if s["candidates"] is not None]
    assert len(first_steps) == record.episode["decisions"] and all(len(s["oracle"]) == 4 for s in record.steps)
    assert np.asarray(first_steps[0]["candidates"]).shape == (4, 2 * 7)  # N chunks of H = 2 actions, flattened
    assert record.episode["audit_s"] > 0
    store = EpisodeStore(tmp_path / "store")
    store.append([record], batch_id="b", split="eval", round=0)
    logged = audit_metrics(store.steps(columns=["decision", "chosen", "scores", "oracle"]).to_pylist())
    assert logged["decisions"] == record.episode["decisions"]
    replayed = replay_scores(store, [record.episode["episode_id"]], lambda: make_verifier("veritas"),
                             lambda task: env.camera, OfflinePlanner())  # fmt: skip
    assert [r["scores"] for r in replayed] == [s["scores"] for s in first_steps]  # the same verifier, the same scores


def test_a_privileged_reference_never_collects_training_data_unless_allowed(tiny_pretrain):
    from veritas_core.config import ExperimentConfig
    from veritas_core.pipeline.flywheel import rollouts
    from veritas_core.steering.conditions import steer_settings

    config, root, result = tiny_pretrain
    checkpoint = str(result.checkpoint)
    for condition in ("oracle_lookahead", "veritas:planner=oracle"):
        assert steer_settings(config, checkpoint, condition, None, {}).privileged
        with pytest.raises(ValueError, match="never selects training data"):
            rollouts(config, checkpoint, "stack_cube", purpose="collect", condition=condition, round_k=1, root=root,
                     workers=0)  # fmt: skip
    assert not steer_settings(config, checkpoint, "veritas", None, {}).privileged
    raw = config.model_dump(mode="json")
    allowed = ExperimentConfig.model_validate({**raw, "flywheel": {**raw["flywheel"], "allow_privileged": True},
                                               "rollout": {**raw["rollout"], "episodes_per_task": 1, "workers": 0},
                                               "steer": {"n": 2, "exec_horizon": 4}})  # fmt: skip
    summary = rollouts(allowed, checkpoint, "stack_cube", purpose="collect", condition="oracle_lookahead",
                       round_k=1, root=root, workers=0)  # fmt: skip
    assert summary["trials"] == 1 and summary["verifier"] == "oracle_lookahead"
