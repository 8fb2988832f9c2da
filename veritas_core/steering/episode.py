"""Best-of-N steering (Phase 1 of the paper's Algorithm 1), with complete capture of what happened.

Every `exec_horizon` steps: sample N chunks from the generator, score them with the verifier, take the argmax
(ties go to the lowest index, so N = 1, or the first-sample verifier, is exactly the plain policy), execute it
open-loop for `exec_horizon` actions (at most the chunk length), feeding each executed step back to the verifier.
Per decision the time spent sampling, verifying, acting (physics) and rendering is recorded, and the candidates
themselves are stored with the decision's first step, so any verifier can be replayed on them offline. The
planner is asked once per episode, on the first frame, and only when the verifier needs a plan; a rejected plan is
recorded and the episode runs unsteered (first-sample) rather than being dropped, so a bad VLM shows up in the
numbers instead of vanishing from them.

Audit (`audit=True`, simulation only): at every decision the privileged lookahead also scores every candidate
(envs/tabletop/potential.py) and the potentials are logged beside the verifier's scores, without changing the
choice: how often a verifier picks what a perfect short-horizon judge would (veritas_core/analysis/audit.py).

Frames (`frames`): "every_step" renders and stores the camera frame before every step (a collection's frames are
its LeRobot dataset's); "decisions" renders only the frames something reads, those the generator, planner and
verifier see at each decision and the final one, and stores those. Rendering reads the simulator and never changes
it, so the episode is the same step for step (tested); an evaluation spends half of each step rendering otherwise.
A verifier that tracks objects through every frame (`reads_every_frame`) gets every frame either way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from veritas_core.envs.base import Observation
from veritas_core.envs.tabletop.potential import Lookahead
from veritas_core.hashing import content_hash
from veritas_core.images import encode_png
from veritas_core.planning.planners import Planner, PlanningFrame
from veritas_core.planning.trace import PlanRejected
from veritas_core.planning.vlm_client import VLMError
from veritas_core.verifiers.base import ExecutedStep, Verifier, VerifierContext, forecast_positions, make_verifier


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    layout: int | None
    seed: int | None
    sample_seed: int

    @property
    def label(self) -> str:
        where = f"fixed/{self.layout}" if self.layout is not None else f"random/{self.seed}"
        return f"{self.task}/{where}"


@dataclass
class EpisodeRecord:
    """One whole episode: the summary row, the step rows, the plan and the per-decision log."""

    episode: dict
    steps: list[dict]
    plan: dict | None
    decisions: list[dict] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)  # the camera frame before each step (for MCAP)


def episode_id_of(spec: EpisodeSpec, meta: dict | None, verifier: str, n: int, exec_horizon: int) -> str:
    """An episode's id, derived from what defines it (its batch, from `meta`, and its layout and sampling seed):
    the same command builds the same episodes under the same ids in any data root, so everything ordered or keyed
    by id downstream (a learned verifier's training order, a selection's id) is reproducible. Within a batch
    (label, sample_seed) is unique, and the batch id is in `meta`, so ids never collide across batches. The
    config hash in `meta` is left out: it says which config asked for the batch, not what the batch is (a
    fine-tuning setting changes it, never the episodes), and with it a data root whose collection was cached
    under an earlier config held other ids than a fresh one, so its learned verifier trained in another order
    and its demo printed another table."""
    identity = {k: v for k, v in (meta or {}).items() if k != "config_hash"}
    return content_hash({"task": spec.task, "layout": spec.layout, "seed": spec.seed,
                         "sample_seed": spec.sample_seed, "meta": identity, "verifier": verifier, "n": n,
                         "exec_horizon": exec_horizon})  # fmt: skip


def select_best(scores: np.ndarray) -> int:
    """argmax with ties to the lowest index (np.argmax's rule); NaN scores never win."""
    scores = np.where(np.isfinite(scores), scores, -np.inf)
    return int(np.argmax(scores))


def _auditor(env):
    return Lookahead(env)


FRAME_POLICIES = ("every_step", "decisions")


def _renders_on_demand(env, active, frames: str) -> bool:
    """Whether this episode may skip the frames nobody reads: asked for, an env whose rendering can be switched
    (the embedded suite's `render_rgb`), and a verifier that does not read every frame (one that does not say is
    assumed to)."""
    if frames not in FRAME_POLICIES:
        raise ValueError(f"frames must be one of {', '.join(FRAME_POLICIES)}, got {frames!r}")
    return frames == "decisions" and getattr(env, "render_rgb", False) and not getattr(active, "reads_every_frame",
                                                                                       True)  # fmt: skip


def _run_decisions(env, generator, active, auditor, spec, n, exec_horizon, keep_frames, episode_id, obs, steps,
                   decisions, frames, timing, on_demand=False):  # fmt: skip
    """The decision loop of Algorithm 1 (sample, verify, select, execute and log) until the episode ends; returns
    (the last step's result, the number of decisions, the last observation). `on_demand`: render only the
    observation that starts the next decision."""
    decision, result = 0, None
    while True:
        batch = generator.sample(obs, env.instruction, n, seed=spec.sample_seed * 100_003 + decision)
        t0 = time.perf_counter()
        horizon = min(exec_horizon, batch.actions.shape[1])
        context = VerifierContext(obs.state, obs.rgb, obs.t, horizon)
        candidates = active.propose(context, batch.actions) if active.proposes else batch.actions
        scored = active.score(context, candidates)
        verify_s = time.perf_counter() - t0
        chosen = select_best(np.asarray(scored.scores, dtype=float))
        oracle = None
        if auditor is not None:  # what a perfect short-horizon judge thinks of the same candidates
            t_audit = time.perf_counter()
            # the oracle verifier's own scores are the audit's labels when it judges the same prefix the same way
            same = active.name == "oracle_lookahead" and not active.stages_only and active.horizon in (0, horizon)
            oracle = np.asarray(scored.scores) if same else auditor.potentials(candidates, horizon)[0]
            timing["audit_s"] += time.perf_counter() - t_audit
        decision_t, decision_ee = int(obs.t), obs.ee_pos.copy()
        chunk = candidates[chosen, :horizon]
        act_s = render_s = 0.0
        for k, action in enumerate(chunk):
            ee_px, _ = env.camera.project(obs.ee_pos)
            steps.append({
                "episode_id": episode_id, "t": int(obs.t), "decision": decision, "state": obs.state.tolist(),
                "action": action.tolist(), "chosen": chosen, "scores": [float(s) for s in scored.scores],
                "ee_px": [float(ee_px[0]), float(ee_px[1])],
                "frame_png": encode_png(obs.rgb) if obs.rgb is not None else b"",
                # the decision's candidates once, on its first step: enough to replay any verifier offline
                "candidates": np.asarray(candidates).reshape(len(candidates), -1).tolist() if k == 0 else None,
                "oracle": None if oracle is None else [float(v) for v in oracle],
            })  # fmt: skip
            if keep_frames and obs.rgb is not None:
                frames.append(obs.rgb)
            if on_demand:
                env.render_rgb = k == len(chunk) - 1
            t1 = time.perf_counter()
            result = env.step(action)
            step_s = time.perf_counter() - t1
            render = getattr(env, "last_render_seconds", 0.0)
            act_s += step_s - render
            render_s += render
            obs = result.observation
            active.observe(ExecutedStep(action, obs.state, obs.rgb, obs.t))
            if result.done:
                break
        decisions.append({
            "decision": decision, "t": decision_t, "chosen": chosen, "scores": [float(s) for s in scored.scores],
            "sample_s": batch.seconds, "verify_s": verify_s, "act_s": act_s, "render_s": render_s,
            "candidates_xyz": forecast_positions(decision_ee, candidates).round(4).tolist(),
            "oracle": None if oracle is None else [float(v) for v in oracle],
        })  # fmt: skip
        timing["sample_s"] += batch.seconds
        timing["verify_s"] += verify_s
        timing["act_s"] += act_s
        timing["render_s"] += render_s
        decision += 1
        if result.done:
            break
    return result, decision, obs


def run_steered_episode(
    env,
    generator,
    verifier: Verifier,
    planner: Planner | None,
    spec: EpisodeSpec,
    *,
    n: int,
    exec_horizon: int,
    meta: dict | None = None,
    keep_frames: bool = True,
    audit: bool = False,
    frames: str = "every_step",
) -> EpisodeRecord:
    if exec_horizon < 1:
        raise ValueError(f"exec_horizon must be >= 1, got {exec_horizon}")
    episode_id = episode_id_of(spec, meta, verifier.name, n, exec_horizon)
    generator.reset()
    start = time.perf_counter()
    obs: Observation = env.reset(layout=spec.layout, seed=spec.seed)
    reset_s = time.perf_counter() - start
    if verifier.privileged:
        verifier.bind(env)
    auditor = _auditor(env) if audit else None
    plan, plan_error = None, None
    if planner is not None and verifier.needs_plan:
        sim = env if getattr(planner, "privileged", False) else None
        try:
            plan = planner.plan(PlanningFrame(obs.rgb, env.instruction, env.camera, obs.ee_pos, sim=sim),
                                reference=verifier.needs_reference)  # fmt: skip
        except PlanRejected as exc:
            plan_error = exc.reason
        except VLMError as exc:  # the endpoint is down or erring: this episode runs unsteered, the batch goes on
            plan_error = f"VLM endpoint failed: {exc}"
    active = verifier
    try:
        active.reset(env.instruction, obs.rgb, plan, env.camera, obs.state)
    except ValueError as exc:  # the verifier cannot work without a plan: run unsteered and say so
        plan_error = plan_error or str(exc)
        active = make_verifier("first_sample")
        active.reset(env.instruction, obs.rgb, None, env.camera, obs.state)
    on_demand = _renders_on_demand(env, active, frames)
    steps, decisions, kept = [], [], []
    timing = {"sample_s": 0.0, "verify_s": 0.0, "act_s": 0.0, "render_s": 0.0, "audit_s": 0.0}
    try:
        result, decision, obs = _run_decisions(env, generator, active, auditor, spec, n, exec_horizon, keep_frames,
                                               episode_id, obs, steps, decisions, kept, timing, on_demand)  # fmt: skip
    finally:
        if auditor is not None:
            auditor.close()
        if on_demand:
            env.render_rgb = True
    if on_demand and obs.rgb is None:  # it ended inside a chunk: the final frame, rendered where it ended
        start = time.perf_counter()
        obs = env.observe()
        timing["render_s"] += time.perf_counter() - start
    info = result.info
    complete = bool(active.trace_complete)
    episode = {
        "episode_id": episode_id, "task": spec.task, "instruction": env.instruction, "label": spec.label,
        "layout": spec.layout, "seed": spec.seed, "sample_seed": spec.sample_seed,
        "verifier": verifier.name, "n": n, "exec_horizon": exec_horizon,
        "success": bool(info["success"]), "first_success_step": info.get("first_success_step"),
        "grasped": bool(info.get("ever_grasped", False)), "moved_wrong_obj": bool(info.get("moved_wrong_obj", False)),
        "held_at_end": bool(info.get("grasped", False)), "final_target_distance_m": info.get("source_target_xy"),
        "failure_reason": info.get("failure_reason"), "length": int(obs.t), "decisions": decision,
        "verifier_complete": complete, "plan_error": plan_error, "reset_s": reset_s, **timing,
        "final_frame_png": encode_png(obs.rgb) if obs.rgb is not None else None,
        **(meta or {}),
    }  # fmt: skip
    return EpisodeRecord(episode, steps, plan.to_dict() if plan else None, decisions, kept)
