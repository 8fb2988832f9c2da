"""Verifiers on hand-built cases, the VERITAS score against a slow loop written from the appendix, the FSM."""

from __future__ import annotations

import numpy as np
import pytest

from veritas_core.envs.camera import PinholeCamera
from veritas_core.planning.trace import Plan, ReferencePlan, RefWaypoint, SceneObject, Waypoint, WaypointTrace
from veritas_core.verifiers import VERIFIER_REGISTRY, make_verifier
from veritas_core.verifiers.base import ExecutedStep, VerifierContext, forecast_positions
from veritas_core.verifiers.heuristic import fsm_update

PX = 1000.0  # pixels per metre of the test camera: one pixel is a millimetre
ORIGIN = np.array([0.3, 0.0])  # world xy of pixel (0, 0), inside the arm's workspace


class FlatCamera(PinholeCamera):
    """A test camera: pixel = PX * (x, y) (metres), so hand-built cases read in pixels."""

    def __init__(self) -> None:
        pass

    def project(self, points):
        points = np.asarray(points, dtype=float)
        return (points[..., :2] - ORIGIN) * PX, np.ones(points.shape[:-1])

    @property
    def focal_px(self) -> float:
        return PX


def plan_from(uv, tol=3.0, hold=1, skippable=None, gripper=None) -> Plan:
    k = len(uv)
    skippable = skippable or [False] * k
    gripper = gripper or [None] * k
    trace = WaypointTrace(tuple(Waypoint(tuple(map(float, p)), tol, hold, s, 1.0, g)
                                for p, s, g in zip(uv, skippable, gripper, strict=True)))  # fmt: skip
    return Plan("test", (), trace)


def chunk_along(start_xy, pixels_path, gripper=1.0) -> np.ndarray:
    """A chunk (H, 7) whose forecast visits `pixels_path` (H, 2) from `start_xy` (metres)."""
    xy = np.asarray(pixels_path, dtype=float) / PX + ORIGIN
    deltas = np.diff(np.vstack([np.asarray(start_xy) / PX + ORIGIN, xy]), axis=0)
    chunk = np.zeros((len(xy), 7))
    chunk[:, :2] = deltas
    chunk[:, 6] = gripper
    return chunk


STATE0 = np.array([0.3, 0.0, 0.1, 0, 0, 0, 1.0])
TRACE = [(0, 0), (10, 0), (20, 0), (30, 0), (40, 0)]


def veritas(**kw):
    v = make_verifier("veritas", **kw)
    v.reset("test", None, plan_from(TRACE), FlatCamera(), STATE0)
    return v


def test_registry_has_the_paper_verifiers_and_baselines():
    assert {"veritas", "vlm_constraints", "heuristic", "first_sample", "random"} <= set(VERIFIER_REGISTRY)
    with pytest.raises(ValueError, match="unknown verifier 'nope'"):
        make_verifier("nope")
    with pytest.raises(ValueError, match="veritas"):
        make_verifier("veritas", alpha=2.0)


def test_forecast_accumulates_clipped_deltas_within_the_workspace():
    chunks = np.zeros((2, 3, 7))
    chunks[0, :, 0] = 0.01
    chunks[1, :, 2] = -1.0  # clipped to -5 cm per step, then bounded at the table
    path = forecast_positions(np.array([0.3, 0.0, 0.1]), chunks)
    assert path.shape == (2, 3, 3)
    np.testing.assert_allclose(path[0, :, 0], [0.31, 0.32, 0.33])
    np.testing.assert_allclose(path[1, :, 2], [0.05, 0.0, 0.0])


def test_candidate_along_the_trace_beats_one_beside_it():
    v = veritas()
    along = chunk_along([0, 0], [(2.5, 0), (5, 0), (7.5, 0), (10, 0), (12.5, 0), (15, 0), (17.5, 0), (20, 0)])
    beside = chunk_along([0, 0], [(2.5, 6), (5, 12), (7.5, 18), (10, 24), (12.5, 30), (15, 30), (17.5, 30), (20, 30)])
    s = v.score(VerifierContext(STATE0), np.stack([beside, along]))
    assert s.best == 1 and s.scores[1] > s.scores[0]
    for form in ("segment",):
        s2 = veritas(form=form).score(VerifierContext(STATE0), np.stack([beside, along]))
        assert s2.best == 1


def test_min_hold_needs_consecutive_frames_inside_the_tolerance():
    uv = [(0, 0), (10, 0), (20, 0), (30, 0), (40, 0)]
    v = make_verifier("veritas")
    v.reset("t", None, plan_from(uv, hold=3), FlatCamera(), STATE0)
    for _ in range(2):
        v.observe(ExecutedStep(np.zeros(7), STATE0.copy()))
    assert v.index == 0  # two frames inside are not enough
    v.observe(ExecutedStep(np.zeros(7), STATE0.copy()))
    assert v.index == 1
    away = STATE0.copy()
    away[0] = 0.305  # 5 px from waypoint 1: outside its 3 px tolerance
    for _ in range(2):
        v.observe(ExecutedStep(np.zeros(7), STATE0.copy() + np.r_[0.01, 0, 0, 0, 0, 0, 0]))
    v.observe(ExecutedStep(np.zeros(7), away))  # leaving resets the hold counter
    assert v.index == 1 and v.hold == 0


def test_skippable_waypoints_are_passed_when_skip_ahead_is_on():
    uv = [(0, 0), (10, 30), (20, 0), (30, 0), (40, 0)]
    skippable = [False, True, False, False, False]
    for skip_ahead, expected in ((False, 1), (True, 4)):
        v = make_verifier("veritas", skip_ahead=skip_ahead)
        v.reset("t", None, plan_from(uv, skippable=skippable), FlatCamera(), STATE0)
        v.observe(ExecutedStep(np.zeros(7), STATE0))  # reach waypoint 0
        for x in (0.01, 0.02, 0.03):  # straight along y = 0, never near the skippable detour
            state = STATE0.copy()
            state[0] = 0.3 + x
            v.observe(ExecutedStep(np.zeros(7), state))
        assert v.index == expected


def test_score_is_one_once_every_waypoint_is_reached():
    v = veritas()
    path = [(0, 0), (10, 0), (20, 0), (30, 0), (40, 0), (40, 0), (40, 0), (40, 0)]
    s = v.score(VerifierContext(STATE0), chunk_along([0, 0], path)[None])
    assert s.scores[0] == 1.0 and s.details["index_end"][0] == 5


def reference_veritas(path_px, uv, tol, min_hold, alpha, tau, i, hold):
    """Appendix A, Algorithm "VERITAS Verifier", one candidate, written as a plain loop."""
    K = len(uv)
    s = 0.0
    for e in path_px:
        d = float(np.hypot(*(np.asarray(e) - uv[min(i, K - 1)])))
        if i < K and d < tol[i]:
            hold += 1
        else:
            hold = 0
        if i < K and hold >= min_hold[i]:
            i, hold = i + 1, 0
        p = i / K
        s = alpha * p + (1 - alpha) * np.exp(-d / tau)
    if i >= K:
        s = 1.0
    return s


def test_vectorised_veritas_equals_the_appendix_loop_on_random_inputs():
    rng = np.random.default_rng(0)
    cam = FlatCamera()
    for _ in range(40):
        K = int(rng.integers(5, 11))
        uv = rng.uniform(0, 60, (K, 2))
        tol = rng.uniform(2, 15, K)
        hold = rng.integers(1, 4, K)
        trace = WaypointTrace(tuple(Waypoint(tuple(p), t, int(h)) for p, t, h in zip(uv, tol, hold, strict=True)))
        alpha, tau = float(rng.uniform(0, 1)), float(rng.uniform(5, 40))
        v = make_verifier("veritas", alpha=alpha, tau=tau)
        start = np.r_[ORIGIN + rng.uniform(0, 0.06, 2), 0.1, 0, 0, 0, 1]
        v.reset("t", None, Plan("t", (), trace), cam, start)
        for _ in range(int(rng.integers(0, 6))):  # executed history moves the index and the hold counter
            near = uv[min(v.index, K - 1)] / PX + ORIGIN + rng.normal(0, 0.003, 2)
            v.observe(ExecutedStep(np.zeros(7), np.r_[near, 0.1, 0, 0, 0, 1]))
        chunks = np.zeros((16, 8, 7))
        chunks[..., :2] = rng.normal(0, 0.003, (16, 8, 2))
        ctx_state = np.r_[ORIGIN + rng.uniform(0, 0.06, 2), 0.1, 0, 0, 0, 1]
        got = v.score(VerifierContext(ctx_state), chunks).scores
        paths = (forecast_positions(ctx_state[:3], chunks)[..., :2] - ORIGIN) * PX
        want = [reference_veritas(p, uv, tol, hold, alpha, tau, v.index, v.hold) for p in paths]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_gripper_aware_option_prefers_closing_at_the_grasp_waypoint():
    uv = [(0, 0), (10, 0), (20, 0), (30, 0), (40, 0)]
    plan = plan_from(uv, gripper=[None, "close", None, "open", None])
    v = make_verifier("veritas", gripper_weight=0.5)
    v.reset("t", None, plan, FlatCamera(), STATE0)
    v.observe(ExecutedStep(np.zeros(7), STATE0))  # at waypoint 0
    path = [(5, 0), (10, 0), (10, 0), (10, 0)]
    keeps_open = chunk_along([0, 0], path, gripper=1.0)
    closes = keeps_open.copy()
    closes[2:, 6] = 0.0  # closes after reaching the grasp waypoint
    s = v.score(VerifierContext(STATE0), np.stack([keeps_open, closes]))
    assert s.best == 1 and s.details["gripper_mismatch"][1] < s.details["gripper_mismatch"][0]
    plain = veritas().score(VerifierContext(STATE0), np.stack([keeps_open, closes]))
    assert plain.scores[0] == plain.scores[1]  # the paper's form cannot see the gripper


def test_depth_aware_option_sees_motion_along_the_viewing_ray():
    class RayCamera(FlatCamera):
        """Looks straight down: x, y -> pixels; height is invisible in the image."""

        def backproject_to_plane(self, pixels, plane_z):
            return np.r_[np.asarray(pixels) / PX + ORIGIN, plane_z]

    trace = WaypointTrace(tuple(Waypoint((10.0 * k, 0.0), 3.0, 1, False, 1.0, None, 0.05) for k in range(5)))
    plan = Plan("t", (), trace)
    low, high = np.zeros((4, 7)), np.zeros((4, 7))
    low[:, 2] = -0.0125  # ends at the waypoints' 5 cm height (from 10 cm)
    high[:, 2] = 0.0125  # ends at 15 cm: the same pixels
    for depth_aware, distinguishes in ((False, False), (True, True)):
        v = make_verifier("veritas", depth_aware=depth_aware)
        v.reset("t", None, plan, RayCamera(), STATE0)
        s = v.score(VerifierContext(STATE0), np.stack([high, low])).scores
        assert (s[1] > s[0]) == distinguishes


def test_constraints_verifier_resolves_references_from_tracked_objects():
    class StubTracker:
        def __init__(self, frames):
            self.frames = frames

        def reset(self, rgb, names):
            return self.update(rgb)

        def update(self, rgb):
            from veritas_core.perception.detector import ObjectDetection

            c = self.frames[int(rgb[0, 0, 0])]
            return {n: ObjectDetection(n, True, (c[n][0] - 2, c[n][1] - 2, c[n][0] + 2, c[n][1] + 2), c[n], 16.0)
                    for n in c}  # fmt: skip

    frames = [{"carrot": (20.0, 0.0), "plate": (40.0, 0.0)}, {"carrot": (20.0, 10.0), "plate": (40.0, 0.0)}]
    objects = (
        SceneObject("carrot", "source", (18, -2, 22, 2), (20, 0)),
        SceneObject("plate", "target", (38, -2, 42, 2), (40, 0)),
    )
    reference = ReferencePlan((RefWaypoint("role:source", 1.0), RefWaypoint("role:source", 0.5, 1, True),
                               RefWaypoint("midpoint(role:source,role:target)", 1.0, 1, True),
                               RefWaypoint("role:target", 1.0), RefWaypoint("role:target", 0.5)))  # fmt: skip
    plan = Plan("t", objects, plan_from(TRACE).trace, reference)
    v = make_verifier("vlm_constraints", stall_steps=2, tracker=StubTracker(frames))
    frame0 = np.zeros((4, 4, 3), np.uint8)
    v.reset("t", frame0, plan, FlatCamera(), STATE0)
    toward = chunk_along([0, 0], [(5, 0), (10, 0), (15, 0), (19, 0)])
    away = chunk_along([0, 0], [(-5, 0), (-10, 0), (-15, 0), (-19, 0)])
    assert v.score(VerifierContext(STATE0), np.stack([away, toward])).best == 1
    # the object moves: the goal moves with it
    frame1 = np.ones((4, 4, 3), np.uint8)
    at_old = np.r_[0.32, 0.0, 0.1, 0, 0, 0, 1]
    v.observe(ExecutedStep(np.zeros(7), at_old, frame1))
    assert v.index == 0  # (20, 0) is 10 px (2.8 scales) from the carrot's new place
    at_new = np.r_[0.32, 0.01, 0.1, 0, 0, 0, 1]
    v.observe(ExecutedStep(np.zeros(7), at_new, frame1))
    assert v.index == 1
    # waypoint 1 is skippable: stalled for stall_steps frames, it is skipped
    for _ in range(2):
        v.observe(ExecutedStep(np.zeros(7), np.r_[0.3, -0.03, 0.1, 0, 0, 0, 1], frame1))
    assert v.index == 2


def test_fsm_advances_in_order_and_falls_back_as_algorithm_3_says():
    s = "APPROACH"
    s = fsm_update(s, engaged=True, released=False, progress_good=False, is_grasped=False, task_done=False)
    assert s == "ALIGN"
    assert fsm_update("ALIGN", False, False, False, False, False) == "APPROACH"  # lost the object: back
    assert fsm_update("ALIGN", True, False, True, False, False) == "ENGAGE"
    assert fsm_update("ALIGN", True, False, True, True, False) == "MANIPULATE"
    assert fsm_update("ENGAGE", False, False, False, False, False) == "ALIGN"
    assert fsm_update("ENGAGE", True, False, True, True, False) == "MANIPULATE"
    assert fsm_update("MANIPULATE", True, False, True, True, False) == "MANIPULATE"
    assert fsm_update("MANIPULATE", False, True, False, False, False) == "RELEASE"
    assert fsm_update("RELEASE", False, False, False, False, False) == "MANIPULATE"
    assert fsm_update("RELEASE", False, True, True, False, False) == "SETTLE"
    assert fsm_update("SETTLE", False, True, True, False, False) == "SETTLE"
    assert fsm_update("SETTLE", False, True, True, False, True) == "DONE"


def test_heuristic_verifier_runs_through_a_pick_and_place_and_prefers_approaching():
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.envs.tabletop.expert import ScriptedExpert
    from veritas_core.envs.tabletop.tasks import TASKS
    from veritas_core.planning.planners import OfflinePlanner, PlanningFrame

    env = TabletopEnv("carrot_on_plate", image_size=128)
    obs = env.reset(layout=0)
    plan = OfflinePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos))
    v = make_verifier("heuristic")
    v.reset(env.instruction, obs.rgb, plan, env.camera, obs.state)
    source = env.camera.backproject_to_plane(np.array(plan.object("source").center), 0.012)
    toward, away = np.zeros((8, 7)), np.zeros((8, 7))
    toward[:, :3] = (np.r_[source[:2], 0.03] - obs.ee_pos) / 8
    away[:, :3] = -toward[:, :3]
    toward[:, 6] = away[:, 6] = 1.0
    assert v.score(VerifierContext(obs.state, obs.rgb), np.stack([away, toward])).best == 1
    expert = ScriptedExpert(TASKS["carrot_on_plate"])
    stages = []
    for _ in range(60):
        action = expert.act(obs)
        result = env.step(action)
        obs = result.observation
        v.observe(ExecutedStep(action, obs.state, obs.rgb, obs.t))
        stages.append(v.state.stage)
        if result.done:
            break
    env.close()
    order = ["APPROACH", "ALIGN", "ENGAGE", "MANIPULATE", "RELEASE", "SETTLE", "DONE"]
    seen = [s for i, s in enumerate(stages) if i == 0 or s != stages[i - 1]]
    assert "MANIPULATE" in seen and seen[-1] in ("SETTLE", "DONE"), seen
    ranks = [order.index(s) for s in seen]
    assert ranks[-1] >= order.index("SETTLE")


def test_baselines():
    chunks = np.zeros((5, 8, 7))
    first = make_verifier("first_sample")
    first.reset("t", None, None, None, STATE0)
    assert first.score(VerifierContext(STATE0), chunks).best == 0
    a, b = make_verifier("random", seed=3), make_verifier("random", seed=3)
    np.testing.assert_array_equal(a.score(VerifierContext(STATE0), chunks).scores,
                                  b.score(VerifierContext(STATE0), chunks).scores)  # fmt: skip


def test_bench_verifier_reports_every_verifier():
    import json

    from typer.testing import CliRunner

    from flows.cli import app

    result = CliRunner().invoke(app, ["bench", "verifier", "--rounds", "2", "--no-generator", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert set(report["veritas"]) == {"n_5", "n_64", "n_1024"} and report["waypoints"] == 10
    assert set(report["all_at_n8"]) == set(VERIFIER_REGISTRY)  # every registered verifier, privileged included
    # ratios measured in the same rounds, the figures another machine can check
    ratios = report["ratios"]
    # present and positive; how they compare is the benchmark's to say (`veritas bench verifier`): with 2 rounds on
    # a shared 2-core box N = 1024 once measured faster than N = 5 (0.91) and failed CI here
    assert 0 < ratios["veritas_n1024_over_n5"] < float("inf") and report["env_step"]["median_ms"] > 0
    assert set(ratios["n8_over_env_step"]) == set(VERIFIER_REGISTRY) and ratios["n8_over_veritas_n8"]["veritas"] == 1
    assert "n8_over_generator_n8" not in ratios and report["generator_n8"] is None


# --- options that keep the trace informative ----------------------------------------------------------------------


def test_monotone_form_never_scores_a_candidate_further_along_lower():
    rng = np.random.default_rng(1)
    for _ in range(30):
        v = make_verifier("veritas", monotone=True, tau=float(rng.uniform(3, 30)))
        v.reset("t", None, plan_from(TRACE, tol=float(rng.uniform(2, 6))), FlatCamera(), STATE0)
        chunks = np.stack([chunk_along([0, 0], np.cumsum(rng.uniform(-2, 8, (6, 2)), axis=0)) for _ in range(12)])
        s = v.score(VerifierContext(STATE0), chunks)
        order = np.argsort(s.details["index_end"])
        index, score = s.details["index_end"][order], s.scores[order]
        for i in range(len(index)):
            for j in range(len(index)):
                if index[j] > index[i]:
                    assert score[j] >= score[i]
    paper = veritas(alpha=0.5, tau=20.0)  # the paper's sum can put proximity before a waypoint of progress
    behind = chunk_along([0, 0], [(2, 0), (9.5, 0), (14, 0), (16, 0), (18, 0)])  # ends on waypoint 2
    ahead = chunk_along([0, 0], [(2, 0), (9.5, 0), (19, 0), (29, 0), (35, 20)])  # reaches 3, then veers off
    s = paper.score(VerifierContext(STATE0), np.stack([behind, ahead]))
    assert s.details["index_end"][1] > s.details["index_end"][0] and s.scores[1] < s.scores[0]
    mono = make_verifier("veritas", monotone=True)
    mono.reset("t", None, plan_from(TRACE), FlatCamera(), STATE0)
    assert mono.score(VerifierContext(STATE0), np.stack([behind, ahead])).best == 1


def test_prefix_option_scores_only_what_will_be_executed():
    v = make_verifier("veritas", prefix=True)
    v.reset("t", None, plan_from(TRACE), FlatCamera(), STATE0)
    good_start = chunk_along([0, 0], [(5, 0), (10, 0), (60, 60), (60, 60)])  # right now, wild later
    bad_start = chunk_along([0, 0], [(0, 30), (5, 30), (10, 0), (20, 0)])  # wrong now, right later
    context = VerifierContext(STATE0, exec_horizon=2)
    assert v.score(context, np.stack([bad_start, good_start])).best == 1
    assert veritas().score(context, np.stack([bad_start, good_start])).best == 0  # the whole forecast: the other


def test_gripper_gate_only_counts_a_grasp_waypoint_reached_with_the_jaws_closing():
    plan = plan_from(TRACE, gripper=[None, "close", None, "open", None])
    gated = make_verifier("veritas", gripper_gate=True)
    gated.reset("t", None, plan, FlatCamera(), STATE0)
    over_open = chunk_along([0, 0], [(0, 0), (10, 0), (20, 0), (30, 0)], gripper=1.0)  # sweeps past, jaws open
    s = gated.score(VerifierContext(STATE0), over_open[None])
    assert s.details["index_end"][0] == 1  # stuck at the grasp waypoint: it never closed there
    closing = over_open.copy()
    closing[1:3, 6] = 0.0  # closes at the grasp waypoint (and opens again by the place waypoint)
    assert gated.score(VerifierContext(STATE0), closing[None]).details["index_end"][0] > 1


def test_hold_check_sends_the_index_back_when_the_jaws_closed_on_nothing():
    plan = plan_from(TRACE, gripper=[None, "close", None, "open", None])
    v = make_verifier("veritas", hold_check=True)
    v.reset("t", None, plan, FlatCamera(), STATE0)
    closed = np.zeros(7)  # gripper command 0: close
    for x in (0, 10, 10, 20):  # reach waypoint 0, the grasp waypoint, then waypoint 2
        state = np.r_[ORIGIN + np.array([x, 0]) / PX, 0.1, 0, 0, 0, 0.3]  # opening 0.3: something between jaws
        v.observe(ExecutedStep(closed, state))
    assert v.index == 3
    for _ in range(2):  # the jaws close to nothing: the object slipped out
        v.observe(ExecutedStep(closed, np.r_[ORIGIN + np.array([25, 0]) / PX, 0.1, 0, 0, 0, 0.0]))
    assert v.index == 1  # back to the grasp waypoint


def test_no_saturation_keeps_judging_after_the_last_waypoint():
    plan = plan_from(TRACE, gripper=[None, "close", None, "open", None])
    for saturating in (True, False):
        v = make_verifier("veritas", no_saturation=not saturating)
        v.reset("t", None, plan, FlatCamera(), STATE0)
        for x in (0, 10, 20, 30, 40):
            v.observe(ExecutedStep(np.r_[np.zeros(6), 1.0], np.r_[ORIGIN + np.array([x, 0]) / PX, 0.1, 0, 0, 0, 1]))
        assert v.trace_complete
        at_end = np.r_[ORIGIN + np.array([40, 0]) / PX, 0.1, 0, 0, 0, 1]
        stays = chunk_along([40, 0], [(40, 0), (40, 0)], gripper=1.0)
        dives = chunk_along([40, 0], [(20, 0), (10, 0)], gripper=0.0)  # back to re-grasp the placed object
        s = v.score(VerifierContext(at_end), np.stack([dives, stays])).scores
        assert (s[0] == s[1]) if saturating else (s[1] > s[0])


def test_segment_tie_break_orders_candidates_that_tie_on_the_index_rule():
    at_end = np.r_[ORIGIN + np.array([40, 0]) / PX, 0.1, 0, 0, 0, 1]
    far = chunk_along([40, 0], [(40, 20), (40, 30)])
    near = chunk_along([40, 0], [(40, 1), (40, 2)])
    for tie_break, best in (("segment", 1), ("index", 0)):  # the paper's rule: every candidate 1, the tie to row 0
        v = make_verifier("veritas", tie_break=tie_break)
        v.reset("t", None, plan_from(TRACE), FlatCamera(), STATE0)
        for x in (0, 10, 20, 30, 40):
            v.observe(ExecutedStep(np.zeros(7), np.r_[ORIGIN + np.array([x, 0]) / PX, 0.1, 0, 0, 0, 1]))
        assert v.score(VerifierContext(at_end), np.stack([far, near])).best == best


def test_metric_tolerances_and_the_informative_preset():
    class RayCamera(FlatCamera):
        def backproject_to_plane(self, pixels, plane_z):
            return np.r_[np.asarray(pixels) / PX + ORIGIN, plane_z]

    trace = WaypointTrace(tuple(Waypoint((10.0 * k, 0.0), 3.0, 1, False, 1.0, None, 0.1, 0.008) for k in range(5)))
    v = make_verifier("veritas", metric_tol=True)
    v.reset("t", None, Plan("t", (), trace), RayCamera(), STATE0)
    assert np.allclose(v.tol, 8.0)  # 8 mm at 1 px per mm
    preset = make_verifier("veritas", preset="informative", prefix=False).options  # an option on top of a preset
    assert preset.monotone and preset.gripper_gate and preset.depth_aware and not preset.prefix
    with pytest.raises(ValueError, match="preset"):
        make_verifier("veritas", preset="nope")
    with pytest.raises(ValueError, match="no option prefx"):  # a misspelt option is named, never ignored
        make_verifier("veritas", prefx=True)


def test_the_informative_forms_parts_are_named_presets_of_one_frozen_record():
    import dataclasses

    from veritas_core.verifiers.veritas import PRESETS, VeritasOptions

    informative = PRESETS["informative"]
    assert make_verifier("veritas").options == VeritasOptions() == PRESETS["paper"]
    assert make_verifier("veritas", preset=None).options == PRESETS["paper"]
    jaws = PRESETS["jaw-checks"]
    assert (jaws.gripper_gate, jaws.hold_check) == (True, True) and not jaws.prefix
    rest = PRESETS["informative-no-jaws"]
    assert rest == dataclasses.replace(informative, gripper_gate=False, hold_check=False)
    assert make_verifier("veritas", preset="informative", gripper_gate=False, hold_check=False).options == rest
    with pytest.raises(dataclasses.FrozenInstanceError):
        informative.prefix = False


# --- the contract every registered verifier keeps -----------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.planning.planners import OfflinePlanner, PlanningFrame

    env = TabletopEnv("carrot_on_plate", image_size=128)
    obs = env.reset(layout=0)
    plan = OfflinePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos))
    yield env, obs, plan
    env.close()


def build(name: str, env, folder):
    """Any registered verifier with defaults; a learned one with a small model of its default size."""
    from benchmarks.verifier import LEARNED, _learned

    return _learned(name, env.camera, folder) if name in LEARNED else make_verifier(name)


@pytest.mark.parametrize("name", sorted(VERIFIER_REGISTRY))
def test_every_registered_verifier_keeps_the_contract(name, scene, tmp_path):
    from veritas_core.config import VerifierConfig
    from veritas_core.verifiers.base import VerifierBase

    env, obs, plan = scene
    cls = VERIFIER_REGISTRY[name]
    assert issubclass(cls, VerifierBase) and cls.name == name
    # the verifier section's fields it takes are real fields, and the verifier accepts them as parameters
    assert set(cls.config_params) <= set(VerifierConfig.model_fields)
    if cls.config_params:
        make_verifier(name, **{k: getattr(VerifierConfig(name=name), k) for k in cls.config_params})
    v = build(name, env, tmp_path)
    if cls.privileged:
        v.bind(env)
    if cls.needs_plan:
        with pytest.raises(ValueError):  # says it needs a plan instead of failing later
            build(name, env, tmp_path).reset(env.instruction, obs.rgb, None, env.camera, obs.state)
    v.reset(env.instruction, obs.rgb, plan, env.camera, obs.state)
    rng = np.random.default_rng(0)
    chunks = np.zeros((6, 8, 7))
    chunks[..., :3] = rng.normal(0, 0.01, (6, 8, 3))
    chunks[..., 6] = 1.0
    context = VerifierContext(obs.state, obs.rgb, 0, 4)
    candidates = v.propose(context, chunks) if cls.proposes else chunks
    assert candidates.shape[0] >= 6 and candidates.shape[1:] == (8, 7)
    scored = v.score(context, candidates)
    assert scored.scores.shape == (len(candidates),) and np.isfinite(scored.scores).all()
    v.observe(ExecutedStep(chunks[0, 0], obs.state, obs.rgb, 1))
    assert v.trace_complete in (None, True, False)
    assert env.observe().t == 0  # scoring never moved the live episode
