"""Verifier scoring latency: VERITAS for N = 5, 64 and 1024 candidates at H = 8 against 10 waypoints (the goal:
N = 1024 under 0.5 ms; the paper reports under 1 ms at N = 5), and every registered verifier at N = 8.

Inputs are a real first frame and the offline planner's plan on the embedded suite, with random chunks; the N
values and verifiers are interleaved round by round so machine noise hits them alike; medians are reported. So that
a figure can be checked on another machine, each comes with ratios measured in the same rounds: VERITAS N = 1024
over N = 5, and every verifier at N = 8 over one env step (physics and camera frame) and over one generator call
sampling the 8 chunks (when a checkpoint is given). Absolute times moved 2-3x between two 2-core boxes; ratios
of work measured side by side move far less.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.stats import summarize_seconds

VERITAS_N = (5, 64, 1024)
HORIZON = 8
WAYPOINTS = 10


def _timed(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


# they need a model file: networks of the default size, barely trained
LEARNED = ("vgps", "robomonkey", "foresight", "counterfactual")


def _learned(name: str, camera, folder: Path):
    """A learned verifier at its default network size (training does not change the scoring cost)."""
    from veritas_core.generators.features import FeatureEncoder
    from veritas_core.verifiers import make_verifier
    from veritas_core.verifiers.learned import IQLSettings, ScorerSettings, save_learned, train_action_scorer, train_iql

    encoder = FeatureEncoder(camera=camera)
    rng = np.random.default_rng(0)
    s, a = rng.normal(size=(64, 7 + encoder.dim)), rng.normal(size=(64, 7))
    if name == "foresight":
        from veritas_core.verifiers.foresight import (
            ForesightSettings,
            Samples,
            feature_dim,
            save_learned_file,
            train_foresight,
        )

        settings = ForesightSettings(steps=1)
        samples = Samples(rng.normal(size=(64, feature_dim(settings.k))), rng.random(64) > 0.5,
                          rng.random(64) > 0.5, rng.normal(size=(64, 2)), np.ones(64))  # fmt: skip
        model, _ = train_foresight(samples, settings)
        path = save_learned_file(folder / "foresight.pt", {"model": model.state_dict(), "camera": camera.to_dict(),
                                                           "k": settings.k}, {"bench": True})  # fmt: skip
        return make_verifier(name, model=str(path))
    if name == "counterfactual":  # the default ensemble (5 members of 256 x 256), one step of training
        from veritas_core.verifiers.counterfactual import GRASP, CounterfactualSettings, Decisions, train_counterfactual
        from veritas_core.verifiers.foresight import feature_dim, save_learned_file

        settings = CounterfactualSettings(steps=1)
        width = feature_dim(settings.k) + GRASP
        data = Decisions(rng.normal(size=(8, 8, width)), rng.normal(size=(8, 8)), np.ones((8, 8), bool),
                         np.array([str(i % 2) for i in range(8)], dtype=object))  # fmt: skip
        model, _ = train_counterfactual(data, settings)
        path = save_learned_file(folder / "counterfactual.pt", {"model": model.state_dict(), "camera":
                                 camera.to_dict(), "k": settings.k}, {"bench": True})  # fmt: skip
        return make_verifier(name, model=str(path))
    if name == "vgps":
        model, _ = train_iql(s, a, np.zeros(64), s, np.ones(64), IQLSettings(steps=1))
        payload = {"model": model.state_dict()}
    else:
        scorer, _ = train_action_scorer(s, a, ScorerSettings(steps=1))
        payload = {"scorer": scorer.state_dict()}
    path = save_learned(folder / f"{name}.pt", payload, encoder, {"bench": True})
    return make_verifier(name, model=str(path))


def run(rounds: int = 50, task: str = "carrot_on_plate", checkpoint: str | None = None) -> dict:
    from veritas_core.envs.tabletop.env import TabletopEnv
    from veritas_core.planning.planners import OfflinePlanner, PlanningFrame
    from veritas_core.planning.repair import validate_trace
    from veritas_core.planning.trace import Plan
    from veritas_core.verifiers import VERIFIER_REGISTRY, make_verifier
    from veritas_core.verifiers.base import VerifierContext

    env = TabletopEnv(task, image_size=128)
    obs = env.reset(layout=0)
    plan = OfflinePlanner().plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos))
    # 10 waypoints, a long VLM trace: the planner's 7, densified by the same validation a VLM reply goes through
    uv = plan.trace.uv
    dense = np.concatenate([np.linspace(uv[i], uv[i + 1], 3)[:-1] for i in range(len(uv) - 1)] + [uv[-1:]])
    keep = np.round(np.linspace(0, len(dense) - 1, WAYPOINTS)).astype(int)
    reply = {"waypoints": [{"uv": list(map(float, dense[k])), "tol_px": 8.0, "min_hold": 1} for k in keep],
             "confidence": 1.0}  # fmt: skip
    plan10 = Plan(plan.instruction, plan.objects, validate_trace(reply, (128, 128)), plan.reference, "offline", True)
    context = VerifierContext(obs.state, obs.rgb, exec_horizon=4)
    rng = np.random.default_rng(0)

    def chunks(n: int) -> np.ndarray:
        c = np.zeros((n, HORIZON, 7))
        c[..., :3] = rng.normal(0, 0.02, (n, HORIZON, 3))
        c[..., 6] = rng.random((n, HORIZON)) > 0.2
        return c

    veritas = make_verifier("veritas")
    veritas.reset(env.instruction, obs.rgb, plan10, env.camera, obs.state)
    batches = {n: chunks(n) for n in VERITAS_N}
    others = {}
    scratch = tempfile.TemporaryDirectory()
    for name in sorted(VERIFIER_REGISTRY):
        v = _learned(name, env.camera, Path(scratch.name)) if name in LEARNED else make_verifier(name)
        if v.privileged:  # the oracle reference replays candidates in a shadow copy of this env
            v.bind(env)
        v.reset(env.instruction, obs.rgb, plan10, env.camera, obs.state)
        others[name] = v
    batch8 = chunks(8)
    generator = None
    if checkpoint is not None:
        import torch

        from veritas_core.generators.lerobot_adapter import LeRobotGenerator

        torch.set_num_threads(1)
        generator = LeRobotGenerator(checkpoint)
        generator.sample(obs, env.instruction, 8, seed=0)  # warm-up: first calls allocate
    # the units the ratios are in: one env step (a small action, physics and the camera frame) in a second env, so
    # the scored env stays at its first frame; and one generator call sampling the same N = 8
    stepper = TabletopEnv(task, image_size=128)
    stepper.reset(layout=0)
    still = np.zeros(7)
    still[6] = 1.0
    over = [False]

    def env_step() -> None:
        if over[0]:
            stepper.reset(layout=0)
        over[0] = bool(stepper.step(still).done)

    for n in VERITAS_N:  # warm-up
        veritas.score(context, batches[n])
    veritas_s: dict[int, list[float]] = {n: [] for n in VERITAS_N}
    others_s: dict[str, list[float]] = {name: [] for name in others}
    step_s: list[float] = []
    generator_s: list[float] = []
    for r in range(rounds):
        for n in VERITAS_N:
            veritas_s[n].append(_timed(veritas.score, context, batches[n]))
        for name, v in others.items():
            others_s[name].append(_timed(v.score, context, batch8))
        step_s.append(_timed(env_step))
        if generator is not None:
            generator.reset()
            generator_s.append(_timed(generator.sample, obs, env.instruction, 8, r))
    env.close()
    stepper.close()
    scratch.cleanup()
    veritas_latency = {f"n_{n}": summarize_seconds(s) for n, s in veritas_s.items()}
    at_n8 = {name: summarize_seconds(s) for name, s in others_s.items()}
    env_step = summarize_seconds(step_s)
    ratios = {
        "veritas_n1024_over_n5": veritas_latency["n_1024"]["median_ms"] / veritas_latency["n_5"]["median_ms"],
        "n8_over_env_step": {k: v["median_ms"] / env_step["median_ms"] for k, v in at_n8.items()},
        "n8_over_veritas_n8": {k: v["median_ms"] / at_n8["veritas"]["median_ms"] for k, v in at_n8.items()},
    }
    generator_call = summarize_seconds(generator_s) if generator_s else None
    if generator_call:
        ratios["n8_over_generator_n8"] = {k: v["median_ms"] / generator_call["median_ms"] for k, v in at_n8.items()}
    return {
        "benchmark": "verifier",
        "horizon": HORIZON,
        "waypoints": len(plan10.trace.waypoints),
        "rounds": rounds,
        "veritas": veritas_latency,
        "veritas_n1024_goal_ms": 0.5,
        "veritas_n1024_meets_goal": veritas_latency["n_1024"]["median_ms"] < 0.5,
        "all_at_n8": at_n8,
        "env_step": env_step,
        "generator_n8": generator_call,
        "checkpoint": checkpoint,
        "ratios": ratios,
    }
