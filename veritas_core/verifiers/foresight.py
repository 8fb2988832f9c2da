"""`foresight`: a learned object-centric forecast of what each candidate chunk does to the object, judged against
the trace (after FOREWARN, Wu et al. 2025: predict each candidate plan's outcome, then judge the prediction).

A position trace only sees where the hand goes; what decides these tasks is whether the jaws close on the object,
where the object goes while held, and where it is let go. So a small model predicts, from non-privileged inputs
only (proprioception, the detections of the plan's source and target in the current frame, and the candidate's
first k actions), k steps ahead:
- `hold`: whether the gripper then holds the source (the jaws commanded closed but blocked open by something, and
  the source's detection at the gripper);
- where the source then is in the image (its detection's displacement).
Its labels come from the episode store's own logs (the detector run on the frame logged k steps later, and the
proprioception there), so the same code trains on a real robot's store; each flywheel round it is retrained on
the grown store (the flywheel improves the verifier too).

Scoring applies the plan to the predicted object, not only the hand (any trace in the schema works; gripper events
and heights are used when present): with g the grasp waypoint (the first "close" event, else the waypoint nearest
the source) and p the place waypoint (the first "open" after it, else the last),
    held      2 + 3 * progress of the predicted source along the trace from g to p
    let go    5.5 + 0.5 * (gripper open and clear above) if the predicted source is on the target, else
              1.5 * closeness of the forecast gripper to the grasp point (which moves with the detected source)
    score     P(hold) * held + (1 - P(hold)) * let go
a non-privileged mirror of the oracle's stage potential.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from veritas_core.code_versions import model_token
from veritas_core.envs.camera import PinholeCamera
from veritas_core.hashing import content_hash
from veritas_core.images import decode_png
from veritas_core.perception.detector import ColorDetector
from veritas_core.perception.grounding import ground_instruction
from veritas_core.verifiers.base import (
    Scores,
    VerifierBase,
    VerifierContext,
    forecast_positions,
    project,
    register_verifier,
)
from veritas_core.verifiers.learned import save_learned_file

PER_OBJECT = 14
GLOBAL = 10
EMPTY_OPENING = 0.06  # proprioceptive opening under which closed jaws hold nothing
HOLD_RADIUS = 0.1  # the held source's detection lies within this share of the image side of the gripper's pixel
ACTION_SCALE = np.array([20.0, 20.0, 20.0, 4.0, 4.0, 4.0, 1.0])  # per-step deltas (<= 5 cm, 0.25 rad) to unit range
OBJECT_PLANE_Z = 0.012  # where a detected object's centre is assumed to lie when back-projected (on the table)
OPEN = 0.5
METRIC_TAU_M = 0.03  # how fast credit for carrying falls off away from the trace, metres
REACH_SCALE_M = 0.10  # reaching earns exp(-distance / this), as the oracle's potential does


def _rotate(xy: np.ndarray, yaw) -> np.ndarray:
    """World-frame xy vectors (..., 2) into the gripper's frame (rotated by -yaw: x along its palm, y along the
    axis its jaws close on)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def on_table(camera, detection) -> tuple[np.ndarray, float, np.ndarray]:
    """(xy on the table, principal-axis angle on the table, thin-end direction on the table (zeros if none)) of a
    detection, by back-projecting its centre and a point along its axis onto the object plane."""
    centre = np.asarray(detection.center, dtype=float)
    at = camera.backproject_to_plane(centre, OBJECT_PLANE_Z)[:2]
    axis = np.array([np.cos(detection.axis_angle), np.sin(detection.axis_angle)])
    along = camera.backproject_to_plane(centre + 5.0 * axis, OBJECT_PLANE_Z)[:2] - at
    angle = float(np.arctan2(along[1], along[0]))
    thin = np.zeros(2)
    if detection.thin_end is not None:
        tip = camera.backproject_to_plane(centre + 5.0 * np.asarray(detection.thin_end), OBJECT_PLANE_Z)[:2] - at
        thin = tip / max(float(np.linalg.norm(tip)), 1e-9)
    return at, angle, thin


def object_features(detection, state: np.ndarray, ee_px: np.ndarray, camera, size: float) -> np.ndarray:
    """(PER_OBJECT,): visible; image position relative to the gripper's pixel and absolute; box size and apparent
    size; on the table, the position relative to the gripper in its own frame and the principal axis and thin end
    relative to its jaws (what decides whether closing them grasps it); zeros when not visible."""
    if detection is None or not detection.visible:
        return np.zeros(PER_OBJECT)
    u, v = detection.center
    u0, v0, u1, v1 = detection.box
    at, angle, thin = on_table(camera, detection)
    yaw = state[5]
    rel = _rotate(at - state[:2], yaw) * 10
    e = detection.elongation
    thin_g = _rotate(thin, yaw)
    return np.array([1.0, (u - ee_px[0]) / size, (v - ee_px[1]) / size, u / size, v / size, (u1 - u0) / size,
                     (v1 - v0) / size, np.sqrt(max(detection.area_px, 0.0)) / size, rel[0], rel[1],
                     np.cos(2 * (angle - yaw)) * e, np.sin(2 * (angle - yaw)) * e, thin_g[0], thin_g[1]])  # fmt: skip


def global_features(state: np.ndarray, ee_px: np.ndarray, size: float) -> np.ndarray:
    """(GLOBAL,): proprioception (position scaled to about unit range, yaw as cos/sin of 2 yaw, tilt, opening)
    and the gripper's pixel."""
    x, y, z, roll, pitch, yaw, opening = state
    return np.array([x * 5, y * 5, z * 10, roll, pitch, np.cos(2 * yaw), np.sin(2 * yaw), opening,
                     ee_px[0] / size, ee_px[1] / size])  # fmt: skip


def action_features(chunks: np.ndarray, k: int, state: np.ndarray, source_xy: np.ndarray | None) -> np.ndarray:
    """(N, k * 13): the first k actions (scaled), the hand's running translation, and the source (on the table,
    detected now) relative to the hand after each action in the hand's frame then, with the hand's height: where
    the jaws will be around the object when they close."""
    prefix = np.asarray(chunks, dtype=float)[:, :k]
    if prefix.shape[1] < k:  # a shorter chunk: hold the last action's gripper, no further motion
        pad = np.repeat(prefix[:, -1:], k - prefix.shape[1], axis=1)
        pad[..., :6] = 0.0
        prefix = np.concatenate([prefix, pad], axis=1)
    scaled = prefix * ACTION_SCALE
    moved = np.cumsum(np.clip(prefix[..., :3], -0.05, 0.05), axis=1)  # (N, k, 3)
    yaw = state[5] + np.cumsum(np.clip(prefix[..., 5], -0.25, 0.25), axis=1)  # (N, k)
    hand = state[:3] + moved
    if source_xy is None:
        around = np.zeros((len(prefix), k, 3))
    else:
        around = np.concatenate([_rotate(source_xy - hand[..., :2], yaw) * 10, hand[..., 2:3] * 10], axis=-1)
    n = len(prefix)
    return np.concatenate([scaled.reshape(n, -1), (moved * 10).reshape(n, -1), around.reshape(n, -1)], axis=1)


def scene_features(state: np.ndarray, ee_px: np.ndarray, detections: dict, source: str, target: str,
                   camera, size: float) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
    """(scene features, the source's table position or None) for one frame."""
    src = detections.get(source)
    x = np.concatenate([global_features(state, ee_px, size),
                        object_features(src, state, ee_px, camera, size),
                        object_features(detections.get(target), state, ee_px, camera, size)])  # fmt: skip
    source_xy = on_table(camera, src)[0] if src is not None and src.visible else None
    return x, source_xy


def feature_dim(k: int) -> int:
    return GLOBAL + 2 * PER_OBJECT + 13 * k


def holds(state_after: np.ndarray, command: float, source_px, ee_px: np.ndarray, size: float) -> bool:
    """The non-privileged hold label: jaws commanded closed yet held open by something, and the source's
    detection at the gripper (so it is the source they hold, not a distractor)."""
    if command >= OPEN or state_after[6] < EMPTY_OPENING or source_px is None:
        return False
    return bool(np.hypot(*(np.asarray(source_px) - ee_px)) < HOLD_RADIUS * size)


def placed(source, target, held: bool, command: float) -> bool:
    """The non-privileged placed label (the offline judge's rule, per step): released, and the source's centre
    inside the target's box widened by half the source's own box (a source resting on a raised target, a cube on
    a cube, shows above the target's box)."""
    if held or command < OPEN or source is None or target is None or not (source.visible and target.visible):
        return False
    u0, v0, u1, v1 = target.box
    su0, sv0, su1, sv1 = source.box
    mu, mv = 0.5 * (su1 - su0), 0.5 * (sv1 - sv0)
    u, v = source.center
    return bool(u0 - mu <= u <= u1 + mu and v0 - mv <= v <= v1 + mv)


# --- the model ------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ForesightSettings:
    k: int = 4  # steps ahead: the execution horizon it will judge
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    hidden: int = 256
    weight_decay: float = 1e-4
    seed: int = 0


@dataclass
class Samples:
    """Training arrays: features x (M, D) and what was seen k steps later."""

    x: np.ndarray
    hold: np.ndarray  # (M,) 0/1
    placed: np.ndarray  # (M,) 0/1
    moved: np.ndarray  # (M, 2) source displacement in the image, image-side units
    moved_known: np.ndarray  # (M,) 0/1: the source was seen both times

    def __len__(self) -> int:
        return len(self.x)

    @classmethod
    def concat(cls, parts: list[Samples]) -> Samples:
        if not parts:
            return cls(np.zeros((0, 0)), np.zeros(0), np.zeros(0), np.zeros((0, 2)), np.zeros(0))
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("x", "hold", "placed", "moved",
                                                                              "moved_known")))  # fmt: skip


class ForesightModel:
    """MLP over standardised (scene, actions) features -> (hold logit, placed logit, source displacement)."""

    OUTPUTS = 4

    def __init__(self, inputs: int, hidden: int, mean: np.ndarray, std: np.ndarray) -> None:
        import torch
        import torch.nn as nn

        self.inputs, self.hidden = inputs, hidden
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        self.net = nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, self.OUTPUTS))  # fmt: skip
        self._torch = torch

    def predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((N,) P(hold), (N,) P(placed), (N, 2) source displacement in image-side units)."""
        with self._torch.no_grad():
            z = self._torch.as_tensor((np.asarray(x, np.float32) - self.mean) / self.std)
            out = self.net(z).numpy()
        sigmoid = 1.0 / (1.0 + np.exp(-out[:, :2]))
        return sigmoid[:, 0], sigmoid[:, 1], out[:, 2:4]

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "mean": self.mean, "std": self.std, "inputs": self.inputs,
                "hidden": self.hidden}  # fmt: skip

    @classmethod
    def from_state_dict(cls, payload: dict) -> ForesightModel:
        model = cls(payload["inputs"], payload["hidden"], payload["mean"], payload["std"])
        model.net.load_state_dict(payload["net"])
        return model


def train_foresight(samples: Samples, settings: ForesightSettings = ForesightSettings()) -> tuple[ForesightModel, dict]:
    """Fit the model on `samples`: binary cross-entropy on hold and placed, Huber on the source's motion."""
    import torch

    if len(samples) == 0:
        raise ValueError("foresight needs at least one training sample (episodes with more than k steps)")
    torch.manual_seed(settings.seed)
    x = np.asarray(samples.x, np.float32)
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-3
    model = ForesightModel(x.shape[1], settings.hidden, mean, std)
    X = torch.as_tensor((x - mean) / std)
    H, P, M, K = (torch.as_tensor(np.asarray(a, np.float32))
                  for a in (samples.hold, samples.placed, samples.moved, samples.moved_known))  # fmt: skip
    opt = torch.optim.AdamW(model.net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    rng = np.random.default_rng(settings.seed)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    losses = {}
    for step in range(settings.steps):
        for group in opt.param_groups:  # cosine decay: the last steps refine instead of bouncing
            group["lr"] = settings.lr * 0.5 * (1 + np.cos(np.pi * step / settings.steps))
        idx = torch.as_tensor(rng.integers(0, len(x), min(settings.batch_size, len(x))))
        out = model.net(X[idx])
        hold_loss, placed_loss = bce(out[:, 0], H[idx]), bce(out[:, 1], P[idx])
        err = torch.nn.functional.smooth_l1_loss(out[:, 2:4] * 10, M[idx] * 10, reduction="none").sum(-1)
        move_loss = (err * K[idx]).sum() / K[idx].sum().clamp(min=1.0)
        loss = hold_loss + placed_loss + move_loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses = {"hold_bce": float(hold_loss.detach()), "placed_bce": float(placed_loss.detach()),
                  "move_huber": float(move_loss.detach())}  # fmt: skip
    return model, losses


# --- training data from the episode store ----------------------------------------------------------------------------


def episode_samples(steps: list[dict], camera, source: str, target: str, k: int, detector, size: float) -> Samples:
    """Samples for every step t of one episode (ordered rows) with t + k logged: the executed actions
    t .. t+k-1 are the "candidate", the frame and proprioception at t + k the outcome."""
    frames = [decode_png(r["frame_png"]) for r in steps]
    detections = [detector.detect(f, (source, target)) for f in frames]
    states = [np.asarray(r["state"], dtype=float) for r in steps]
    actions = np.array([r["action"] for r in steps], dtype=float)
    ee_px = [project(camera, s[:3]) for s in states]
    xs, hold, put, moved, known = [], [], [], [], []
    for t in range(len(steps) - k):
        scene, source_xy = scene_features(states[t], ee_px[t], detections[t], source, target, camera, size)
        xs.append(np.concatenate([scene, action_features(actions[None, t : t + k], k, states[t], source_xy)[0]]))
        now, later = detections[t][source], detections[t + k][source]
        command = actions[t + k - 1, 6]
        held = holds(states[t + k], command, np.array(later.center) if later.visible else None, ee_px[t + k], size)
        hold.append(float(held))
        put.append(float(placed(later, detections[t + k][target], held, command)))
        seen = now.visible and later.visible
        moved.append((np.array(later.center) - np.array(now.center)) / size if seen else np.zeros(2))
        known.append(float(seen))
    dim = feature_dim(k)
    return Samples(np.array(xs).reshape(-1, dim), np.array(hold), np.array(put), np.array(moved).reshape(-1, 2),
                   np.array(known))  # fmt: skip


def roles_of(episode: dict) -> tuple[str, str]:
    """(source, target) names: the plan's roles when the episode has a plan, else the instruction's grounding."""
    if episode.get("plan_json"):
        plan = json.loads(episode["plan_json"])
        roles = {o["role"]: o["name"] for o in plan.get("objects", [])}
        if "source" in roles and "target" in roles:
            return roles["source"], roles["target"]
    grounded = ground_instruction(episode["instruction"])
    return grounded.source, grounded.target


def store_samples(store, episode_ids: list[str], camera, k: int, version: int | None = None,
                  detector=None) -> Samples:  # fmt: skip
    """Training samples from whole store episodes (their logged frames and proprioception)."""
    detector = detector or ColorDetector()
    rows = {r["episode_id"]: r for r in store.episodes(version, frames=False).to_pylist()}
    steps = store.steps(list(episode_ids), version, columns=["state", "action", "frame_png"]).to_pylist()
    by_episode: dict[str, list[dict]] = {}
    for row in steps:
        by_episode.setdefault(row["episode_id"], []).append(row)
    size = float(max(camera.width, camera.height))
    parts = [episode_samples(ordered, camera, *roles_of(rows[episode_id]), k, detector, size)
             for episode_id, ordered in by_episode.items()]  # fmt: skip
    return Samples.concat(parts)


def fit_from_store(store, episode_ids: list[str], camera, root: Path,
                   settings: ForesightSettings = ForesightSettings(), version: int | None = None) -> Path:  # fmt: skip
    """Train on the given store episodes; `<root>/learned/foresight-<id>.pt` (reused when it exists). Named by
    the episodes, the settings, the camera and the code, not the store's path or version: the same episodes are
    the same data wherever the store lives."""
    ids = sorted(episode_ids)
    model_id = content_hash({"episodes": ids, "settings": asdict(settings), "camera": camera.to_dict(),
                             "code": model_token("foresight")})  # fmt: skip
    path = Path(root) / "learned" / f"foresight-{model_id}.pt"
    if path.is_file():
        return path
    samples = store_samples(store, ids, camera, settings.k, version)
    model, losses = train_foresight(samples, settings)
    meta = {"model_id": model_id, "episodes": len(ids), "samples": len(samples),
            "hold_rate": float(samples.hold.mean()), "placed_rate": float(samples.placed.mean()),
            "settings": asdict(settings), "losses": losses, "store_version": version}  # fmt: skip
    return save_learned_file(path, {"model": model.state_dict(), "camera": camera.to_dict(), "k": settings.k}, meta)


def load_foresight(path: str | Path):
    import torch

    payload = torch.load(str(path), weights_only=False)
    return ForesightModel.from_state_dict(payload["model"]), PinholeCamera.from_dict(payload["camera"]), \
        int(payload["k"]), payload["meta"]  # fmt: skip


# --- the verifier ----------------------------------------------------------------------------------------------------


def polyline_progress(points: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((N,) arc-length fraction of the closest point of `polyline` (K, 2) to each point (N, 2), (N,) distance)."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    length = np.sqrt((ab**2).sum(-1))
    total = max(float(length.sum()), 1e-9)
    t = np.clip(((points[:, None, :] - a) * ab).sum(-1) / np.maximum(length**2, 1e-12), 0.0, 1.0)  # (N, S)
    closest = a + t[..., None] * ab
    dist = np.sqrt(((points[:, None, :] - closest) ** 2).sum(-1))
    s = dist.argmin(axis=1)
    rows = np.arange(len(points))
    before = np.concatenate([[0.0], np.cumsum(length)])[s]
    return (before + t[rows, s] * length[s]) / total, dist[rows, s]


@register_verifier("foresight")
class ForesightVerifier(VerifierBase):
    needs_plan = True
    learned = True

    @classmethod
    def fit(cls, store, episode_ids: list[str], root, *, camera, k: int, steps: int, seed: int = 0) -> Path:
        return fit_from_store(store, episode_ids, camera, Path(root), ForesightSettings(k=k, steps=steps, seed=seed))

    def __init__(self, model: str | None = None, tau: float = 10.0, release: str = "both", detector=None) -> None:
        if not model:
            raise ValueError("the foresight verifier needs model=<path to a foresight-*.pt file> (trained on the "
                             "episode store: veritas_core/verifiers/foresight.py)")  # fmt: skip
        if tau <= 0:
            raise ValueError(f"foresight: tau must be > 0, got {tau}")

        self.model, self.model_camera, self.k, self.meta = load_foresight(model)
        if release not in ("position", "head", "both"):
            raise ValueError(f"foresight: release must be 'position', 'head' or 'both', got {release!r}")
        self.tau, self.release = float(tau), release
        self.detector = detector or ColorDetector()

    def reset(self, instruction, first_frame, plan, camera, state) -> None:
        if plan is None or camera is None or first_frame is None:
            raise ValueError("the foresight verifier needs a plan, the first frame and the verifier camera")
        if (camera.width, camera.height) != (self.model_camera.width, self.model_camera.height):
            raise ValueError(
                f"the foresight model was trained on {self.model_camera.width}x{self.model_camera.height}"
                f" frames, this camera is {camera.width}x{camera.height}: retrain it for this camera"
            )
        self.camera, self.plan = camera, plan
        self.size = float(max(camera.width, camera.height))
        source, target = plan.object("source"), plan.object("target")
        if source is None or target is None:
            raise ValueError("the foresight verifier needs a plan that names the source and the target")
        self.source, self.target = source.name, target.name
        self.target_box = np.array(target.box, dtype=float)
        first = self.detector.detect(first_frame, (self.source, self.target))
        start = first[self.source]
        self.source_start = np.array(start.center if start.visible else source.center, dtype=float)
        waypoints = plan.trace.waypoints
        uv = plan.trace.uv
        events = [w.gripper for w in waypoints]
        g = next((i for i, e in enumerate(events) if e == "close"), None)
        if g is None:
            g = int(np.argmin(np.linalg.norm(uv - self.source_start, axis=1)))
        p = next((i for i, e in enumerate(events) if e == "open" and i > g), len(waypoints) - 1)
        self.grasp_uv, self.carry = uv[g], uv[g : max(p, g + 1) + 1]
        if len(self.carry) < 2:
            self.carry = np.vstack([uv[g], uv[-1]])
        self.grasp_height = waypoints[g].height_m
        # With heights (the offline planner's, the oracle's, a VLM's on the extended prompt) the carry and the
        # grasp are judged in 3D, on the hand's forecast, which is accurate to about a millimetre per step.
        carry_heights = [w.height_m for w in waypoints[g : max(p, g + 1) + 1]]
        self.carry_3d = None
        if all(h is not None for h in carry_heights) and len(carry_heights) == len(self.carry):
            self.carry_3d = np.stack([camera.backproject_to_plane(np.asarray(q), h)
                                      for q, h in zip(self.carry, carry_heights, strict=True)])  # fmt: skip
        self.source_angle = on_table(camera, start)[1] if start.visible and start.elongation > 0.5 else None
        self.last = first

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        chunks = np.asarray(chunks, dtype=float)
        n = len(chunks)
        ee_px = project(self.camera, context.ee_pos)
        detections = self.detector.detect(context.rgb, (self.source, self.target)) if context.rgb is not None \
            else self.last  # fmt: skip
        self.last = detections
        scene, source_xy = scene_features(context.state, ee_px, detections, self.source, self.target, self.camera,
                                          self.size)  # fmt: skip
        x = np.concatenate([np.repeat(scene[None], n, axis=0),
                            action_features(chunks, self.k, context.state, source_xy)], axis=1)  # fmt: skip
        p_hold, p_placed, moved = self.model.predict(x)
        now = detections[self.source]
        source_now = np.array(now.center, dtype=float) if now.visible else self.source_start
        source_next = source_now + moved * self.size  # (N, 2)
        # the forecast hand after the judged prefix
        positions = forecast_positions(context.ee_pos, chunks[:, : self.k])
        hand = positions[:, -1]
        hand_px = project(self.camera, hand)
        if self.carry_3d is not None:  # held: the source goes where the hand goes
            progress, off_trace = polyline_progress(hand, self.carry_3d)
            held = 2.0 + 3.0 * progress * np.exp(-off_trace / METRIC_TAU_M)
        else:
            progress, off_trace = polyline_progress(source_next, self.carry)
            held = 2.0 + 3.0 * progress * np.exp(-off_trace / self.tau)
        released_open = chunks[:, min(self.k, chunks.shape[1]) - 1, 6] >= OPEN
        clear = np.clip((hand[:, 2] - 0.06) / 0.04, 0.0, 1.0) * released_open
        grasp_px = self.grasp_uv + (source_now - self.source_start)  # the grasp point moves with the source
        if self.grasp_height is not None:
            grasp = self.camera.backproject_to_plane(grasp_px, self.grasp_height)
            reach = 1.5 * np.exp(-np.linalg.norm(hand - grasp, axis=1) / REACH_SCALE_M)
        else:
            reach = 1.5 * np.exp(-np.linalg.norm(hand_px - grasp_px, axis=1) / self.tau)
        if self.source_angle is not None:  # the jaws turned to the axis of an elongated object (as the expert grasps)
            yaw = context.state[5] + np.clip(chunks[:, : self.k, 5], -0.25, 0.25).sum(axis=1)
            align = 0.5 * (1.0 + np.cos(2.0 * (yaw - self.source_angle)))
            reach = reach * (0.7 + 0.3 * align)
        u0, v0, u1, v1 = self.target_box
        inside = ((source_next[:, 0] >= u0) & (source_next[:, 0] <= u1)
                  & (source_next[:, 1] >= v0) & (source_next[:, 1] <= v1)).astype(float)  # fmt: skip
        if self.release == "position":
            p_placed = (1.0 - p_hold) * inside
        elif self.release == "both":
            p_placed = p_placed * inside
        # the three outcomes as one distribution (two independent heads: scaled when they claim more than 1)
        total = np.maximum(p_hold + p_placed, 1.0)
        w_hold, w_placed = p_hold / total, p_placed / total
        scores = w_hold * held + w_placed * (5.5 + 0.5 * clear) + (1.0 - w_hold - w_placed) * reach
        details = {"p_hold": np.round(p_hold, 4).tolist(), "p_placed": np.round(p_placed, 4).tolist(),
                   "source_px": np.round(source_next, 2).tolist()}  # fmt: skip
        return Scores(scores, details)
