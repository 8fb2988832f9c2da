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


class InstructionEncoder(nn.Module):
    """Word ids (B, tokens; 0 pads) -> per-word vectors after one self-attention layer, their mean, and two role
    vectors (the object to move, the place it goes), each a learned query's attention over the words (so "the
    carrot" before "on the towel" can tell the source from the target)."""

    def __init__(self, tokens: int, vocab: int, d: int) -> None:
        super().__init__()
        self.tokens, self.vocab = tokens, vocab
        self.words = nn.Embedding(vocab, d, padding_idx=0)
        self.positions = nn.Embedding(tokens, d)
        heads = 4 if d % 4 == 0 else 1
        self.context = nn.TransformerEncoderLayer(d, heads, dim_feedforward=2 * d, dropout=0.0, batch_first=True)
        self.roles = nn.Parameter(torch.randn(2, d) / d**0.5)

    def forward(self, ids: Tensor) -> tuple[Tensor, Tensor]:
        """(mean word vector (B, d), role vectors (B, 2, d))."""
        ids = ids[:, : self.tokens].round().long().clamp(0, self.vocab - 1)
        pad = ids == 0
        pad = pad & ~pad.all(-1, keepdim=True)  # an empty instruction attends to its padding rather than to nothing
        words = self.context(self.words(ids) + self.positions.weight, src_key_padding_mask=pad)
        present = (~pad).unsqueeze(-1).float()
        d = words.shape[-1]
        picks = (self.roles @ words.transpose(1, 2) / d**0.5).masked_fill(pad[:, None, :], -1e4).softmax(-1)
        return (words * present).sum(1) / present.sum(1).clamp(min=1.0), picks @ words


class SceneConditioner(nn.Module):
    """(state, scene environment state) -> condition vector, by instruction-to-slot attention.

    The scene vector is [word ids (scene_tokens, 0 = padding) | slots (scene_slots x slot_dim)], each slot
    starting with its visible flag (generators/features.py). Grounding in two steps, each an attention: the
    instruction's two role vectors (`InstructionEncoder`) pick words, and the picked words' vectors pick slots. The
    first version pooled the words into one bag before querying the slots: after 9000 steps it attended to the
    wrong object about half the time and solved 0 of 30 corpus episodes."""

    def __init__(self, config: VeritasFlowConfig, state_dim: int) -> None:
        super().__init__()
        d = config.embed_dim
        self.tokens, self.slots, self.slot_dim = config.scene_tokens, config.scene_slots, config.slot_dim
        self.instruction = InstructionEncoder(config.scene_tokens, config.vocab_size, d)
        self.keys = nn.Sequential(nn.Linear(self.slot_dim, d), nn.GELU(), nn.Linear(d, d))
        self.dim = state_dim + d + 2 * (d + self.slot_dim)

    def attention(self, scene: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(text vector (B, d), slot logits per role (B, 2, S), slots (B, S, slot_dim), slot keys (B, S, d))."""
        b = scene.shape[0]
        text, role_words = self.instruction(scene[:, : self.tokens])
        slots = scene[:, self.tokens : self.tokens + self.slots * self.slot_dim].reshape(b, self.slots, -1)
        keys = self.keys(slots)
        logits = role_words @ keys.transpose(1, 2) / role_words.shape[-1] ** 0.5
        logits = logits.masked_fill(slots[:, None, :, 0] < 0.5, -1e4)  # never attend to an object not in view
        return text, logits, slots, keys

    def forward(self, state: Tensor, scene: Tensor) -> tuple[Tensor, Tensor]:
        """(condition (B, dim), slot logits per role (B, 2, S))."""
        text, logits, slots, keys = self.attention(scene)
        weights = logits.softmax(-1)
        attended = torch.cat([weights @ slots, weights @ keys], dim=-1).reshape(scene.shape[0], -1)
        return torch.cat([state, text, attended], dim=-1), logits


GLIMPSE = 16  # samples a side of each named object's window
GLIMPSE_STEP_PX = 1.5  # frame pixels between samples: a 22-pixel window, the largest object's length
GLIMPSE_DIM = 32


def _cell_centres(cells: int, pixels: int, device: torch.device) -> Tensor:
    """Each feature cell's centre in the detector's pixel convention (u = pixel / (pixels - 1) * 2 - 1, as
    demos.GROUNDING_PX_FILE and features.hand_pixel), so soft-argmax positions, labels and the hand's pixel agree."""
    stride = pixels / cells
    centre = torch.arange(cells, device=device) * stride + (stride - 1) / 2
    return centre / (pixels - 1) * 2 - 1


class PixelConditioner(nn.Module):
    """(state, word ids and the hand's pixel, camera frame) -> condition vector: the camera-first generalist's input.

    The frame (B, 3, H, W) in [0, 1] is halved (the objects still span 3-15 px), given two coordinate channels,
    and passed through three convolutions; the instruction's vector scales and shifts the middle features (FiLM).
    Two readouts of the final feature maps:
    - image_keypoints free maps (a 1x1 convolution), each reduced by a spatial soft-argmax to its expected (u, v)
      and peak probability: whatever the flow loss finds worth tracking;
    - the named objects: each role vector of the instruction (what to move, where to put it) becomes a query whose
      dot product with every cell's features is a heat map, reduced the same way to where that object is. These
      positions join the condition as they are and relative to the hand's pixel (the environment state's last
      two numbers): the scene policy's slots give it the same offsets in metres from a detector; here they come
      from the frame. A training-only loss (grounding_labels_path) pulls them toward where the detector saw the
      named objects in each demonstration frame.
    - a glimpse of each named object: the full-resolution frame around its found position (GLIMPSE samples a side,
      GLIMPSE_STEP_PX apart), through two strided convolutions. The 32 x 32 heat maps say where an object is to
      about a pixel, not which way it lies or where the jaws are against it, which a grasp needs: the scene
      policy gets the axis from its detector; this one reads it off the pixels. The second pixel policy, without
      glimpses, reached the source in 54% of episodes and grasped it in few.
    Everything is trained from scratch: no detector at run time, no hub weights."""

    def __init__(self, config: VeritasFlowConfig, state_dim: int) -> None:
        super().__init__()
        d, c, k = config.embed_dim, config.image_channels, config.image_keypoints
        self.text = InstructionEncoder(config.scene_tokens, config.vocab_size, d)
        self.stem = nn.Sequential(nn.Conv2d(5, c, 5, stride=2, padding=2), nn.GELU(), nn.Conv2d(c, c, 3, padding=1))
        self.film = nn.Linear(d, 2 * c)
        self.body = nn.Sequential(nn.GELU(), nn.Conv2d(c, c, 3, padding=1), nn.GELU())
        self.free = nn.Conv2d(c, k, 1)
        self.query = nn.Linear(d, c)
        self.glimpse = nn.Sequential(nn.Conv2d(5, c, 3, stride=2, padding=1), nn.GELU(),
                                     nn.Conv2d(c, c, 3, stride=2, padding=1), nn.GELU(), nn.Flatten(),
                                     nn.Linear(c * (GLIMPSE // 4) ** 2, GLIMPSE_DIM), nn.GELU())  # fmt: skip
        self.tokens = config.scene_tokens
        self.keypoints = k
        self.state_dim = state_dim
        self.dim = state_dim + d + 3 * k + 2 * (5 + GLIMPSE_DIM)

    def glimpses(self, image: Tensor, where: Tensor) -> Tensor:
        """(B, 2 * GLIMPSE_DIM): each named object's neighbourhood at full resolution, centred on its found (u, v)
        (held fixed here: the grounding loss places it, the flow loss reads what is there), with the window's
        own coordinate channels so a feature knows where in the window it is."""
        b, _, h, w = image.shape
        steps = (torch.arange(GLIMPSE, device=image.device) - (GLIMPSE - 1) / 2) * GLIMPSE_STEP_PX
        offsets = torch.stack(torch.meshgrid(steps / (w - 1) * 2, steps / (h - 1) * 2, indexing="xy"), dim=-1)
        grid = where.detach()[:, :, None, None, :] + offsets  # (B, 2, G, G, 2): x, y in the frame's [-1, 1]
        patches = nn.functional.grid_sample(image.repeat_interleave(2, 0), grid.reshape(b * 2, GLIMPSE, GLIMPSE, 2),
                                            align_corners=True, padding_mode="zeros")  # fmt: skip
        local = (offsets / offsets.abs().max()).permute(2, 0, 1).expand(b * 2, 2, GLIMPSE, GLIMPSE)
        return self.glimpse(torch.cat([patches, local], dim=1)).reshape(b, -1)

    def _soft_argmax(self, maps: Tensor, image_hw: tuple[int, int]) -> Tensor:
        """(B, M, h, w) logits -> (B, M, 3): expected (u, v) and the peak probability scaled to about 1."""
        hh, ww = maps.shape[-2:]
        probs = maps.flatten(2).softmax(-1)
        gy = _cell_centres(hh, image_hw[0], maps.device)[:, None].expand(hh, ww).reshape(-1)
        gx = _cell_centres(ww, image_hw[1], maps.device)[None, :].expand(hh, ww).reshape(-1)
        return torch.stack([probs @ gx, probs @ gy, probs.amax(-1) * hh * ww / 16.0], dim=-1)

    def image_features(self, image: Tensor, text: Tensor, roles: Tensor) -> tuple[Tensor, Tensor]:
        """(free keypoints and glimpses (B, 3k + 2 GLIMPSE_DIM), named objects (B, 2, 3): (u, v, peak) of the
        source, then of the target)."""
        b, _, h, w = image.shape
        half = nn.functional.avg_pool2d(image, 2)
        ys = _cell_centres(h // 2, h, image.device)
        xs = _cell_centres(w // 2, w, image.device)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        coords = torch.stack([grid_x, grid_y]).expand(b, 2, h // 2, w // 2)
        features = self.stem(torch.cat([half, coords], dim=1))
        scale, shift = self.film(text).chunk(2, dim=-1)
        features = self.body(features * (1 + scale[..., None, None]) + shift[..., None, None])
        free = self._soft_argmax(self.free(features), (h, w)).reshape(b, -1)
        heat = torch.einsum("bchw,brc->brhw", features, self.query(roles)) / features.shape[1] ** 0.5
        named = self._soft_argmax(heat, (h, w))
        return torch.cat([free, self.glimpses(image, named[..., :2])], dim=-1), named

    def forward(self, state: Tensor, env: Tensor, image: Tensor) -> tuple[Tensor, Tensor]:
        """(condition (B, dim), named objects' (u, v) (B, 2, 2)); env is [word ids | hand (u, v)]."""
        ids, hand = env[:, : self.tokens], env[:, self.tokens : self.tokens + 2]
        text, roles = self.text(ids)
        shared = image.shape[0] > 1 and torch.equal(image, image[:1].expand_as(image))
        if shared and torch.equal(ids, ids[:1].expand_as(ids)):
            # the N candidates of one decision share frame and words: encode them once, not N times
            free, named = (x.expand(image.shape[0], *x.shape[1:]) for x in self.image_features(image[:1], text[:1],
                                                                                          roles[:1]))  # fmt: skip
        else:
            free, named = self.image_features(image, text, roles)
        where = named[..., :2]
        relative = (where - hand[:, None, :]) * 4.0  # about unit over the workspace
        objects = torch.cat([where, relative, named[..., 2:]], dim=-1).reshape(state.shape[0], -1)
        return torch.cat([state, text, free, objects], dim=-1), where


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
        # config.ema_decay: the moving average of the parameters, by name; started at the first training forward
        # (after from_pretrained has loaded the weights training begins from), kept out of the state dict so
        # that only the saved file carries it
        self._ema: dict[str, Tensor] | None = None

    def get_optim_params(self) -> dict:
        return self.parameters()

    @torch.no_grad()
    def update(self) -> None:
        """After each optimiser step (lerobot-train calls a policy's `update`): the moving average moves toward
        the new weights."""
        if self._ema is None:
            return
        decay = self.config.ema_decay
        for name, parameter in self.named_parameters():
            self._ema[name].mul_(decay).add_(parameter.detach(), alpha=1 - decay)

    def _save_pretrained(self, save_directory, state_dict=None) -> None:
        """With a moving average, the saved weights are the average: swapped in for the save, then back, so
        that training goes on from its own weights."""
        if self._ema is None or state_dict is not None:
            return super()._save_pretrained(save_directory, state_dict)
        with torch.no_grad():
            trained = {name: p.detach().clone() for name, p in self.named_parameters()}
            for name, parameter in self.named_parameters():
                parameter.copy_(self._ema[name])
            try:
                super()._save_pretrained(save_directory)
            finally:
                for name, parameter in self.named_parameters():
                    parameter.copy_(trained[name])

    def reset(self) -> None:
        self._queue.clear()

    def _condition(self, batch: dict[str, Tensor]) -> Tensor:
        return self._condition_and_grounding(batch)[0]

    def _condition_and_grounding(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None]:
        clip = self.config.input_clip
        if self.pixels is not None:  # word ids unclipped, the frame as it is
            env = batch[OBS_ENV_STATE].reshape(batch[OBS_ENV_STATE].shape[0], -1)
            state = batch[OBS_STATE].reshape(env.shape[0], -1) if OBS_STATE in batch else env[:, :0]
            image = batch[self.image_key]
            image = image.reshape(env.shape[0], *image.shape[-3:])
            return self.pixels(state.clamp(-clip, clip), env, image)
        if self.scene is not None:  # word ids must reach the embedding unclipped
            env = batch[OBS_ENV_STATE].reshape(batch[OBS_ENV_STATE].shape[0], -1)
            state = batch[OBS_STATE].reshape(env.shape[0], -1) if OBS_STATE in batch else env[:, :0]
            return self.scene(state.clamp(-clip, clip), env)
        parts = [batch[k].reshape(batch[k].shape[0], -1) for k in self.obs_keys]
        return torch.cat(parts, dim=-1).clamp(-clip, clip), None

    def _velocity(self, condition: Tensor, x: Tensor, t: Tensor) -> Tensor:
        return self.velocity(torch.cat([condition, x, t], dim=-1))

    def shifted(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], Tensor | None]:
        """A training batch with each frame translated at random (config.image_shift_px) and the hand's pixel in
        the environment state moved alike; also the (B, 2) shift in the (u, v) convention, for the labels. The
        batch as it is (and None) in eval mode, without pixel input or with image_shift_px 0."""
        most = self.config.image_shift_px
        if self.pixels is None or not most or not self.training:
            return batch, None
        image = batch[self.image_key]
        frames = image.reshape(-1, *image.shape[-3:])
        b, _, h, w = frames.shape
        moves = torch.randint(-most, most + 1, (b, 2), device=frames.device).to(frames.dtype)  # (right, down) px
        offset = moves * 2 / torch.tensor([w - 1, h - 1], device=frames.device, dtype=frames.dtype)
        # the output pixel at (u, v) shows the input's (u - du, v - dv): content moves by +offset; whole pixels at
        # align_corners=True make the bilinear sampling an exact copy
        theta = torch.zeros(b, 2, 3, device=frames.device, dtype=frames.dtype)
        theta[:, 0, 0] = theta[:, 1, 1] = 1.0
        theta[:, :, 2] = -offset
        grid = nn.functional.affine_grid(theta, list(frames.shape), align_corners=True)
        moved = nn.functional.grid_sample(frames, grid, padding_mode="border", align_corners=True)
        env = batch[OBS_ENV_STATE]
        flat = env.reshape(b, -1).clone()
        tokens = self.config.scene_tokens
        flat[:, tokens : tokens + 2] += offset
        return {**batch, self.image_key: moved.reshape(image.shape), OBS_ENV_STATE: flat.reshape(env.shape)}, offset

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        if self.training and self.config.ema_decay and self._ema is None:
            self._ema = {name: p.detach().clone() for name, p in self.named_parameters()}
        batch, offset = self.shifted(batch)
        # the grounding output is the scene policy's slot logits per role, or the pixel policy's found positions
        condition, grounding = self._condition_and_grounding(batch)
        grounding_loss = None
        weight = self.config.grounding_loss_weight
        if self.pixels is not None and self._located is not None and "index" in batch and weight:
            # where the detector saw the instruction's objects in this demonstration frame (demos.GROUNDING_PX_FILE,
            # by LeRobot's frame index): the role heat maps learn to find the named objects from the first steps,
            # which the flow loss alone never taught them (the first pixel policy reached the source in 20%)
            index = batch["index"].reshape(-1).long().to(self._located.device)
            labels = self._located[index].reshape(condition.shape[0], 2, 3).to(condition.device)
            if offset is not None:  # the objects moved with the frame
                labels = torch.cat([labels[..., :1], labels[..., 1:] + offset[:, None, :]], dim=-1)
            seen = labels[..., 0]
            if seen.sum() > 0:
                # Huber in pixels (u, v in [-1, 1] span the frame): a far guess pulls with a bounded force, a close
                # one keeps pulling to the last pixel
                half_frame = (batch[self.image_key].shape[-1] - 1) / 2
                error = nn.functional.smooth_l1_loss(grounding * half_frame, labels[..., 1:] * half_frame,
                                                     reduction="none").sum(-1)  # fmt: skip
                grounding_loss = (error * seen).sum() / seen.sum()
        tasks = batch.get("task")
        if self.scene is not None and self._grounding and tasks is not None and weight:
            labels = torch.tensor([self._grounding.get(t, (-100, -100)) for t in tasks], device=grounding.device)
            # a labelled object out of view has its logit masked to -1e4: its cross-entropy (~1e4) would swamp the
            # batch's and teach nothing, so such a frame's label is ignored like a missing one
            masked = grounding.gather(-1, labels.clamp(min=0)[..., None])[..., 0] <= -1e3
            labels = labels.masked_fill((labels >= 0) & masked, -100)
            if (labels >= 0).any():
                grounding_loss = nn.functional.cross_entropy(grounding.reshape(-1, grounding.shape[-1]),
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
        loss = flow_loss + weight * grounding_loss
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
