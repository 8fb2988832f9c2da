"""`veritas_flow`: conditional flow matching over action chunks with an MLP velocity field.

Training (rectified flow, as pi0's action expert): for a normalised chunk a (H x A), noise z ~ N(0, I) and time
t ~ U(0, 1), the model sees x_t = (1 - t) z + t a and regresses the velocity a - z. Sampling integrates
dx/dt = v(x, t | obs) from x_0 = noise to t = 1 with Euler steps, so the initial noise alone decides the sample:
a seeded noise gives a reproducible chunk, and scaling it (the generator's noise_scale) is the diversity knob.

With the scene encoder's input (config.scene_tokens > 0) the condition comes from `SceneConditioner`: the
instruction's word embeddings are pooled into a text vector, which makes two queries (what to move, where to put
it) that attend over the object slots; the attended slots' features join the proprioception. Which slot an
instruction means is learned from the corpus, as a generalist must, instead of read off a lexicon.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from torch import Tensor, nn

from veritas_core.generators.flow_policy.configuration_veritas_flow import VeritasFlowConfig


class SceneConditioner(nn.Module):
    """(state, scene environment state) -> condition vector, by instruction-to-slot attention.

    The scene vector is [word ids (scene_tokens, 0 = padding) | slots (scene_slots x slot_dim)], each slot
    starting with its visible flag (generators/features.py). Grounding in two steps, each an attention: a role
    query (what to move, where to put it) picks words of the instruction after one self-attention layer over the
    words (so "the carrot" before "on the towel" can tell the source from the target), and the picked words'
    vectors pick slots. The first version pooled the words into one bag before querying the slots: after 9000
    steps it attended to the wrong object about half the time and solved 0 of 30 corpus episodes."""

    def __init__(self, config: VeritasFlowConfig, state_dim: int) -> None:
        super().__init__()
        d = config.embed_dim
        self.tokens, self.slots, self.slot_dim = config.scene_tokens, config.scene_slots, config.slot_dim
        self.vocab = config.vocab_size
        self.words = nn.Embedding(config.vocab_size, d, padding_idx=0)
        self.positions = nn.Embedding(config.scene_tokens, d)
        heads = 4 if d % 4 == 0 else 1
        self.context = nn.TransformerEncoderLayer(d, heads, dim_feedforward=2 * d, dropout=0.0, batch_first=True)
        self.roles = nn.Parameter(torch.randn(2, d) / d**0.5)  # the object to move, the place it goes
        self.keys = nn.Sequential(nn.Linear(self.slot_dim, d), nn.GELU(), nn.Linear(d, d))
        self.dim = state_dim + d + 2 * (d + self.slot_dim)

    def attention(self, scene: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(text vector (B, d), slot logits per role (B, 2, S), slots (B, S, slot_dim), slot keys (B, S, d))."""
        b, d = scene.shape[0], self.words.embedding_dim
        ids = scene[:, : self.tokens].round().long().clamp(0, self.vocab - 1)
        slots = scene[:, self.tokens : self.tokens + self.slots * self.slot_dim].reshape(b, self.slots, -1)
        pad = ids == 0
        pad_all = pad.all(-1, keepdim=True)
        pad = pad & ~pad_all  # an empty instruction attends to its padding rather than to nothing
        words = self.context(self.words(ids) + self.positions.weight, src_key_padding_mask=pad)
        present = (~pad).unsqueeze(-1).float()
        text = (words * present).sum(1) / present.sum(1).clamp(min=1.0)
        picks = (self.roles @ words.transpose(1, 2) / d**0.5).masked_fill(pad[:, None, :], -1e4).softmax(-1)
        role_words = picks @ words  # (B, 2, d)
        keys = self.keys(slots)
        logits = role_words @ keys.transpose(1, 2) / d**0.5
        logits = logits.masked_fill(slots[:, None, :, 0] < 0.5, -1e4)  # never attend to an object not in view
        return text, logits, slots, keys

    def forward(self, state: Tensor, scene: Tensor) -> tuple[Tensor, Tensor]:
        """(condition (B, dim), slot logits per role (B, 2, S))."""
        text, logits, slots, keys = self.attention(scene)
        weights = logits.softmax(-1)
        attended = torch.cat([weights @ slots, weights @ keys], dim=-1).reshape(scene.shape[0], -1)
        return torch.cat([state, text, attended], dim=-1), logits


class InstructionEncoder(nn.Module):
    """Word ids (B, tokens; 0 pads) -> per-word vectors after one self-attention layer, and their mean."""

    def __init__(self, tokens: int, vocab: int, d: int) -> None:
        super().__init__()
        self.tokens, self.vocab = tokens, vocab
        self.words = nn.Embedding(vocab, d, padding_idx=0)
        self.positions = nn.Embedding(tokens, d)
        heads = 4 if d % 4 == 0 else 1
        self.context = nn.TransformerEncoderLayer(d, heads, dim_feedforward=2 * d, dropout=0.0, batch_first=True)

    def forward(self, ids: Tensor) -> Tensor:
        ids = ids[:, : self.tokens].round().long().clamp(0, self.vocab - 1)
        pad = ids == 0
        pad = pad & ~pad.all(-1, keepdim=True)  # an empty instruction attends to its padding rather than to nothing
        words = self.context(self.words(ids) + self.positions.weight, src_key_padding_mask=pad)
        present = (~pad).unsqueeze(-1).float()
        return (words * present).sum(1) / present.sum(1).clamp(min=1.0)


class PixelConditioner(nn.Module):
    """(state, word ids, camera frame) -> condition vector: the camera-first generalist's input.

    The frame (B, 3, H, W) in [0, 1] is halved (the objects still span 3-15 px), given two coordinate channels,
    and passed through three convolutions; the instruction's vector scales and shifts the middle features (FiLM),
    so which object a feature map lights up on can depend on the words; a 1x1 convolution gives image_keypoints
    maps, each reduced by a spatial soft-argmax to its expected (x, y) in [-1, 1] and its peak probability (how
    sure it is there is one). Everything is trained from scratch with the flow loss: no detector, no hub weights."""

    def __init__(self, config: VeritasFlowConfig, state_dim: int) -> None:
        super().__init__()
        d, c, k = config.embed_dim, config.image_channels, config.image_keypoints
        self.text = InstructionEncoder(config.scene_tokens, config.vocab_size, d)
        self.stem = nn.Sequential(nn.AvgPool2d(2), nn.Conv2d(5, c, 5, stride=2, padding=2), nn.GELU(),
                                  nn.Conv2d(c, c, 3, padding=1))  # fmt: skip
        self.film = nn.Linear(d, 2 * c)
        self.head = nn.Sequential(nn.GELU(), nn.Conv2d(c, c, 3, padding=1), nn.GELU(), nn.Conv2d(c, k, 1))
        self.keypoints = k
        self.state_dim = state_dim
        self.dim = state_dim + d + 3 * k
        # training only: the named source's and target's image position from the keypoints and the words
        self.locate = nn.Linear(d + 3 * k, 4)

    def image_features(self, image: Tensor, text: Tensor) -> Tensor:
        b, _, h, w = image.shape
        ys = torch.linspace(-1, 1, h // 2, device=image.device)
        xs = torch.linspace(-1, 1, w // 2, device=image.device)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        half = nn.functional.avg_pool2d(image, 2)
        coords = torch.stack([grid_x, grid_y]).expand(b, 2, h // 2, w // 2)
        features = self.stem[1:](torch.cat([half, coords], dim=1))
        scale, shift = self.film(text).chunk(2, dim=-1)
        maps = self.head(features * (1 + scale[..., None, None]) + shift[..., None, None])
        probs = maps.flatten(2).softmax(-1)  # (B, K, h' w')
        hh, ww = maps.shape[-2:]
        gy = torch.linspace(-1, 1, hh, device=image.device)[:, None].expand(hh, ww).reshape(-1)
        gx = torch.linspace(-1, 1, ww, device=image.device)[None, :].expand(hh, ww).reshape(-1)
        points = torch.stack([probs @ gx, probs @ gy, probs.amax(-1) * hh * ww / 16.0], dim=-1)
        return points.reshape(b, -1)

    def forward(self, state: Tensor, ids: Tensor, image: Tensor) -> Tensor:
        text = self.text(ids)
        shared = image.shape[0] > 1 and torch.equal(image, image[:1].expand_as(image))
        if shared and torch.equal(ids, ids[:1].expand_as(ids)):
            # the N candidates of one decision share frame and words: encode them once, not N times
            points = self.image_features(image[:1], text[:1]).expand(image.shape[0], -1)
        else:
            points = self.image_features(image, text)
        return torch.cat([state, text, points], dim=-1)


class VeritasFlowPolicy(PreTrainedPolicy):
    config_class = VeritasFlowConfig
    name = "veritas_flow"

    def __init__(self, config: VeritasFlowConfig, **kwargs) -> None:
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.action_dim = config.action_feature.shape[0]
        self.obs_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in config.input_features]
        obs_dim = sum(config.input_features[k].shape[0] for k in self.obs_keys)
        self.scene = None
        self.pixels = None
        self.image_key = None
        if config.image_keypoints:
            if OBS_ENV_STATE not in config.input_features:
                raise ValueError("veritas_flow pixel input (image_keypoints > 0) needs observation.environment_state")
            self.image_key = next(iter(config.image_features))
            state_dim = config.input_features[OBS_STATE].shape[0] if OBS_STATE in config.input_features else 0
            self.pixels = PixelConditioner(config, state_dim)
            obs_dim = self.pixels.dim
        elif config.scene_tokens:
            if OBS_ENV_STATE not in config.input_features:
                raise ValueError("veritas_flow scene input (scene_tokens > 0) needs observation.environment_state")
            state_dim = config.input_features[OBS_STATE].shape[0] if OBS_STATE in config.input_features else 0
            self.scene = SceneConditioner(config, state_dim)
            obs_dim = self.scene.dim
        chunk_dim = config.chunk_size * self.action_dim
        layers: list[nn.Module] = []
        width = obs_dim + chunk_dim + 1
        for _ in range(config.num_layers):
            layers += [nn.Linear(width, config.hidden_dim), nn.GELU()]
            width = config.hidden_dim
        layers.append(nn.Linear(width, chunk_dim))
        self.velocity = nn.Sequential(*layers)
        self._queue: deque[Tensor] = deque(maxlen=config.n_action_steps)
        # instruction -> (source slot, target slot): the pretraining demos' task labels, for the grounding loss
        path = config.grounding_labels_path
        has_labels = self.scene is not None and path is not None and Path(path).is_file()
        self._grounding = json.loads(Path(path).read_text()) if has_labels else {}
        # (frames, 6) image positions of each demonstration frame's named objects, for the pixel encoder
        located = self.pixels is not None and path is not None and path.endswith(".npy") and Path(path).is_file()
        self._located = torch.from_numpy(np.load(path)) if located else None

    def get_optim_params(self) -> dict:
        return self.parameters()

    def reset(self) -> None:
        self._queue.clear()

    def _condition(self, batch: dict[str, Tensor]) -> Tensor:
        return self._condition_and_slot_logits(batch)[0]

    def _condition_and_slot_logits(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        clip = self.config.input_clip
        if self.pixels is not None:  # word ids unclipped, the frame as it is
            ids = batch[OBS_ENV_STATE].reshape(batch[OBS_ENV_STATE].shape[0], -1)
            state = batch[OBS_STATE].reshape(ids.shape[0], -1) if OBS_STATE in batch else ids[:, :0]
            image = batch[self.image_key]
            image = image.reshape(ids.shape[0], *image.shape[-3:])
            return self.pixels(state.clamp(-clip, clip), ids, image), None
        if self.scene is not None:  # word ids must reach the embedding unclipped
            env = batch[OBS_ENV_STATE].reshape(batch[OBS_ENV_STATE].shape[0], -1)
            state = batch[OBS_STATE].reshape(env.shape[0], -1) if OBS_STATE in batch else env[:, :0]
            return self.scene(state.clamp(-clip, clip), env)
        parts = [batch[k].reshape(batch[k].shape[0], -1) for k in self.obs_keys]
        return torch.cat(parts, dim=-1).clamp(-clip, clip), None

    def _velocity(self, condition: Tensor, x: Tensor, t: Tensor) -> Tensor:
        return self.velocity(torch.cat([condition, x, t], dim=-1))

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        condition, slot_logits = self._condition_and_slot_logits(batch)
        grounding_loss = None
        if self._located is not None and "index" in batch and self.config.grounding_loss_weight:
            # where the detector saw the instruction's objects in this demonstration frame (demos.GROUNDING_PX_FILE,
            # by LeRobot's frame index): the keypoints learn to find the named objects, not only whatever the flow
            # loss first latches on to
            index = batch["index"].reshape(-1).long().to(self._located.device)
            labels = self._located[index].reshape(condition.shape[0], 2, 3).to(condition.device)
            guess = self.pixels.locate(condition[:, self.pixels.state_dim :]).reshape(-1, 2, 2)
            seen = labels[..., 0]
            if seen.sum() > 0:
                error = ((guess - labels[..., 1:]) ** 2).sum(-1)
                grounding_loss = (error * seen).sum() / seen.sum()
        tasks = batch.get("task")
        if slot_logits is not None and self._grounding and tasks is not None and self.config.grounding_loss_weight:
            labels = torch.tensor([self._grounding.get(t, (-100, -100)) for t in tasks], device=slot_logits.device)
            # a labelled object out of view has its logit masked to -1e4: its cross-entropy (~1e4) would swamp the
            # batch's and teach nothing, so such a frame's label is ignored like a missing one
            masked = slot_logits.gather(-1, labels.clamp(min=0)[..., None])[..., 0] <= -1e3
            labels = labels.masked_fill((labels >= 0) & masked, -100)
            if (labels >= 0).any():
                grounding_loss = nn.functional.cross_entropy(slot_logits.reshape(-1, slot_logits.shape[-1]),
                                                             labels.reshape(-1), ignore_index=-100)  # fmt: skip
        target = batch[ACTION].reshape(condition.shape[0], -1)
        k = self.config.noise_draws_per_sample
        condition, target = condition.repeat(k, 1), target.repeat(k, 1)
        noise = torch.randn_like(target)
        t = torch.rand(target.shape[0], 1, device=target.device)
        x_t = (1 - t) * noise + t * target
        flow_loss = ((self._velocity(condition, x_t, t) - (target - noise)) ** 2).mean()
        if grounding_loss is None:
            return flow_loss, {"flow_loss": flow_loss.item()}
        loss = flow_loss + self.config.grounding_loss_weight * grounding_loss
        return loss, {"flow_loss": flow_loss.item(), "grounding_loss": grounding_loss.item()}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None, **kwargs) -> Tensor:
        """(B, chunk_size, action_dim) normalised chunks; `noise` (same shape) fixes the samples."""
        condition = self._condition(batch)
        b, h = condition.shape[0], self.config.chunk_size
        if noise is None:
            noise = torch.randn(b, h, self.action_dim, device=condition.device)
        x = noise.reshape(b, -1).to(condition.device, condition.dtype)
        steps = self.config.num_inference_steps
        for i in range(steps):
            t = torch.full((b, 1), i / steps, device=condition.device)
            x = x + self._velocity(condition, x, t) / steps
        return x.reshape(b, h, self.action_dim)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()
