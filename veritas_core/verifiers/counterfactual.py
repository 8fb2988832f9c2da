"""`counterfactual`: a student that ranks the N candidates of a decision by the outcome the privileged lookahead
measured for every one of them, reading only camera-derived detections, proprioception and the candidate's
actions (foresight's inputs, plus the grasp group below). LEARNED, trained on SIMULATOR LABELS (`sim_labels`),
never privileged at run time: it reads no simulator state when it scores.

Why: foresight learns from its own logs, so it has a label only for the candidate that was executed; an audited
episode (`verifier.audit`) logs the lookahead's stage potential of all N candidates of every decision
(envs/tabletop/potential.py), the counterfactual outcomes of the ones not run. A team with a simulator of its
cell gets those labels for free on collection layouts; the student answers whether these inputs can tell the
candidates apart at all (its efficiency), and how much foresight's own-log labels lose against the same inputs.

The model is an ensemble of small MLPs (each on a bootstrap of whole episodes, its own seed), trained per decision
with a pairwise logistic loss on the candidates the lookahead orders (weighted by the potential gap) plus a
centred regression of the potentials, so a score is in potential units. What the ensemble adds is the selection
rule (`rule`), because best-of-N over-optimises a verifier's errors as N grows (Gao et al. 2023; Coste et al.
2023 for reward-model ensembles):
- `argmax`: the ensemble mean;
- `lcb`: mean minus `spread` times the members' standard deviation (Coste et al.'s uncertainty-weighted form);
- `worst`: the lowest member's score (their worst-case form);
- `conservative` (default): keep the policy's own sample (candidate 0) unless a candidate's advantage over it,
  per member, has a lower bound (mean - `spread` * std) above `margin`: more candidates then give more chances to
  find a sure improvement, not more chances to pick an over-rated one.

The grasp group (item 2 of the steering issue; `inputs` selects groups for the audit's ablations): where in the
judged prefix the jaws are first commanded closed, where the detected source is then relative to the jaws (in the
jaws' frame, metres), the hand's height there, and the source's extent across and along the jaws (its box
back-projected onto the table). Depth is not among them: the store logs RGB frames only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from veritas_core.code_versions import model_token
from veritas_core.envs.camera import PinholeCamera
from veritas_core.hashing import content_hash
from veritas_core.images import decode_png
from veritas_core.perception.detector import ColorDetector
from veritas_core.perception.grounding import ground_instruction
from veritas_core.verifiers.base import Scores, VerifierBase, VerifierContext, project, register_verifier
from veritas_core.verifiers.foresight import (
    GLOBAL,
    OPEN,
    PER_OBJECT,
    _rotate,
    action_features,
    feature_dim,
    on_table,
    roles_of,
    scene_features,
)
from veritas_core.verifiers.learned import save_learned_file

GRASP = 7
RULES = ("argmax", "lcb", "worst", "conservative")
# input groups the audit ablates: column ranges of the feature vector (see `feature_groups`)
INPUT_SETS = {"full": (), "foresight": ("grasp",), "no_shape": ("shape",), "no_jaws": ("jaws", "grasp")}


def grasp_features(chunks: np.ndarray, k: int, state: np.ndarray, detection, camera) -> np.ndarray:
    """(N, GRASP): [closes in the prefix, step of the first close / k, source relative to the jaws then (2, jaws'
    frame, x10), hand height then (x10), source extent across and along the jaws then (x10)]; zeros where the
    jaws stay open in the prefix or the source is not seen."""
    prefix = np.asarray(chunks, dtype=float)[:, :k]
    n, steps = prefix.shape[:2]
    out = np.zeros((n, GRASP))
    if detection is None or not detection.visible or steps == 0:
        return out
    closing = prefix[..., 6] < OPEN
    first = np.where(closing.any(axis=1), closing.argmax(axis=1), -1)
    rows = np.flatnonzero(first >= 0)
    if not len(rows):
        return out
    hand = state[:3] + np.cumsum(np.clip(prefix[..., :3], -0.05, 0.05), axis=1)  # (N, k, 3)
    yaw = state[5] + np.cumsum(np.clip(prefix[..., 5], -0.25, 0.25), axis=1)  # (N, k)
    at, _, _ = on_table(camera, detection)
    u0, v0, u1, v1 = detection.box
    corners = np.array([camera.backproject_to_plane(np.array(c, float), 0.012)[:2]
                        for c in ((u0, v0), (u1, v0), (u1, v1), (u0, v1))])  # fmt: skip
    step = first[rows]
    where, turn = hand[rows, step], yaw[rows, step]
    rel = _rotate(at - where[:, :2], turn)
    extent = np.abs(_rotate(corners[None] - at, turn[:, None])).max(axis=1)  # (R, 2): along the palm, across jaws
    out[rows] = np.column_stack([np.ones(len(rows)), (step + 1) / steps, rel * 10, where[:, 2] * 10,
                                 extent[:, 1] * 10, extent[:, 0] * 10])  # fmt: skip
    return out


def feature_groups(k: int) -> dict[str, np.ndarray]:
    """Column indices of the named input groups in a feature vector of `features`."""
    shape_cols = [5, 6, 7, 10, 11, 12, 13]  # box size, apparent size, principal axis and thin end, per object
    shape = [GLOBAL + o * PER_OBJECT + c for o in (0, 1) for c in shape_cols]
    base = feature_dim(k)
    jaws = list(range(base - 3 * k, base))  # the source around the hand after each action
    return {"shape": np.array(shape), "jaws": np.array(jaws), "grasp": np.arange(base, base + GRASP)}


def features(state: np.ndarray, rgb_detections: dict, chunks: np.ndarray, k: int, source: str, target: str,
             camera, size: float) -> np.ndarray:  # fmt: skip
    """(N, feature_dim(k) + GRASP): foresight's scene and action features, then the grasp group."""
    ee_px = project(camera, np.asarray(state[:3], dtype=float))
    scene, source_xy = scene_features(state, ee_px, rgb_detections, source, target, camera, size)
    n = len(chunks)
    return np.concatenate([np.repeat(scene[None], n, axis=0), action_features(chunks, k, state, source_xy),
                           grasp_features(chunks, k, state, rgb_detections.get(source), camera)], axis=1)  # fmt: skip


# --- the model ------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CounterfactualSettings:
    k: int = 4  # steps of each candidate judged: the execution horizon
    members: int = 5
    steps: int = 2000
    decisions_per_batch: int = 64
    lr: float = 1e-3
    hidden: int = 256
    weight_decay: float = 1e-4
    regression_weight: float = 0.3
    inputs: str = "full"
    seed: int = 0


@dataclass
class Decisions:
    """Training arrays: per decision, its N candidates' features (M, N, D), lookahead potentials (M, N), a mask of
    the candidates that exist (decisions with fewer are padded), and the episode each decision came from."""

    x: np.ndarray
    potential: np.ndarray
    mask: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return len(self.x)


class Ensemble:
    """`members` MLPs over standardised features; `predict(x)` -> (members, N) scores in potential units."""

    def __init__(self, inputs: int, hidden: int, members: int, mean: np.ndarray, std: np.ndarray,
                 drop: np.ndarray) -> None:  # fmt: skip
        import torch
        import torch.nn as nn

        self.inputs, self.hidden, self.members = inputs, hidden, members
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        self.keep = np.ones(inputs, np.float32)
        self.keep[np.asarray(drop, dtype=int)] = 0.0  # ablated input groups read as constant zeros
        self.nets = [nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                   nn.Linear(hidden, 1)) for _ in range(members)]  # fmt: skip
        self._torch = torch

    def standardise(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, np.float32) - self.mean) / self.std) * self.keep

    def predict(self, x: np.ndarray) -> np.ndarray:
        with self._torch.no_grad():
            z = self._torch.as_tensor(self.standardise(x))
            return np.stack([net(z).squeeze(-1).numpy() for net in self.nets]).astype(float)

    def state_dict(self) -> dict:
        return {"nets": [net.state_dict() for net in self.nets], "mean": self.mean, "std": self.std,
                "keep": self.keep, "inputs": self.inputs, "hidden": self.hidden, "members": self.members}  # fmt: skip

    @classmethod
    def from_state_dict(cls, payload: dict) -> Ensemble:
        model = cls(payload["inputs"], payload["hidden"], payload["members"], payload["mean"], payload["std"],
                    np.flatnonzero(np.asarray(payload["keep"]) == 0))  # fmt: skip
        for net, state in zip(model.nets, payload["nets"], strict=True):
            net.load_state_dict(state)
        return model


def ranking_loss(u, potential, mask, regression_weight: float):
    """Per decision: pairwise logistic loss on candidate pairs the lookahead orders (weight: the potential gap,
    capped at 1), plus the squared error of the centred scores against the centred potentials."""
    import torch

    gap = potential[:, :, None] - potential[:, None, :]  # (B, N, N): i better than j when > 0
    pair = (gap > 1e-3) & mask[:, :, None] & mask[:, None, :]
    weight = gap.clamp(max=1.0) * pair
    margin = u[:, :, None] - u[:, None, :]
    pairwise = (torch.nn.functional.softplus(-margin * 4.0) * weight).sum() / weight.sum().clamp(min=1e-6)
    count = mask.sum(1, keepdim=True).clamp(min=1)
    centred_u = u - (u * mask).sum(1, keepdim=True) / count
    centred_p = potential - (potential * mask).sum(1, keepdim=True) / count
    regression = (((centred_u - centred_p) ** 2) * mask).sum() / mask.sum().clamp(min=1)
    return pairwise + regression_weight * regression, pairwise, regression


def train_counterfactual(data: Decisions, settings: CounterfactualSettings = CounterfactualSettings(),
                         dim_groups: dict | None = None) -> tuple[Ensemble, dict]:  # fmt: skip
    """Fit the ensemble: each member on a bootstrap of whole episodes, its own initialisation and batches."""
    import torch

    if len(data) == 0:
        raise ValueError("counterfactual needs audited decisions (episodes run with verifier.audit on)")
    if settings.inputs not in INPUT_SETS:
        raise ValueError(f"counterfactual: inputs must be one of {', '.join(INPUT_SETS)}, got {settings.inputs!r}")
    groups = dim_groups or feature_groups(settings.k)
    drop = np.concatenate([groups[g] for g in INPUT_SETS[settings.inputs]] or [np.zeros(0, int)]).astype(int)
    flat = data.x[data.mask]
    mean, std = flat.mean(axis=0), flat.std(axis=0) + 1e-3
    torch.manual_seed(settings.seed)
    model = Ensemble(data.x.shape[-1], settings.hidden, settings.members, mean, std, drop)
    X = torch.as_tensor(model.standardise(data.x))
    P = torch.as_tensor(np.asarray(data.potential, np.float32))
    M = torch.as_tensor(data.mask)
    episodes = np.unique(data.episode)
    losses = []
    for m, net in enumerate(model.nets):
        rng = np.random.default_rng([settings.seed, m])
        chosen = rng.choice(episodes, len(episodes), replace=True) if settings.members > 1 else episodes
        counts = {e: c for e, c in zip(*np.unique(chosen, return_counts=True), strict=True)}
        weights = np.array([counts.get(e, 0) for e in data.episode], dtype=float)
        weights = weights / weights.sum()
        opt = torch.optim.AdamW(net.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
        for step in range(settings.steps):
            for group in opt.param_groups:
                group["lr"] = settings.lr * 0.5 * (1 + np.cos(np.pi * step / settings.steps))
            idx = torch.as_tensor(rng.choice(len(data), settings.decisions_per_batch, p=weights))
            u = net(X[idx]).squeeze(-1)
            loss, pairwise, regression = ranking_loss(u, P[idx], M[idx], settings.regression_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
        losses.append({"pairwise": float(pairwise.detach()), "regression": float(regression.detach())})
    return model, {"members": losses}


# --- training data from audited store episodes ------------------------------------------------------------------


def _finite_potentials(values) -> np.ndarray:
    """A candidate that could not run (-inf) ranks below every one that did."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    return np.where(ok, v, (v[ok].min() if ok.any() else 0.0) - 1.0)


def store_decisions(store, episode_ids: list[str], camera, k: int, version: int | None = None,
                    detector=None) -> Decisions:  # fmt: skip
    """Every audited decision of the given episodes (the ones whose steps carry the lookahead's potentials);
    episodes without them (not audited) contribute nothing."""
    detector = detector or ColorDetector()
    rows = {r["episode_id"]: r for r in store.episodes(version, frames=False).to_pylist()}
    steps = store.steps(list(episode_ids), version, columns=["state", "frame_png", "candidates", "oracle"])
    size = float(max(camera.width, camera.height))
    xs, potentials, owners = [], [], []
    roles: dict[str, tuple[str, str]] = {}
    for row in steps.to_pylist():
        if row["candidates"] is None or not row["oracle"]:
            continue
        episode_id = row["episode_id"]
        if episode_id not in roles:
            roles[episode_id] = roles_of(rows[episode_id])
        source, target = roles[episode_id]
        n = len(row["candidates"])
        chunks = np.asarray(row["candidates"], dtype=float).reshape(n, -1, 7)
        detections = detector.detect(decode_png(row["frame_png"]), (source, target))
        xs.append(features(np.asarray(row["state"], dtype=float), detections, chunks, k, source, target, camera,
                           size))  # fmt: skip
        potentials.append(_finite_potentials(row["oracle"]))
        owners.append(episode_id)
    if not xs:
        return Decisions(np.zeros((0, 1, feature_dim(k) + GRASP)), np.zeros((0, 1)), np.zeros((0, 1), bool),
                         np.zeros(0, dtype=object))  # fmt: skip
    width = max(len(p) for p in potentials)
    x = np.zeros((len(xs), width, xs[0].shape[1]))
    potential = np.zeros((len(xs), width))
    mask = np.zeros((len(xs), width), dtype=bool)
    for i, (f, p) in enumerate(zip(xs, potentials, strict=True)):
        x[i, : len(p)], potential[i, : len(p)], mask[i, : len(p)] = f, p, True
    return Decisions(x, potential, mask, np.array(owners, dtype=object))


def fit_from_store(store, episode_ids: list[str], camera, root: Path,
                   settings: CounterfactualSettings = CounterfactualSettings(),
                   version: int | None = None) -> Path:  # fmt: skip
    """Train on the audited decisions of the given episodes; `<root>/learned/counterfactual-<id>.pt` (reused when
    it exists). Named by the episodes, settings, camera and code, not by where the store lives."""
    ids = sorted(episode_ids)
    model_id = content_hash({"episodes": ids, "settings": asdict(settings), "camera": camera.to_dict(),
                             "code": model_token("counterfactual")})  # fmt: skip
    path = Path(root) / "learned" / f"counterfactual-{model_id}.pt"
    if path.is_file():
        return path
    data = store_decisions(store, ids, camera, settings.k, version)
    if len(data) == 0:
        raise ValueError(
            f"none of the {len(ids)} episodes carries the lookahead's potentials: the counterfactual "
            "verifier trains on audited episodes (verifier.audit, or a condition with audit=true)"
        )
    model, losses = train_counterfactual(data, settings)
    meta = {"model_id": model_id, "episodes": len(set(data.episode)), "decisions": len(data),
            "candidates": int(data.mask.sum()), "settings": asdict(settings), "losses": losses,
            "store_version": version, "labels": "simulator (the privileged lookahead's potentials)"}  # fmt: skip
    return save_learned_file(path, {"model": model.state_dict(), "camera": camera.to_dict(), "k": settings.k}, meta)


def load_counterfactual(path: str | Path):
    import torch

    payload = torch.load(str(path), weights_only=False)
    return (Ensemble.from_state_dict(payload["model"]), PinholeCamera.from_dict(payload["camera"]), int(payload["k"]),
            payload["meta"])  # fmt: skip


# --- selection rules ---------------------------------------------------------------------------------------------


def select_scores(members: np.ndarray, rule: str, spread: float, margin: float) -> np.ndarray:
    """(N,) scores from the members' (M, N) scores under `rule` (module docstring); argmax of the result, ties to
    the lowest index, is the choice."""
    if rule == "argmax":
        return members.mean(axis=0)
    if rule == "lcb":
        return members.mean(axis=0) - spread * members.std(axis=0)
    if rule == "worst":
        return members.min(axis=0)
    if rule == "conservative":
        advantage = members - members[:, :1]  # each member's advantage over the policy's own sample
        bound = advantage.mean(axis=0) - spread * advantage.std(axis=0)
        bound[0] = margin  # candidate 0 wins (ties go to it) unless some candidate's bound clears the margin
        return bound
    raise ValueError(f"counterfactual: rule must be one of {', '.join(RULES)}, got {rule!r}")


@register_verifier("counterfactual")
class CounterfactualVerifier(VerifierBase):
    learned = True
    sim_labels = True

    @classmethod
    def fit(cls, store, episode_ids: list[str], root, *, camera, k: int, steps: int, seed: int = 0,
            inputs: str = "full") -> Path:  # fmt: skip
        return fit_from_store(store, episode_ids, camera, Path(root),
                              CounterfactualSettings(k=k, steps=steps, seed=seed, inputs=inputs))  # fmt: skip

    def __init__(self, model: str | None = None, rule: str = "conservative", spread: float = 1.0,
                 margin: float = 0.05, detector=None) -> None:  # fmt: skip
        if not model:
            raise ValueError("the counterfactual verifier needs model=<path to a counterfactual-*.pt file> (trained "
                             "on audited store episodes: veritas_core/verifiers/counterfactual.py)")  # fmt: skip
        if rule not in RULES:
            raise ValueError(f"counterfactual: rule must be one of {', '.join(RULES)}, got {rule!r}")
        if spread < 0 or margin < 0:
            raise ValueError(f"counterfactual: spread and margin must be >= 0, got {spread} and {margin}")

        self.model, self.model_camera, self.k, self.meta = load_counterfactual(model)
        self.rule, self.spread, self.margin = rule, float(spread), float(margin)
        self.detector = detector or ColorDetector()

    def reset(self, instruction, first_frame, plan, camera, state) -> None:
        if camera is None or first_frame is None:
            raise ValueError("the counterfactual verifier needs the first frame and the verifier camera")
        if (camera.width, camera.height) != (self.model_camera.width, self.model_camera.height):
            raise ValueError(f"the counterfactual model was trained on {self.model_camera.width}x"
                             f"{self.model_camera.height} frames, this camera is {camera.width}x{camera.height}: "
                             "retrain it for this camera")  # fmt: skip
        grounded = ground_instruction(instruction)  # raises GroundingError (a ValueError) naming the instruction
        self.source, self.target = grounded.source, grounded.target
        self.camera, self.size = camera, float(max(camera.width, camera.height))
        self.last = self.detector.detect(first_frame, (self.source, self.target))

    def score(self, context: VerifierContext, chunks: np.ndarray) -> Scores:
        chunks = np.asarray(chunks, dtype=float)
        if context.rgb is not None:
            self.last = self.detector.detect(context.rgb, (self.source, self.target))
        x = features(context.state, self.last, chunks, self.k, self.source, self.target, self.camera, self.size)
        members = self.model.predict(x)
        scores = select_scores(members, self.rule, self.spread, self.margin)
        details = {"mean": np.round(members.mean(axis=0), 4).tolist(),
                   "spread": np.round(members.std(axis=0), 4).tolist()}  # fmt: skip
        return Scores(scores, details)
