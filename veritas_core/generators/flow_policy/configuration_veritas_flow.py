"""Configuration of the `veritas_flow` policy (see modeling_veritas_flow.py for the model)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig


@PreTrainedConfig.register_subclass("veritas_flow")
@dataclass
class VeritasFlowConfig(PreTrainedConfig):
    """A flow-matching MLP over action chunks, conditioned on one frame of state and environment state.

    Args:
        chunk_size: actions predicted per sample (H).
        n_action_steps: actions `select_action` runs from a chunk before sampling again.
        hidden_dim, num_layers: the velocity MLP.
        num_inference_steps: Euler steps from noise (t=0) to an action chunk (t=1).
        noise_draws_per_sample: (noise, time) pairs drawn per loaded training sample. LeRobot's per-sample reads
            (about 2 ms each on this machine) set the pace of lerobot-train, not this model's update; several
            flow-matching draws per loaded sample use the data more fully at the same reading cost.
        input_clip: normalised inputs are clipped to +-input_clip, so an out-of-range observation cannot blow up
            the velocity field.
        scene_tokens, scene_slots, slot_dim, vocab_size, embed_dim: with scene_tokens > 0 the environment state is
            the scene encoder's (generators/features.py, kind "scene"): scene_tokens word ids of the instruction,
            then scene_slots object slots of slot_dim features. The instruction then queries the slots by
            attention for the object to move and the place to put it (grounding learned from data, not given);
            0 keeps the flat MLP over the grounded features.
        image_keypoints, image_channels: with image_keypoints > 0 the policy reads the camera frame (one image
            feature) through PixelConditioner: a small convolutional encoder trained from scratch, modulated by the
            instruction, ending in image_keypoints spatial soft-argmax points and two instruction-queried heat maps
            (where the object to move and the place to put it are); the environment state is then the
            instruction's scene_tokens word ids and the hand's pixel (generators/features.py, kind "pixels").
            16 channels, not 32: at 32 the convolutions, not LeRobot's reads, set the pace (3.5 steps/s at batch
            32 here).
        grounding_loss_weight, grounding_labels_path: training only. Scene input: a cross-entropy on the slot
            attention toward the source and target slots of each training frame's instruction, from the
            pretraining dataset's task labels (`meta/veritas_grounding.json`, {instruction: [source slot, target
            slot]}); an instruction without a label (or no file) trains the flow alone. Pixel input: a Huber loss
            in pixels between the heat maps' positions and where the detector saw the named objects in each
            demonstration frame (`meta/veritas_grounding_px.npy`, by frame index).
        image_shift_px: training only, pixel input: each training frame is translated by a whole number of pixels
            drawn from [-image_shift_px, image_shift_px] on each axis (edges repeated), and the hand's pixel and
            the grounding labels move with it, so every offset between hand and object the frame shows stays
            true. A fixed camera sees each layout's objects at one place only; the shift makes the encoder find
            them by what they look like rather than where the demonstrations put them (DrQ's augmentation). 0:
            the frames as rendered. Inference never shifts.
        ema_decay: training only. With 0 < ema_decay < 1 the weights saved are an exponential moving average
            of the trained ones, updated after every optimiser step (Polyak averaging) and started from the
            weights training began from: a fine-tune's parent keeps a share ema_decay ** steps of the result
            (0.999 over 2000 steps: 13.5%), so the average is also a pull toward the parent. 0: the weights as
            trained at the last step.
    """

    n_obs_steps: int = 1
    chunk_size: int = 8
    n_action_steps: int = 8
    hidden_dim: int = 512
    num_layers: int = 3
    num_inference_steps: int = 10
    noise_draws_per_sample: int = 8
    input_clip: float = 8.0
    scene_tokens: int = 0
    scene_slots: int = 0
    slot_dim: int = 0
    vocab_size: int = 256
    embed_dim: int = 64
    image_keypoints: int = 0
    image_channels: int = 16
    grounding_loss_weight: float = 1.0
    grounding_labels_path: str | None = None
    image_shift_px: int = 0
    ema_decay: float = 0.0

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MEAN_STD,
            # The encoder's features are already unit-scaled; a MEAN_STD on a feature that never varied in the
            # demos (a slot always visible) would divide by ~0 at the first frame where it does.
            "ENV": NormalizationMode.IDENTITY,
            # frames arrive in [0, 1]; the encoder's first layers learn their own scale
            "VISUAL": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 1e-6
    scheduler_warmup_steps: int = 200

    def __post_init__(self):
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(f"veritas_flow conditions on one frame: n_obs_steps must be 1, got {self.n_obs_steps}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"n_action_steps ({self.n_action_steps}) must be in [1, chunk_size={self.chunk_size}]")
        for name in ("hidden_dim", "num_layers", "num_inference_steps", "noise_draws_per_sample"):
            if getattr(self, name) < 1:
                raise ValueError(f"veritas_flow {name} must be >= 1, got {getattr(self, name)}")
        if self.image_keypoints and (self.scene_tokens < 1 or self.image_channels < 1):
            raise ValueError(f"veritas_flow pixel input needs scene_tokens >= 1 and image_channels >= 1, got "
                             f"{self.scene_tokens}, {self.image_channels}")  # fmt: skip
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"veritas_flow ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.image_shift_px < 0:
            raise ValueError(f"veritas_flow image_shift_px must be >= 0, got {self.image_shift_px}")
        if (
            self.scene_tokens
            and not self.image_keypoints
            and (self.scene_slots < 1 or self.slot_dim < 2 or self.embed_dim < 1)
        ):
            raise ValueError(
                f"veritas_flow scene input needs scene_slots >= 1, slot_dim >= 2 and embed_dim >= 1, got "
                f"{self.scene_slots}, {self.slot_dim}, {self.embed_dim}"
            )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name="cosine", num_warmup_steps=self.scheduler_warmup_steps)

    def validate_features(self) -> None:
        if self.image_keypoints and len(self.image_features) != 1:
            raise ValueError(f"veritas_flow with image_keypoints reads one camera, got {len(self.image_features)}")
        if self.image_features and not self.image_keypoints:
            raise ValueError("veritas_flow without image_keypoints takes state vectors only; set image_keypoints or "
                             "encode images into observation.environment_state")  # fmt: skip
        if self.robot_state_feature is None and self.env_state_feature is None:
            raise ValueError("veritas_flow needs observation.state and/or observation.environment_state")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
