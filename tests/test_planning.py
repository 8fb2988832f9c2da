"""Trace planning: the repair rules, the VLM client against a local chat-completions server, the offline planner
on every task (checked against simulator ground truth, here only), and the `veritas plan` command."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from chat_server import ChatServer, completion
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from veritas_core.planning.repair import validate_objects, validate_reference_plan, validate_trace
from veritas_core.planning.trace import MAX_WAYPOINTS, MIN_WAYPOINTS, PlanRejected, WaypointTrace

SIZE = (128, 128)


def trace_json(n=6, **fields) -> dict:
    points = [{"uv": [10 + 10 * k, 20 + 5 * k], "tol_px": 6.0, "min_hold": 1, "skippable": 0 < k < n - 1,
               "weight": 1.0} for k in range(n)]  # fmt: skip
    return {"waypoints": points, "confidence": 0.8, **fields}


# --- repair rules ---------------------------------------------------------------------------------------------------


def test_clean_reply_passes_unchanged():
    trace = validate_trace(json.dumps(trace_json()), SIZE)
    assert trace.repairs == ()
    assert len(trace.waypoints) == 6 and trace.confidence == 0.8
    assert trace.waypoints[0].uv == (10.0, 20.0) and trace.waypoints[1].skippable


@pytest.mark.parametrize(
    "wrap, expected",
    [
        (lambda j: f"```json\n{j}\n```", "code fence"),
        (lambda j: f"Sure! Here is the plan:\n{j}\nLet me know.", "prose"),
        (lambda j: j.replace("true", "True").replace("false", "False")[:-1] + ",}", "JSON syntax"),
    ],
)
def test_json_is_recovered_from_fences_prose_and_python_literals(wrap, expected):
    trace = validate_trace(wrap(json.dumps(trace_json())), SIZE)
    assert len(trace.waypoints) == 6
    assert any(expected in r for r in trace.repairs), trace.repairs


def test_strings_key_spellings_and_bare_pairs_are_coerced():
    reply = {"waypoints": [{"u": "12", "v": "30", "tol_px": "5px", "min_hold": "2", "skippable": "false"},
                           [40, 50], {"point": "(60, 70)"}, {"x": 80, "y": 90}, {"uv": {"u": 100, "v": 100}}],
             "confidence": "0.9"}  # fmt: skip
    trace = validate_trace(json.dumps(reply), SIZE)
    assert [w.uv for w in trace.waypoints] == [(12, 30), (40, 50), (60, 70), (80, 90), (100, 100)]
    assert trace.waypoints[0].tol_px == 5 and trace.waypoints[0].min_hold == 2
    assert trace.confidence == 0.9


def test_bare_list_is_read_as_waypoints():
    trace = validate_trace(json.dumps(trace_json()["waypoints"]), SIZE)
    assert len(trace.waypoints) == 6 and any("bare list" in r for r in trace.repairs)


def test_normalised_coordinates_are_scaled_to_pixels():
    reply = {"waypoints": [{"uv": [0.1 * k, 0.5], "tol_px": 5} for k in range(1, 7)], "confidence": 1}
    trace = validate_trace(json.dumps(reply), SIZE)
    assert trace.waypoints[0].uv == pytest.approx((12.8, 64.0))
    assert any("normalised" in r for r in trace.repairs)


def test_points_slightly_outside_are_clamped_and_far_outside_dropped():
    reply = trace_json()
    reply["waypoints"][1]["uv"] = [-5, 40]  # within the 10% margin
    reply["waypoints"][2]["uv"] = [500, 40]  # far outside
    trace = validate_trace(json.dumps(reply), SIZE)
    assert trace.waypoints[1].uv == (0.0, 40.0)
    assert all(0 <= w.uv[0] <= 127 and 0 <= w.uv[1] <= 127 for w in trace.waypoints)
    assert any("clamped" in r for r in trace.repairs) and any("outside" in r for r in trace.repairs)
    assert len(trace.waypoints) == MIN_WAYPOINTS  # 5 left, no densifying needed


def test_tolerances_must_be_positive_and_present():
    reply = trace_json()
    reply["waypoints"][0]["tol_px"] = -3
    del reply["waypoints"][1]["tol_px"]
    trace = validate_trace(json.dumps(reply), SIZE)
    assert trace.waypoints[0].tol_px >= 1.0 and trace.waypoints[1].tol_px > 0
    assert any("raised" in r for r in trace.repairs) and any("no tol_px" in r for r in trace.repairs)


def test_too_many_waypoints_are_resampled_keeping_both_ends():
    reply = trace_json(n=12)
    trace = validate_trace(json.dumps(reply), SIZE)
    assert len(trace.waypoints) == MAX_WAYPOINTS
    kept = [w for w in reply["waypoints"] if w["uv"][0] <= 127 * 1.1]  # the rest lie outside the image
    assert trace.waypoints[0].uv == tuple(map(float, kept[0]["uv"]))
    assert trace.waypoints[-1].uv == (min(kept[-1]["uv"][0], 127.0), float(kept[-1]["uv"][1]))


def test_too_few_waypoints_are_densified_with_skippable_midpoints():
    reply = {"waypoints": [{"uv": [10, 10], "tol_px": 4}, {"uv": [90, 10], "tol_px": 4}], "confidence": 1}
    trace = validate_trace(json.dumps(reply), SIZE)
    assert len(trace.waypoints) == MIN_WAYPOINTS
    us = [w.uv[0] for w in trace.waypoints]
    assert us == sorted(us) and us[0] == 10 and us[-1] == 90
    assert all(w.skippable for w in trace.waypoints[1:-1])


def test_start_and_end_are_made_non_skippable():
    reply = trace_json()
    reply["waypoints"][0]["skippable"] = True
    reply["waypoints"][-1]["skippable"] = True
    trace = validate_trace(json.dumps(reply), SIZE)
    assert not trace.waypoints[0].skippable and not trace.waypoints[-1].skippable
    assert sum("non-skippable" in r for r in trace.repairs) == 2


def test_optional_gripper_and_height_fields_are_normalised():
    reply = trace_json()
    reply["waypoints"][2] |= {"gripper": "Grasp", "height_m": 0.02}
    reply["waypoints"][3] |= {"gripper": "wiggle", "height_m": -1}
    trace = validate_trace(json.dumps(reply), SIZE)
    assert trace.waypoints[2].gripper == "close" and trace.waypoints[2].height_m == 0.02
    assert trace.waypoints[3].gripper is None and trace.waypoints[3].height_m == 0.0


def test_confidence_is_clamped_or_recorded_when_missing():
    assert validate_trace(json.dumps(trace_json(confidence=7)), SIZE).confidence == 1.0
    reply = trace_json()
    del reply["confidence"]
    trace = validate_trace(json.dumps(reply), SIZE)
    assert trace.confidence == 0.5 and any("confidence" in r for r in trace.repairs)


@pytest.mark.parametrize(
    "reply, reason",
    [
        ("", "empty"),
        ("I cannot help with that.", "no parseable JSON"),
        ('{"answer": 3}', "no waypoints"),
        ('{"waypoints": "go left"}', "not a list"),
        ('{"waypoints": [{"uv": [1, 2]}]}', "at least 2"),
        ('{"waypoints": [{"uv": [1, "a"]}, {"uv": null}, {"note": 1}]}', "at least 2"),
        ('{"waypoints": [{"uv": [900, 900]}, {"uv": [-400, 5]}, {"uv": [3, 3]}]}', "inside the image"),
        ("42", "not an object"),
        (None, "not text"),
    ],
)
def test_unrepairable_replies_are_rejected_with_a_reason(reply, reason):
    with pytest.raises(PlanRejected) as err:
        validate_trace(reply, SIZE)
    assert reason in err.value.reason


def test_reference_plans_keep_valid_refs_and_drop_pixels_and_bad_refs():
    reply = {"waypoints": [
        {"ref": "role:source", "tol_norm": 1.0, "min_hold": 1},
        {"uv": [10, 10], "tol_px": 4},
        {"ref": "midpoint(role:source, role:target)", "tol_norm": 2, "skippable": True},
        {"ref": "object:plate", "tol_norm": 0.5},
        {"ref": "object:unicorn", "tol_norm": 0.5},
        {"ref": "teleport:now", "tol_norm": 1},
        {"ref": "midpoint(role:source)", "tol_norm": 1},
        {"ref": "role:target", "tol_norm": -1, "min_hold": 2, "skippable": True},
    ]}  # fmt: skip
    plan = validate_reference_plan(json.dumps(reply), {"carrot", "plate"})
    assert [w.ref for w in plan.waypoints] == ["role:source", "midpoint(role:source,role:target)", "object:plate",
                                               "role:target"]  # fmt: skip
    assert plan.waypoints[-1].tol_norm == 1.0 and not plan.waypoints[-1].skippable
    reasons = " ".join(plan.repairs)
    assert "pixel coordinates" in reasons and "unicorn" in reasons and "two references" in reasons


def test_object_list_needs_exactly_one_source_and_target():
    good = {"objects": [{"name": "carrot", "role": "source", "box": [1, 2, 30, 40]},
                        {"name": "plate", "role": "target", "box": [200, 2, 3, 40]}]}  # fmt: skip
    objects = validate_objects(json.dumps(good), SIZE)
    assert objects[1]["box"] == [3, 2, 127, 40]  # clamped and ordered
    with pytest.raises(PlanRejected, match="0 target"):
        validate_objects(json.dumps({"objects": good["objects"][:1]}), SIZE)


# --- property: no input crashes the validator -----------------------------------------------------------------------

json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                      st.text(max_size=12))  # fmt: skip
json_value = st.recursive(json_leaf, lambda kids: st.one_of(st.lists(kids, max_size=6),
                          st.dictionaries(st.text(max_size=8), kids, max_size=6)), max_leaves=30)  # fmt: skip
waypoint_like = st.fixed_dictionaries(
    {"uv": st.one_of(st.lists(st.one_of(st.floats(-300, 400), st.text(max_size=5)), max_size=3), json_leaf)},
    optional={"tol_px": json_leaf | st.floats(-5, 50), "min_hold": json_leaf, "skippable": json_leaf,
              "weight": json_leaf, "gripper": json_leaf, "height_m": json_leaf},
)  # fmt: skip
trace_like = st.fixed_dictionaries({"waypoints": st.lists(waypoint_like | json_value, max_size=14)},
                                   optional={"confidence": json_leaf, "notes": json_leaf})  # fmt: skip


def render_reply(value, style: int) -> str:
    text = json.dumps(value, default=str)
    return [text, f"```json\n{text}\n```", f"Here you go: {text} hope it helps", text[: len(text) // 2], text + "}"][
        style
    ]


@settings(max_examples=1200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(value=st.one_of(trace_like, json_value), style=st.integers(0, 4), raw=st.one_of(st.none(), st.text(max_size=40)))
def test_any_reply_is_repaired_or_rejected_with_a_reason(value, style, raw):
    reply = raw if raw is not None and style == 4 else render_reply(value, style)
    try:
        trace = validate_trace(reply, SIZE)
    except PlanRejected as rejected:
        assert rejected.reason
        return
    assert isinstance(trace, WaypointTrace)
    assert MIN_WAYPOINTS <= len(trace.waypoints) <= MAX_WAYPOINTS
    assert not trace.waypoints[0].skippable and not trace.waypoints[-1].skippable
    for w in trace.waypoints:
        assert 0 <= w.uv[0] <= 127 and 0 <= w.uv[1] <= 127 and w.tol_px > 0 and w.min_hold >= 1 and w.weight > 0
        assert np.isfinite(w.uv).all()


# --- the VLM client against a local server --------------------------------------------------------------------------

FRAME = np.zeros((128, 128, 3), dtype=np.uint8)
OBJECTS = {"objects": [{"name": "carrot", "role": "source", "box": [60, 60, 70, 80]},
                       {"name": "plate", "role": "target", "box": [40, 40, 70, 60]}]}  # fmt: skip
SECRET = "sk-test-0123456789abcdef"


@pytest.fixture
def key_env(monkeypatch):
    monkeypatch.setenv("VERITAS_TEST_VLM_KEY", SECRET)
    return "VERITAS_TEST_VLM_KEY"


def make_client(server, tmp_path, key_env, **kwargs):
    from veritas_core.planning.vlm_client import ChatCompletionsClient

    options = {"api_key_env": key_env, "timeout_s": 2.0, "max_retries": 2, "backoff_s": 0.01,
               "cache_dir": tmp_path / "cache"} | kwargs  # fmt: skip
    return ChatCompletionsClient(server.base_url, "test-model", **options)


def two_call_server(trace_reply: str) -> ChatServer:
    def answer(body):
        prompt = body["messages"][0]["content"][0]["text"]
        if "List the objects" in prompt:
            return completion(json.dumps(OBJECTS))
        if "reference-based waypoints" in prompt:
            return completion(OFFLINE_REFERENCE)
        return completion(trace_reply)

    return ChatServer().reply(200, answer)


OFFLINE_REFERENCE = json.dumps({"waypoints": [{"ref": r, "tol_norm": 1.0} for r in
                                ("role:source", "role:source", "midpoint(role:source,role:target)", "role:target",
                                 "role:target")]})  # fmt: skip


def test_vlm_planner_two_calls_with_image_key_and_json_mode(tmp_path, key_env, caplog):
    from veritas_core.planning.planners import PlanningFrame, VLMPlanner

    caplog.set_level(logging.DEBUG)
    with two_call_server(f"Here:\n```json\n{json.dumps(trace_json())}\n```") as server:
        planner = VLMPlanner(make_client(server, tmp_path, key_env))
        plan = planner.plan(PlanningFrame(FRAME, "put carrot on plate"))
        assert [o.role for o in plan.objects] == ["source", "target"] and len(plan.trace.waypoints) == 6
        assert plan.reference is not None and len(plan.reference.waypoints) == 5 and not plan.stand_in
        first, second = server.requests[0], server.requests[1]
        assert first["headers"]["Authorization"] == f"Bearer {SECRET}"
        assert first["body"]["response_format"] == {"type": "json_object"}
        content = second["body"]["messages"][0]["content"]
        assert content[1]["image_url"]["url"].startswith("data:image/png;base64,")
        assert (
            "Generate 5-10 absolute pixel waypoints" in content[0]["text"] and "Detected objects" in content[0]["text"]
        )
        # a re-run costs nothing: every call comes from the cache
        count = len(server.requests)
        again = VLMPlanner(make_client(server, tmp_path, key_env)).plan(PlanningFrame(FRAME, "put carrot on plate"))
        assert len(server.requests) == count and again.meta["trace_cached"] and again.trace == plan.trace
    leaked = [p for p in (tmp_path / "cache").rglob("*") if p.is_file() and SECRET in p.read_text()]
    assert not leaked and SECRET not in caplog.text and SECRET not in repr(planner.client)


def test_malformed_vlm_reply_is_rejected_with_a_reason(tmp_path, key_env):
    from veritas_core.planning.planners import PlanningFrame, VLMPlanner

    with (
        two_call_server("I think the robot should pick up the carrot.") as server,
        pytest.raises(PlanRejected, match="no parseable JSON"),
    ):
        VLMPlanner(make_client(server, tmp_path, key_env)).plan(PlanningFrame(FRAME, "put carrot on plate"))


def test_client_retries_429_then_succeeds(tmp_path, key_env):
    with (
        ChatServer()
        .reply(429, {"error": "slow down"}, headers={"Retry-After": "0"})
        .reply(200, completion('{"ok": 1}')) as server
    ):
        reply = make_client(server, tmp_path, key_env).complete("hi", FRAME, call="t", prompt_version="v",
                                                                instruction="i")  # fmt: skip
    assert reply.text == '{"ok": 1}' and reply.attempts == 2 and not reply.cached


def test_client_gives_up_after_timeouts_with_a_clear_error(tmp_path, key_env):
    from veritas_core.planning.vlm_client import VLMError

    with ChatServer().reply(200, completion("late"), delay=1.0) as server:
        client = make_client(server, tmp_path, key_env, timeout_s=0.2, max_retries=1)
        with pytest.raises(VLMError, match="no reply after 2 attempt") as err:
            client.complete("hi", FRAME, call="t", prompt_version="v", instruction="i")
    assert SECRET not in str(err.value) and "Timeout" in str(err.value)


def test_client_drops_json_mode_when_the_server_refuses_it(tmp_path, key_env):
    with ChatServer().reply(400, {"error": "unknown field response_format"}).reply(200, completion("{}")) as server:
        client = make_client(server, tmp_path, key_env)
        assert client.complete("hi", None, call="t", prompt_version="v", instruction="i").text == "{}"
    assert "response_format" in server.requests[0]["body"] and "response_format" not in server.requests[1]["body"]
    assert not client.json_mode


def test_client_fails_fast_on_other_client_errors(tmp_path, key_env):
    from veritas_core.planning.vlm_client import VLMError

    with ChatServer().reply(401, {"error": f"bad key {SECRET}"}) as server:
        with pytest.raises(VLMError, match="401") as err:
            make_client(server, tmp_path, key_env).complete("hi", None, call="t", prompt_version="v", instruction="i")
        assert len(server.requests) == 1
    assert SECRET not in str(err.value)


# --- the offline planner on every task, against ground truth --------------------------------------------------------


@pytest.mark.parametrize("task", ["spoon_on_towel", "carrot_on_plate", "stack_cube", "eggplant_in_basket"])
def test_offline_planner_trace_goes_from_gripper_via_source_to_target(task):
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.envs.tabletop.tasks import TASKS
    from veritas_core.planning.planners import OfflinePlanner, PlanningFrame

    env = TabletopEnv(task, image_size=128)
    for layout in (0, 7):
        obs = env.reset(layout=layout)
        plan = OfflinePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos))
        assert plan.stand_in and plan.planner == "offline"
        uv, tol = plan.trace.uv, plan.trace.tol_px
        project = lambda p: env.camera.project(np.asarray(p))[0]  # noqa: E731
        # ground truth, used only here: where the gripper, the source and the target really are in the image
        assert np.linalg.norm(uv[0] - project(obs.ee_pos)) < 2.0
        source_px = project(obs.object_poses[TASKS[task].source][:3])
        target_px = project(obs.object_poses[TASKS[task].target][:3])
        assert (np.linalg.norm(uv - source_px, axis=1) < tol).any(), "no waypoint within tolerance of the source"
        assert np.linalg.norm(uv[-1] - target_px) < 2.5 * tol[-1]
        grip = [w.gripper for w in plan.trace.waypoints]
        assert grip.index("close") < grip.index("open")
        assert {o.role: o.name for o in plan.objects} == {"source": TASKS[task].source, "target": TASKS[task].target}
    env.close()


def test_plan_command_prints_the_plan_and_writes_the_overlay(tmp_path):
    from typer.testing import CliRunner

    from flows.cli import app

    out = tmp_path / "overlay.png"
    result = CliRunner().invoke(app, ["plan", "--task", "stack_cube", "--json", "--out", str(out)])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["ok"] and payload["stand_in"] and len(payload["trace"]["waypoints"]) >= 5
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plan_command_exits_nonzero_with_the_reason_on_a_bad_endpoint(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from flows.cli import app

    monkeypatch.setenv("VERITAS_DATA_ROOT", str(tmp_path))  # the reply cache goes under the data root

    with ChatServer().reply(200, completion("no idea")) as server:
        result = CliRunner().invoke(app, ["plan", "--planner", "openai", "--base-url", server.base_url, "--model", "m",
                                          "--json", "--out", str(tmp_path / "o.png")])  # fmt: skip
    assert result.exit_code == 1
    assert json.loads(result.stdout)["error"] == "PlanRejected"


def test_an_endpoint_failing_on_the_reference_call_keeps_the_good_trace(tmp_path, key_env):
    """Objects and trace answered, then HTTP 500 on the reference prompt: the plan stands, without a reference,
    and says why (only the constraints verifier needs one, and it refuses to run without it)."""
    from veritas_core.planning.planners import PlanningFrame, VLMPlanner

    server = ChatServer().reply(200, completion(json.dumps(OBJECTS))).reply(200, completion(json.dumps(trace_json())))
    server.reply(500, "overloaded")
    with server:
        plan = VLMPlanner(make_client(server, tmp_path, key_env, max_retries=0, cache_dir=None)).plan(
            PlanningFrame(FRAME, "put carrot on plate"), reference=True
        )
    assert len(plan.trace.waypoints) == 6 and plan.reference is None
    assert plan.meta["reference_error"].startswith("VLM endpoint failed") and "HTTP 500" in plan.meta["reference_error"]
