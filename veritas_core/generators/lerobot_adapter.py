"""A Generator over any LeRobot `PreTrainedPolicy` checkpoint on disk (diffusion, SmolVLA, pi0, ...).

N chunks come from one batched call: the preprocessed observation is tiled N times along the batch and
`predict_action_chunk` draws an independent noise sample per row (../shared/FACTS.md). The instruction is passed as
`task`, which language policies (SmolVLA, pi0) tokenize in their preprocessor. For LeRobot's diffusion policy
and the embedded `veritas_flow` the initial noise is drawn here, from the seed and scaled by `noise_scale` (the
diversity knob): with DDIM or Euler sampling the chunks are then a deterministic function of (observation, seed).
Other policies are seeded through
torch's RNG inside a forked RNG scope, so sampling never disturbs the caller's random state.

Checkpoints load from safetensors only; a missing or unreadable file is a `CheckpointError` naming it. A policy
trained by plain `lerobot-train` on a dataset this project exported (ACT, diffusion, a VLA) has no encoder file of
ours beside it: `find_encoder` follows the dataset root its train_config.json records to the spec the export
carries. The adapter is inference-only: no pretrained checkpoint's weights depend on it.
"""

from __future__ import annotations

import contextlib
import io
import json
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch

from veritas_core.dataset_format import OBS_ENV_STATE, OBS_STATE, PolicyLayout, feature_problems
from veritas_core.envs.base import Observation
from veritas_core.envs.camera import PinholeCamera
from veritas_core.generators.base import ChunkBatch, check_finite
from veritas_core.generators.features import ENCODER_FILE, VERSION, FeatureEncoder

REQUIRED_FILES = ("config.json", "model.safetensors")


# Where a dataset carries the encoder spec (and the export's lineage file, which has held it since exports began).
DATASET_ENCODER_FILES = (f"meta/{ENCODER_FILE}", ("veritas_export.json", "encoder"))

# Policy types whose sampler is a deterministic function of an initial noise given as `noise=`.
NOISE_DRIVEN = ("diffusion", "veritas_flow")


class CheckpointError(FileNotFoundError):
    """A checkpoint folder that cannot be loaded; the message names the file."""


def check_checkpoint(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"checkpoint folder not found: {path}")
    for name in REQUIRED_FILES:
        if not (path / name).is_file():
            raise CheckpointError(f"checkpoint {path} has no {name}")
    try:
        from safetensors import safe_open

        with safe_open(str(path / "model.safetensors"), framework="pt") as handle:
            handle.keys()
    except Exception as exc:
        raise CheckpointError(f"{path / 'model.safetensors'} is not a readable safetensors file: {exc}") from None
    return path


_QUIET_LOAD = threading.Lock()


def find_encoder(checkpoint: Path) -> tuple[FeatureEncoder | None, list[str]]:
    """The encoder a checkpoint reads, and where it was looked for: beside the checkpoint (ours, every fine-tune
    of ours), else in the dataset it was trained on, which lerobot-train records as dataset.root in the
    checkpoint's train_config.json. None where neither has one (a policy that reads raw observations only)."""
    checkpoint = Path(checkpoint)
    looked = [str(checkpoint / ENCODER_FILE)]
    if (checkpoint / ENCODER_FILE).is_file():
        return FeatureEncoder.load(checkpoint), looked
    train_config = checkpoint / "train_config.json"
    looked.append(str(train_config))
    try:
        root = json.loads(train_config.read_text())["dataset"]["root"]
    except (OSError, ValueError, KeyError, TypeError):
        return None, looked
    if not root:  # a hub dataset: nothing of ours to find
        return None, looked
    for entry in DATASET_ENCODER_FILES:
        relative, key = entry if isinstance(entry, tuple) else (entry, None)
        path = Path(root) / relative
        looked.append(str(path))
        if not path.is_file():
            continue
        payload = json.loads(path.read_text())
        payload = payload.get(key) if key else payload
        if payload is not None:
            return encoder_from_spec(payload, path), looked
    return None, looked


def encoder_from_spec(payload: dict, source: Path) -> FeatureEncoder:
    """A FeatureEncoder from its saved dict (`FeatureEncoder.to_dict`), checked for the version this code reads."""
    if payload.get("version") != VERSION or "camera" not in payload:
        raise CheckpointError(f"{source} holds a feature encoder of version {payload.get('version')}; this code "
                              f"reads version {VERSION}: export the dataset again")  # fmt: skip
    return FeatureEncoder(camera=PinholeCamera.from_dict(payload["camera"]), instruction_dim=payload["instruction_dim"],
                          kind=payload.get("kind", "grounded"))  # fmt: skip


def check_features(
    checkpoint: Path,
    config,
    encoder: FeatureEncoder | None,
    layout: PolicyLayout | None = None,
) -> None:
    """A policy trained on other inputs or outputs than this suite gives (another robot's state, another
    encoder's scene features, extra sensors) fails here, at load, naming the feature: not at its first forward
    pass deep inside torch, an hour into a flywheel."""

    def shape(feature) -> tuple:
        return tuple(int(d) for d in feature.shape)

    action = config.action_feature
    layout = layout or PolicyLayout()
    problems = feature_problems({k: shape(f) for k, f in config.input_features.items()},
                                shape(action) if action else None, state_dim=len(layout.state),
                                action_dim=len(layout.action), image_keys=tuple(config.image_features),
                                image_size=layout.image_size,
                                env_state_dim=encoder.dim if encoder is not None else None,
                                size_key="generator.features.image_size",
                                state_key="generator.features.state")  # fmt: skip
    if problems:
        raise CheckpointError(f"the checkpoint {checkpoint} ({config.type}) was trained on other features: "
                              + "; ".join(problems))  # fmt: skip


class LeRobotGenerator:
    """Samples action chunks from a LeRobot checkpoint (a `pretrained_model` folder)."""

    def __init__(
        self,
        checkpoint: str | Path,
        *,
        device: str = "cpu",
        noise_scale: float = 1.0,
        layout: PolicyLayout | None = None,
    ) -> None:
        """`layout`: how a policy trained elsewhere reads the suite (generator.features); None: as it records."""
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        import veritas_core.generators.flow_policy  # noqa: F401  registers the embedded policy type with LeRobot

        self.checkpoint = check_checkpoint(checkpoint)
        if noise_scale <= 0:
            raise ValueError(f"noise_scale must be > 0, got {noise_scale}")
        try:
            config = PreTrainedConfig.from_pretrained(self.checkpoint)
        except Exception as exc:
            raise CheckpointError(f"could not read the LeRobot config of {self.checkpoint}: {exc}") from exc
        self.encoder, looked = find_encoder(self.checkpoint)
        if OBS_ENV_STATE in config.input_features and self.encoder is None:
            raise CheckpointError(
                f"{self.checkpoint} takes {OBS_ENV_STATE} but no veritas_encoder.json says how to compute it "
                f"(looked at: {'; '.join(looked)}): train it on a dataset this project exported, or copy the "
                "veritas_encoder.json of the checkpoint that collected that dataset beside it"
            )
        self.layout = layout or PolicyLayout()
        if OBS_ENV_STATE in config.input_features and not self.layout.identity:
            raise CheckpointError(
                f"{self.checkpoint} reads {OBS_ENV_STATE}, computed by this project's encoder from "
                "the suite as it records: generator.features maps only a camera-and-state policy"
            )
        # before the weights: their error names no feature
        check_features(self.checkpoint, config, self.encoder, self.layout)
        try:
            config.device = device
            # LeRobot prints "Loading weights from local directory" on every load (every rollout worker): stdout
            # must stay clean for `--json` output, and the line says nothing a user can act on. redirect_stdout
            # swaps the process-wide sys.stdout, so loads in two threads at once could restore each other's
            # buffer and leave stdout swallowed for good (a --json flywheel printed nothing): one at a time.
            with _QUIET_LOAD, contextlib.redirect_stdout(io.StringIO()):
                self.policy = get_policy_class(config.type).from_pretrained(self.checkpoint, config=config)
            self.preprocessor, self.postprocessor = make_pre_post_processors(
                config, pretrained_path=str(self.checkpoint)
            )
        except Exception as exc:
            raise CheckpointError(f"could not load the LeRobot checkpoint {self.checkpoint}: {exc}") from exc
        self.policy.eval()
        self.config = config
        self.noise_scale = noise_scale
        self.encode_once = True
        self.chunk_length = int(getattr(config, "n_action_steps", None) or config.chunk_size)
        self.n_obs_steps = int(getattr(config, "n_obs_steps", 1))
        self._history: deque[dict[str, torch.Tensor]] = deque(maxlen=self.n_obs_steps)

    @property
    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.policy.parameters())

    def reset(self) -> None:
        self._history.clear()
        self.policy.reset()

    def _frame(self, observation: Observation, instruction: str) -> dict:
        """One unbatched frame in LeRobot's keys, from the env observation."""
        state = self.layout.policy_state(observation.state)
        frame: dict = {OBS_STATE: torch.as_tensor(state, dtype=torch.float32), "task": instruction}
        features = self.config.input_features
        if OBS_ENV_STATE in features:
            env_state = self.encoder.environment_state(observation.rgb, instruction, observation.ee_pos)
            frame[OBS_ENV_STATE] = torch.as_tensor(env_state)
        for key in self.config.image_features:
            if observation.rgb is None:
                raise ValueError(f"{self.checkpoint} needs camera images ({key}): create the env with render=True")
            rgb = self.layout.policy_frame(observation.rgb)
            frame[key] = torch.as_tensor(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
        return frame

    def _observed(self, frame: dict) -> dict:
        """One preprocessed observation (batch 1), with diffusion's observation history."""
        batch = self.preprocessor(frame)
        if self.config.type == "diffusion":
            # Diffusion reads (B, n_obs_steps, D): keep a short history, padded with the first frame at an
            # episode's start, as its own select_action does.
            current = {k: batch[k] for k in (OBS_STATE, OBS_ENV_STATE, *self.config.image_features) if k in batch}
            if not self._history:
                self._history.extend([current] * self.n_obs_steps)
            else:
                self._history.append(current)
            for key in current:
                batch[key] = torch.stack([h[key] for h in self._history], dim=1)
        return batch

    @staticmethod
    def _tile(batch: dict, n: int) -> dict:
        tiled = {}
        for key, value in batch.items():
            if isinstance(value, torch.Tensor) and value.ndim >= 1 and value.shape[0] == 1:
                tiled[key] = value.expand(n, *value.shape[1:]).contiguous()
            elif isinstance(value, list) and len(value) == 1:
                tiled[key] = value * n
            else:
                tiled[key] = value
        return tiled

    def _encodes_once(self) -> bool:
        """Whether a diffusion call encodes its observation once for the N candidates (`encode_once`, on by
        default; off, the N tiles go through LeRobot's own call, as the equality test and the benchmark compare)."""
        model = getattr(self.policy, "diffusion", None)
        lerobot_has_the_parts = hasattr(model, "_prepare_global_conditioning") and hasattr(model, "conditional_sample")
        return self.encode_once and self.config.type == "diffusion" and lerobot_has_the_parts

    def _diffusion_chunks(self, observed: dict, noise: torch.Tensor) -> torch.Tensor:
        """LeRobot diffusion's generate_actions for N noises of one observation, its observation encoded once: the N
        tiles of a decision are the same frame, and the ResNet over each was most of an N-sample call (N = 8 cost
        2.7x N = 1 tiled). The vision encoder is deterministic in eval mode (centre crop, group norm), so the chunks
        equal the tiled call's (tested)."""
        from lerobot.utils.constants import OBS_IMAGES

        batch = dict(observed)
        if self.config.image_features:
            batch[OBS_IMAGES] = torch.stack([batch[key] for key in self.config.image_features], dim=-4)
        model = self.policy.diffusion
        condition = model._prepare_global_conditioning(batch)  # (1, global_cond_dim)
        n = noise.shape[0]
        actions = model.conditional_sample(n, global_cond=condition.expand(n, -1), noise=noise)
        start = self.n_obs_steps - 1
        return actions[:, start : start + int(self.config.n_action_steps)]

    def sample(self, observation: Observation, instruction: str, n: int, seed: int | None = None) -> ChunkBatch:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        start = time.perf_counter()
        observed = self._observed(self._frame(observation, instruction))
        rng = torch.Generator()
        # Unseeded calls draw fresh entropy for this generator only; torch.seed() would reseed the caller's global RNG.
        if seed is None:
            rng.seed()
        else:
            rng.manual_seed(int(seed))
        with torch.no_grad():
            if self.config.type in NOISE_DRIVEN:
                # The initial noise alone decides these samplers' output: seeding it seeds the sample, scaling
                # it is the diversity knob.
                action_dim = self.config.action_feature.shape[0]
                length = getattr(self.config, "horizon", None) or self.config.chunk_size
                # Row by row: torch's CPU sampler orders its draws by tensor size, so one (n, L, A) draw would
                # give row 0 a different noise for each n; per row, row 0 of N samples is the single sample.
                noise = torch.stack([torch.randn((length, action_dim), generator=rng) for _ in range(n)])
                noise = noise * self.noise_scale
                if self._encodes_once():
                    chunks = self._diffusion_chunks(observed, noise)
                else:
                    chunks = self.policy.predict_action_chunk(self._tile(observed, n), noise=noise)
            else:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=rng)))
                    chunks = self.policy.predict_action_chunk(self._tile(observed, n))
            actions = self.postprocessor(chunks)
        actions = check_finite(np.asarray(actions.detach().cpu().numpy(), dtype=np.float64))
        actions = self.layout.suite_action(actions)  # the policy's component order -> the robot's
        return ChunkBatch(actions=actions[:, : self.chunk_length], seconds=time.perf_counter() - start)
