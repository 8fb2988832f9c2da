"""A learned value baseline (V-GPS style): a language-conditioned Q(s, a) trained offline with IQL on store
episodes, whose only reward is the episode's success label.

V-GPS (Nakamoto et al., 2024) re-ranks a generalist policy's sampled actions with a Q-function learned offline
(Cal-QL / IQL) and takes the argmax, or samples from softmax(Q / beta). Here:
- state s = proprioception (7) + the feature encoder's environment state (the hashed instruction and the
  grounded source / target features computed from the camera frame): the same inputs the embedded policy reads,
  so the Q-function is conditioned on the instruction exactly as the policy is;
- action a = one 7-d control action (the first action of a candidate chunk);
- reward 1 on the last step of a successful episode, 0 elsewhere; discount `gamma`;
- IQL (Kostrikov et al., 2022): V(s) by expectile regression (tau) onto min(Q1, Q2) of a target network, Q by
  TD onto r + gamma V(s'); no policy extraction is needed, the generator proposes the actions.
`train_iql` fits it from arrays (tested on a toy problem with a known answer); `fit_from_store` builds the
arrays from store episodes and writes the model file the `vgps` verifier loads.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from veritas_core.atomic_io import atomic_write_bytes
from veritas_core.code_versions import model_token
from veritas_core.data.lerobot_io import read_episodes
from veritas_core.envs.camera import PinholeCamera
from veritas_core.hashing import content_hash
from veritas_core.images import decode_png


@dataclass(frozen=True)
class IQLSettings:
    steps: int = 3000
    batch_size: int = 256
    lr: float = 3e-4
    gamma: float = 0.98
    expectile: float = 0.7
    hidden: int = 256
    polyak: float = 0.005
    seed: int = 0


def _mlp(inputs: int, hidden: int):
    import torch.nn as nn

    return nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, 1))  # fmt: skip


class QModel:
    """Two Q heads and V over standardised inputs; `q(s, a)` is min(Q1, Q2)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int, mean: np.ndarray, std: np.ndarray):
        import torch

        self.state_dim, self.action_dim, self.hidden = state_dim, action_dim, hidden
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        self.q1, self.q2 = _mlp(state_dim + action_dim, hidden), _mlp(state_dim + action_dim, hidden)
        self.v = _mlp(state_dim, hidden)
        self._torch = torch

    def inputs(self, s: np.ndarray, a: np.ndarray):
        x = (np.concatenate([s, a], axis=-1) - self.mean) / self.std
        return self._torch.as_tensor(x, dtype=self._torch.float32)

    def q(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        with self._torch.no_grad():
            x = self.inputs(s, a)
            return self._torch.minimum(self.q1(x), self.q2(x)).squeeze(-1).numpy()

    def state_dict(self) -> dict:
        return {"q1": self.q1.state_dict(), "q2": self.q2.state_dict(), "v": self.v.state_dict(),
                "mean": self.mean, "std": self.std, "state_dim": self.state_dim, "action_dim": self.action_dim,
                "hidden": self.hidden}  # fmt: skip

    @classmethod
    def from_state_dict(cls, payload: dict) -> QModel:
        model = cls(payload["state_dim"], payload["action_dim"], payload["hidden"], payload["mean"], payload["std"])
        for name in ("q1", "q2", "v"):
            getattr(model, name).load_state_dict(payload[name])
        return model


def train_iql(s, a, r, s_next, done, settings: IQLSettings = IQLSettings()) -> tuple[QModel, dict]:
    """IQL on transitions (arrays of equal length). Returns the model and the final losses."""
    import copy

    import torch

    torch.manual_seed(settings.seed)
    s, a, r, s_next, done = (np.asarray(x, np.float32) for x in (s, a, r, s_next, done))
    if not (len(s) == len(a) == len(r) == len(s_next) == len(done)) or len(s) == 0:
        raise ValueError("train_iql needs the same, non-zero number of s, a, r, s', done")
    both = np.concatenate([s, a], axis=1)
    mean, std = both.mean(axis=0), both.std(axis=0) + 1e-3
    model = QModel(s.shape[1], a.shape[1], settings.hidden, mean, std)
    target1, target2 = copy.deepcopy(model.q1), copy.deepcopy(model.q2)
    params = [*model.q1.parameters(), *model.q2.parameters()]
    q_opt = torch.optim.Adam(params, lr=settings.lr)
    v_opt = torch.optim.Adam(model.v.parameters(), lr=settings.lr)
    t = lambda x: torch.as_tensor(x)  # noqa: E731
    S, A, R, S2, D = t(s), t(a), t(r), t(s_next), t(done)
    mean_s, std_s = t(mean[: s.shape[1]]), t(std[: s.shape[1]])
    mean_all, std_all = t(mean), t(std)
    rng = np.random.default_rng(settings.seed)
    losses = {}
    for _ in range(settings.steps):
        idx = t(rng.integers(0, len(s), min(settings.batch_size, len(s))))
        x = (torch.cat([S[idx], A[idx]], 1) - mean_all) / std_all
        xs, xs2 = (S[idx] - mean_s) / std_s, (S2[idx] - mean_s) / std_s
        with torch.no_grad():
            q_target = torch.minimum(target1(x), target2(x))
            v_next = model.v(xs2)
        diff = q_target - model.v(xs)
        weight = torch.where(diff > 0, settings.expectile, 1 - settings.expectile)
        v_loss = (weight * diff.pow(2)).mean()
        v_opt.zero_grad()
        v_loss.backward()
        v_opt.step()
        backup = R[idx, None] + settings.gamma * (1 - D[idx, None]) * v_next
        q_loss = (model.q1(x) - backup).pow(2).mean() + (model.q2(x) - backup).pow(2).mean()
        q_opt.zero_grad()
        q_loss.backward()
        q_opt.step()
        with torch.no_grad():
            for net, tgt in ((model.q1, target1), (model.q2, target2)):
                for p, p_t in zip(net.parameters(), tgt.parameters(), strict=True):
                    p_t.mul_(1 - settings.polyak).add_(settings.polyak * p)
        losses = {"v_loss": float(v_loss), "q_loss": float(q_loss)}
    return model, losses


def store_transitions(store, episode_ids: list[str], encoder, version: int | None = None):
    """(s, a, r, s', done, successes) from whole store episodes: reward 1 on a success's last step."""
    rows = store.episodes(version, frames=False).to_pylist()
    episodes = {r["episode_id"]: r for r in rows if r["episode_id"] in episode_ids}
    steps = store.steps(list(episode_ids), version, columns=["state", "action", "frame_png"]).to_pylist()
    by_episode: dict[str, list[dict]] = {}
    for row in steps:
        by_episode.setdefault(row["episode_id"], []).append(row)
    s, a, r, s2, d = [], [], [], [], []
    for episode_id, rows in by_episode.items():
        ep = episodes[episode_id]
        feats = [np.concatenate([row["state"], encoder.environment_state(decode_png(row["frame_png"]),
                                 ep["instruction"], np.asarray(row["state"][:3]))]) for row in rows]  # fmt: skip
        for k, row in enumerate(rows):
            last = k == len(rows) - 1
            s.append(feats[k])
            a.append(row["action"])
            r.append(1.0 if last and ep["success"] else 0.0)
            s2.append(feats[k] if last else feats[k + 1])
            d.append(1.0 if last else 0.0)
    return (np.array(s), np.array(a), np.array(r), np.array(s2), np.array(d),
            sum(bool(episodes[e]["success"]) for e in by_episode))  # fmt: skip


def fit_from_store(store, episode_ids: list[str], encoder, root: Path, settings: IQLSettings = IQLSettings(),
                   version: int | None = None) -> Path:  # fmt: skip
    """Train on the given store episodes and write `<root>/learned/vgps-<id>.pt` (reused when it exists)."""
    ids = sorted(episode_ids)
    # Not the store version: episodes are immutable, so the same ids are the same data at any later version.
    model_id = content_hash({"store": str(store.root), "episodes": ids,
                             "iql": asdict(settings), "encoder": encoder.to_dict(),
                             "code": model_token("vgps")})  # fmt: skip
    path = Path(root) / "learned" / f"vgps-{model_id}.pt"
    if path.is_file():
        return path
    s, a, r, s2, d, successes = store_transitions(store, ids, encoder, version)
    model, losses = train_iql(s, a, r, s2, d, settings)
    meta = {"model_id": model_id, "episodes": len(ids), "successes": successes, "transitions": len(s),
            "store": str(store.root), "store_version": version, "iql": asdict(settings), "losses": losses}  # fmt: skip
    return save_learned(path, {"model": model.state_dict()}, encoder, meta)


def save_learned(path: Path, payload: dict, encoder, meta: dict) -> Path:
    """A learned verifier's file (atomic), with its encoder and a JSON sidecar of `meta`."""
    return save_learned_file(path, {**payload, "encoder": encoder.to_dict()}, meta)


def save_learned_file(path: Path, payload: dict, meta: dict) -> Path:
    """`payload` plus `meta` as one torch file (atomic), and `meta` as a JSON sidecar beside it."""
    import io

    import torch

    buffer = io.BytesIO()
    torch.save({**payload, "meta": meta}, buffer)
    atomic_write_bytes(path, buffer.getvalue())
    atomic_write_bytes(path.with_suffix(".json"), json.dumps(meta, indent=2, default=str).encode())
    return path


def load_model(path: str | Path):
    """(QModel, FeatureEncoder, meta) from a file written by `fit_from_store`."""
    import torch

    payload = torch.load(str(path), weights_only=False)
    return QModel.from_state_dict(payload["model"]), _encoder(payload["encoder"]), payload["meta"]


# --- RoboMonkey-style action scorer ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScorerSettings:
    steps: int = 3000
    batch_size: int = 256
    lr: float = 3e-4
    hidden: int = 256
    max_noise: float = 1.0  # perturbation scale, in units of each action dimension's standard deviation
    seed: int = 0


class ActionScorer:
    """R(s, a): higher when `a` is closer to what the demonstrations did in `s` (RoboMonkey's reward model,
    trained Bradley-Terry on synthetic pairs ranked by distance to the dataset action)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: int, mean: np.ndarray, std: np.ndarray):
        import torch

        self.state_dim, self.action_dim, self.hidden = state_dim, action_dim, hidden
        self.mean, self.std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
        self.net = _mlp(state_dim + action_dim, hidden)
        self._torch = torch

    def score(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        with self._torch.no_grad():
            x = (np.concatenate([s, a], axis=-1) - self.mean) / self.std
            return self.net(self._torch.as_tensor(x, dtype=self._torch.float32)).squeeze(-1).numpy()

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "mean": self.mean, "std": self.std, "state_dim": self.state_dim,
                "action_dim": self.action_dim, "hidden": self.hidden}  # fmt: skip

    @classmethod
    def from_state_dict(cls, payload: dict) -> ActionScorer:
        scorer = cls(payload["state_dim"], payload["action_dim"], payload["hidden"], payload["mean"], payload["std"])
        scorer.net.load_state_dict(payload["net"])
        return scorer


def train_action_scorer(s, a, settings: ScorerSettings = ScorerSettings()) -> tuple[ActionScorer, dict]:
    """Pairs (a + e1, a + e2) of perturbations of each dataset action, the closer one preferred; loss
    -log sigmoid(R(s, closer) - R(s, farther))."""
    import torch

    torch.manual_seed(settings.seed)
    s, a = np.asarray(s, np.float32), np.asarray(a, np.float32)
    both = np.concatenate([s, a], axis=1)
    mean, std = both.mean(axis=0), both.std(axis=0) + 1e-3
    scorer = ActionScorer(s.shape[1], a.shape[1], settings.hidden, mean, std)
    opt = torch.optim.Adam(scorer.net.parameters(), lr=settings.lr)
    S, A = torch.as_tensor(s), torch.as_tensor(a)
    a_std = torch.as_tensor(std[s.shape[1] :])
    mean_t, std_t = torch.as_tensor(mean), torch.as_tensor(std)
    generator = torch.Generator().manual_seed(settings.seed)
    loss = torch.tensor(0.0)
    for _ in range(settings.steps):
        idx = torch.randint(0, len(s), (min(settings.batch_size, len(s)),), generator=generator)
        scale = settings.max_noise * torch.rand(len(idx), 2, 1, generator=generator)
        noise = torch.randn(len(idx), 2, a.shape[1], generator=generator) * scale * a_std
        pair = A[idx, None, :] + noise  # (B, 2, A)
        dist = (noise / a_std).norm(dim=-1)  # (B, 2)
        x = (torch.cat([S[idx, None, :].expand(-1, 2, -1), pair], dim=-1) - mean_t) / std_t
        r = scorer.net(x).squeeze(-1)  # (B, 2)
        closer_first = (dist[:, 0] < dist[:, 1]).float()
        margin = (r[:, 0] - r[:, 1]) * (2 * closer_first - 1)
        loss = torch.nn.functional.softplus(-margin).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return scorer, {"loss": float(loss)}


def fit_scorer_from_dataset(dataset: Path, encoder, root: Path, settings: ScorerSettings = ScorerSettings()) -> Path:
    """Train on a LeRobot dataset's (state + environment state, action) frames; `<root>/learned/robomonkey-<id>.pt`.
    `encoder` is the one that computed the dataset's environment states, saved so the verifier computes the same."""
    dataset = Path(dataset).resolve()
    model_id = content_hash({"dataset": dataset.name, "settings": asdict(settings), "encoder": encoder.to_dict(),
                             "code": model_token("robomonkey")})  # fmt: skip
    path = Path(root) / "learned" / f"robomonkey-{model_id}.pt"
    if path.is_file():
        return path
    episodes = read_episodes(dataset)
    s = np.concatenate([np.concatenate([e.states, e.env_states], axis=1) for e in episodes])
    a = np.concatenate([e.actions for e in episodes])
    scorer, losses = train_action_scorer(s, a, settings)
    meta = {"model_id": model_id, "dataset": str(dataset), "frames": len(s), "episodes": len(episodes),
            "settings": asdict(settings), "losses": losses}  # fmt: skip
    return save_learned(path, {"scorer": scorer.state_dict()}, encoder, meta)


def load_scorer(path: str | Path):
    """(ActionScorer, FeatureEncoder, meta) from a file written by `fit_scorer_from_dataset`."""
    import torch

    payload = torch.load(str(path), weights_only=False)
    return ActionScorer.from_state_dict(payload["scorer"]), _encoder(payload["encoder"]), payload["meta"]


def _encoder(payload: dict):
    from veritas_core.generators.features import FeatureEncoder  # lazily: a cycle (generators -> config -> verifiers)

    return FeatureEncoder(camera=PinholeCamera.from_dict(payload["camera"]), instruction_dim=payload["instruction_dim"],
                          kind=payload.get("kind", "grounded"))  # fmt: skip
